"""Kernel choice per backend, all in one place.

The backend is the platform a function is lowered for, which is not ``jax.default_backend()``: a TPU program
compiled deviceless (libtpu topology devices, ``JAX_PLATFORMS=cpu``) is traced with the CPU as the default
backend. ``dispatch`` stages one alternative per platform with ``lax.platform_dependent``; lowering keeps only
the target platform's branch, so the compiler never sees the others (their memory included). Outside ``jit``
the default backend's branch runs.

Memory figures are the TPU compiler's buffer assignment (v5e, deviceless, one chip) from the benchmarks named;
CPU times are the benchmarks' medians on 2 cores.

- attention (models/vggt/attention.py), bench/attention.py --tpu-memory, VGGT-1B global attention, bf16,
  16 heads, hd 64, temp MiB forward / forward+backward:

    | tokens | XLA dot_product_attention | Pallas flash_attention | Pallas splash_attention | chunked |
    |---|---|---|---|---|
    | 6 x 1301 (T=1) | 7442 / 7442 | 30.6 / 274.7 | 30.7 / 153.1 | 20.2 / 192.7 |
    | 12 x 1301 (T=2) | 14884 / out of HBM | 183.1 / 671.2 | 183.2 / 367.1 | 122.9 / 457.5 |

  TPU: splash. XLA's fused attention materialises the [heads, N, N] logits (7.3 GiB at T=1). Splash ties
  flash in the forward and needs 44-45 % less in the backward. The chunked loop's forward is 10-60 MiB smaller
  (it keeps no padded copies) but it is a sequential ``lax.map`` of (head, query block) steps, not a fused
  kernel. float64 (tests only; TPUs have none) takes the chunked loop.
  GPU: cuDNN's fused attention for fp16 / bf16 (what it supports), the chunked loop for fp32.
  CPU: the kernel of ops/cpu_kernels.py ('cpu': AMX for bf16, AVX-512 for float32; head dim a multiple of 32)
  where the CPU has AMX-BF16 and it builds, else the chunked loop (~5x the reference's speed at 3486 tokens,
  bf16). bench/attention.py, the bench config's shapes, 2 cores, one run (2026-12-20 06:09 UTC, load 1.1-1.7),
  median ms, kernel / chunked loop / torch's F.scaled_dot_product_attention (2 threads; bf16: autocast's):

    | | global, 3486 tokens x 6 heads | frame, 6 x 581 tokens x 6 heads |
    |---|---|---|
    | bf16 | 28.5 / 70.6 / 32.2 | 7.2 / 29.1 / 7.2 |
    | float32 | 95.9 / 161.8 / 99.3 | 20.3 / 45.3 / 17.9 |

- Linear layers (models/linear.py), bf16 (K, N multiples of 32) and float32 (N a multiple of 32): on CPUs with
  AMX-BF16 the kernels of ops/cpu_kernels.py ('cpu'; a bf16 fc1 with its GELU fused), else XLA's dot ('xla'; on
  XLA:CPU through YNNPACK). Same numerics (bf16: one rounding of a float32 sum, bias added in float32; VJPs
  through XLA's dots). bench/linear.py, 2 cores, one run (2026-12-20 09:07-09:11 UTC, load 1.7-2.1), median ms
  per call (each with a fresh output), kernel / XLA / torch's F.linear (2 threads; oneDNN for bf16, MKL for
  float32):

    | [M, K] x [K, N] | bf16 | float32 |
    |---|---|---|
    | bench qkv [3486, 384] x [384, 1152] | 2.5 / 4.8 / 1.4 | 10.6 / 11.8 / 10.6 |
    | bench fc1 [3486, 384] x [384, 1536] | 2.9 / 4.1 / 1.9 | 14.8 / 16.1 / 14.9 |
    | bench fc2 [3486, 1536] x [1536, 384] | 2.5 / 3.9 / 2.0 | 16.9 / 15.8 / 13.8 |
    | bench proj [3486, 384] x [384, 384] | 0.9 / 1.4 / 0.6 | 3.9 / 4.6 / 3.9 |
    | VGGT-1B qkv [7806, 1024] x [1024, 3072] | 41.8 / 83.7 / 32.5 | 191 / 228 / 182 |
    | VGGT-1B fc1 [7806, 1024] x [1024, 4096] | 58.5 / 111.0 / 42.5 | 241 / 285 / 234 |
    | VGGT-1B fc2 [7806, 4096] x [4096, 1024] | 43.7 / 64.9 / 35.8 | 233 / 271 / 218 |

  bf16: the kernel beats XLA's dot everywhere and loses to oneDNN by 1.2-1.8x. float32: at torch's (MKL's)
  speed on the bench config but for fc2, where XLA's dot is 7 % faster, and 3-7 % behind MKL at VGGT-1B's
  shapes, where it is 16-19 % ahead of XLA's dot.

- depthwise 3x3x3 conv (models/occ/blocks.py), bench/backend_kernels.py, fp32, temp MiB forward / fwd+bwd:

    | volume | XLA grouped conv | 27 shifted multiply-adds |
    |---|---|---|
    | [1, 200, 200, 16, 64] (finest scale) | 1238 / 1238 | 1103 / 791 |
    | [1, 100, 100, 8, 256] (S1) | 0 / 0 | 163 / 163 |

  TPU: the grouped convolution when the channels fill the 128 lanes, else the shifted sums (64 channels:
  the convolution's layout copies cost 1.6x the shifted form's fwd+bwd temp). GPU: the grouped convolution
  (cuDNN). CPU: the shifted sums: XLA:CPU runs grouped 3D convolutions ~100x slower than a dense op of the same
  FLOPs.

- deformable sampling (ops/sampling.py), bench/backend_kernels.py, one paper PA-DA query chunk (6 cameras x 5000
  queries x 4 heads x 4 levels x 4 points, 64 channels per head, fp32), temp MiB forward / fwd+bwd:
  'taps' (4 row gathers per sample) 1876 / 2513, 'window' (one 2x2 window gather per sample) 931 / 1396.
  TPU: 'window' (a quarter of the gather indices, half the memory). CPU: 'window' too, the same chunk in one run
  on 2 cores (load 13-14): forward 1.66 s vs 1.94 s, fwd+bwd 2.85 s vs 3.77 s. GPU: 'taps' (not measured).

- one block's row of a bf16 weight stack inside the encoder's scan (models/vggt/layers.py): XLA:CPU runs a bf16
  dynamic-slice in float32 and hoists the conversion of the whole closed-over stack out of the scan (a float32
  copy of every frozen weight stack); slicing the stack's uint16 bit pattern instead left a uint16 copy of
  each. On CPU the stack passes through an optimization barrier on (stack, block index) inside the scan body
  ('barrier'), so nothing of it is loop-invariant: each step converts only its row. XLA temp of
  bench/encoder.py's frozen bf16 forward: bench config 151.6 -> 110.0 MiB, VGGT-1B at 6 x 378x672 3171 ->
  1586 MiB, outputs bit-identical, time unchanged. On TPU the bitcasts of the closed-over stack made the
  compiler keep uint16 copies of the frozen stacks, so TPU and GPU slice the bf16 stack directly ('plain'):
  bench/tpu_compile.py --what infer (paper config, v5e:2x4, one sample per chip) temp 2.17 -> 1.45 GiB.
"""

import functools
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp

from vggt_occ_jax.ops import cpu_kernels

PLATFORMS = ('cpu', 'tpu', 'gpu')
TPU_LANES = 128  # a TPU vector register's minor dimension


def attention_impl(platform: str, dtype, head_dim: int) -> str:
  """The ``models/vggt/attention.py`` implementation for inputs of ``dtype`` lowered for ``platform``."""
  half = jnp.dtype(dtype) in (jnp.bfloat16, jnp.float16)
  if platform == 'tpu':
    return 'chunked' if jnp.dtype(dtype) == jnp.float64 else 'splash'
  if platform == 'gpu':
    return 'cudnn' if half else 'chunked'
  return 'cpu' if cpu_kernels.supports_attention(dtype, head_dim) and cpu_kernels.available() else 'chunked'


@functools.cache
def _has_gpu() -> bool:
  """Whether this process has a GPU backend (only then can anything be lowered for CUDA / ROCm)."""
  try:
    return bool(jax.devices('gpu'))
  except RuntimeError:
    return False


def dispatch(choose: Callable[[str], str], impls: Mapping[str, Callable], *args):
  """``impls[choose(p)](*args)`` for the platform p ('cpu' | 'tpu' | 'gpu') the enclosing function is lowered for.

  Every chosen alternative is traced; the GPU one only where a GPU backend exists (cuDNN calls cannot be
  traced without one, and nothing can be lowered for a GPU without one).
  """
  branches = {'cpu': impls[choose('cpu')], 'tpu': impls[choose('tpu')]}
  if _has_gpu():
    branches['cuda'] = branches['rocm'] = impls[choose('gpu')]
  return jax.lax.platform_dependent(*args, **branches)


def run(impl: str, choose: Callable[[str], str], impls: Mapping[str, Callable], *args):
  """``impls[impl](*args)``; impl 'auto': the lowering platform's choice (``dispatch(choose, impls, *args)``)."""
  if impl == 'auto':
    return dispatch(choose, impls, *args)
  if impl not in impls:
    raise ValueError(f"unknown implementation {impl!r}: expected 'auto' or one of {sorted(impls)}")
  return impls[impl](*args)


def linear_impl(platform: str) -> str:
  """models/linear.py's Linear where ops/cpu_kernels.supports_linear: 'cpu' (ops/cpu_kernels.py) | 'xla' (XLA's dot)."""
  return 'cpu' if platform == 'cpu' and cpu_kernels.available() else 'xla'


def dwconv_impl(platform: str, channels: int) -> str:
  """models/occ/blocks.py's depthwise 3x3x3 convolution of ``channels`` channels: 'shifted' (27 shifted
  multiply-adds, hand-written VJP) | 'conv' (XLA's grouped convolution)."""
  if platform == 'tpu':
    return 'conv' if channels % TPU_LANES == 0 else 'shifted'
  return 'shifted' if platform == 'cpu' else 'conv'


def stack_slice_impl(platform: str) -> str:
  """models/vggt/layers.py's row of a bf16 stack: 'barrier' (the stack behind an optimization barrier) | 'plain'."""
  return 'barrier' if platform == 'cpu' else 'plain'


def sampling_impl(platform: str) -> str:
  """ops/sampling.py's deformable sampling: 'taps' (4 row gathers per sample) | 'window' (one 2x2 gather)."""
  return 'taps' if platform == 'gpu' else 'window'
