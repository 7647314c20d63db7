"""The AMX CPU kernels (ops/cpu_kernels.py, ops/csrc): against float64 references, and how the dispatch picks them.

The kernels need a CPU with AMX-BF16; on one without, the tests that run them are skipped (the hardware, not a
fixture, is missing) and the dispatch test checks that 'auto' does not pick them.
"""

import functools
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vggt_occ_jax.models import linear
from vggt_occ_jax.models.precision import Policy
from vggt_occ_jax.models.vggt import attention as attention_lib
from vggt_occ_jax.ops import backend, cpu_kernels

AMX = pytest.mark.skipif(not set(cpu_kernels.CPU_FEATURES) <= cpu_kernels._cpu_flags(), reason='CPU without AMX-BF16')


def _inputs(shape_q, keys, seed=0, scale=2.0, dtype=jnp.bfloat16):
  rng = np.random.default_rng(seed)
  b, _, h, d = shape_q
  q = rng.standard_normal(shape_q) * scale
  k, v = (rng.standard_normal((b, keys, h, d)) * scale for _ in range(2))
  return tuple(jnp.asarray(x, dtype) for x in (q, k, v))


def _reference(q, k, v):
  """float64 attention of the bf16 inputs -> (out [B, N, H, D], lse [B, H, N])."""
  q, k, v = (np.asarray(x, np.float64) for x in (q, k, v))
  s = np.einsum('bqhd,bkhd->bhqk', q, k) / np.sqrt(q.shape[-1])
  m = s.max(-1, keepdims=True)
  p = np.exp(s - m)
  return np.einsum('bhqk,bkhd->bqhd', p / p.sum(-1, keepdims=True), v), m[..., 0] + np.log(p.sum(-1))


SHAPES = [((1, 37, 2, 32), 37), ((2, 100, 3, 64), 70), ((1, 33, 1, 128), 200), ((1, 16, 2, 256), 31),
          ((1, 40, 1, 96), 1000)]


@AMX
@pytest.mark.parametrize('dtype', [jnp.bfloat16, jnp.float32], ids=['bf16', 'f32'])
@pytest.mark.parametrize('shape_q, keys', SHAPES)
def test_attention_matches_float64(shape_q, keys, dtype):
  q, k, v = _inputs(shape_q, keys, dtype=dtype)
  out, lse = jax.jit(cpu_kernels.attention)(q, k, v)
  ref, ref_lse = _reference(q, k, v)
  assert out.shape == q.shape and out.dtype == dtype and lse.shape == (shape_q[0], shape_q[2], shape_q[1])
  err = np.abs(np.asarray(out, np.float64) - ref).max()
  vmax = float(np.abs(np.asarray(v, np.float64)).max())
  if dtype == jnp.bfloat16:
    # bf16 probabilities (relative rounding 2^-9) and a bf16 output: a few 2^-9 of max |v|; measured <= 2^-8.7.
    assert err <= 2**-7 * vmax, err
    # float32, of the sum of the bf16-rounded probabilities (each within 2^-9 relative): |error| <= 2^-9
    np.testing.assert_allclose(np.asarray(lse), ref_lse, rtol=1e-5, atol=2**-9)
  else:
    # float32 throughout: measured <= 1e-6 of max |v| (the chunked XLA loop: 5e-7 to 1e-6)
    assert err <= 4e-6 * vmax, err
    np.testing.assert_allclose(np.asarray(lse), ref_lse, rtol=1e-6, atol=1e-5)


@AMX
def test_attention_grad_matches_chunked():
  """The VJP is the chunked loop's backward: gradients equal it up to the forward's rounding."""
  q, k, v = _inputs((2, 45, 2, 32), 45, seed=1, scale=1.0)
  w = jnp.asarray(np.random.default_rng(2).standard_normal(q.shape), jnp.float32)
  loss = lambda impl: lambda *x: jnp.sum(attention_lib.attention(*x, impl=impl).astype(jnp.float32) * w)
  ours = jax.jit(jax.grad(loss('cpu'), argnums=(0, 1, 2)))(q, k, v)
  theirs = jax.jit(jax.grad(loss('chunked'), argnums=(0, 1, 2)))(q, k, v)
  for a, b in zip(ours, theirs):
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    assert np.abs(a - b).max() <= 0.02 * np.abs(b).max()


@AMX
def test_attention_shape_error_names_the_kernel():
  q, k, v = _inputs((1, 16, 2, 32), 16)
  with pytest.raises(Exception, match='attention_cpu: k / v must match'):
    jax.jit(cpu_kernels.attention)(q, k[:, :, :1], v[:, :, :1])
  with pytest.raises(ValueError, match='head dim 16'):
    cpu_kernels.attention(q[..., :16], k[..., :16], v[..., :16])


def test_dispatch_picks_the_kernel_only_where_it_runs(monkeypatch):
  here = cpu_kernels.available()
  assert here == (set(cpu_kernels.CPU_FEATURES) <= cpu_kernels._cpu_flags())  # this machine builds it if it can
  for dtype in (jnp.bfloat16, jnp.float32):
    assert backend.attention_impl('cpu', dtype, 64) == ('cpu' if here else 'chunked')
  assert backend.attention_impl('cpu', jnp.float64, 64) == 'chunked'
  assert backend.attention_impl('cpu', jnp.bfloat16, 16) == 'chunked'
  assert backend.attention_impl('tpu', jnp.bfloat16, 64) == 'splash'
  assert backend.linear_impl('cpu') == ('cpu' if here else 'xla') and backend.linear_impl('tpu') == 'xla'
  # the shapes each kernel takes: bf16 K and N multiples of 32, float32 N a multiple of 32, nothing else
  assert cpu_kernels.supports_linear(jnp.bfloat16, 64, 96) and not cpu_kernels.supports_linear(jnp.bfloat16, 17, 64)
  assert cpu_kernels.supports_linear(jnp.float32, 17, 64) and not cpu_kernels.supports_linear(jnp.float32, 64, 48)
  assert not cpu_kernels.supports_linear(jnp.float64, 64, 64) and not cpu_kernels.supports_linear(jnp.float16, 64, 64)
  monkeypatch.setenv('VGGT_OCC_CPU_KERNELS', '0')
  assert backend.attention_impl('cpu', jnp.bfloat16, 64) == 'chunked'
  assert backend.linear_impl('cpu') == 'xla'
  with pytest.raises(cpu_kernels.KernelUnavailable, match='VGGT_OCC_CPU_KERNELS=0'):
    cpu_kernels.require()


@AMX
@pytest.mark.parametrize('m, k, n, bias', [(37, 64, 96, True), (64, 1024, 288, True), (5, 32, 32, False)])
def test_linear_bf16_matches_xla_and_float64(m, k, n, bias):
  rng = np.random.default_rng(3)
  x = jnp.asarray(rng.standard_normal((m, k)), jnp.bfloat16)
  w = jnp.asarray(rng.standard_normal((k, n)) / np.sqrt(k), jnp.bfloat16)
  b = jnp.asarray(rng.standard_normal(n) if bias else np.zeros(n), jnp.bfloat16)
  y = np.asarray(jax.jit(cpu_kernels.linear)(x, w, b), np.float64)
  xla = np.asarray(jax.jit(linear._xla_dense)(x, w, b), np.float64)
  ref = np.asarray(x, np.float64) @ np.asarray(w, np.float64) + np.asarray(b, np.float64)
  # one bf16 rounding of a float32 sum: half a bf16 ulp (2^-9 relative) plus float32 accumulation
  assert np.all(np.abs(y - ref) <= 2**-8 * np.abs(ref) + 1e-4 * np.sqrt(k))
  assert np.all(np.abs(y - xla) <= 2**-7 * np.abs(xla) + 1e-4 * np.sqrt(k))  # at most one ulp apart


# float32: M below, at and past a 14-row register block / 56-row item, K not a multiple of anything, N one or
# several 32-column panels
@AMX
@pytest.mark.parametrize('m, k, n, bias', [(1, 3, 32, True), (13, 17, 64, False), (57, 40, 96, True),
                                           (130, 1000, 288, True)])
def test_linear_f32_matches_float64(m, k, n, bias):
  rng = np.random.default_rng(4)
  x = rng.standard_normal((m, k)).astype(np.float32)
  w = (rng.standard_normal((k, n)) / np.sqrt(k)).astype(np.float32)
  b = (rng.standard_normal(n) if bias else np.zeros(n)).astype(np.float32)
  y = jax.jit(cpu_kernels.linear)(x, w, b)
  assert y.dtype == jnp.float32 and y.shape == (m, n)
  ref = x.astype(np.float64) @ w + b
  # a chain of K float32 FMAs from the bias: |error| <= (K + 1) 2^-24 (|x| |w| + |b|) (recursive summation's bound)
  bound = (k + 1) * 2**-24 * (np.abs(x).astype(np.float64) @ np.abs(w) + np.abs(b))
  assert np.all(np.abs(np.asarray(y, np.float64) - ref) <= bound)
  # the error is that of float32 rounding, not of a missing term: typically sqrt(K) ulps, far below the bound
  assert np.abs(np.asarray(y, np.float64) - ref).max() <= 1e-6 * np.sqrt(k) * np.abs(ref).max()


@AMX
def test_linear_gelu_matches_float64_on_every_bf16_value():
  """The fused GELU (bf16 fc1 + GELU, Abramowitz & Stegun's erfc) on every bf16 pre-activation in [-12, 12]
  through an identity weight: one bf16 rounding (2^-9 relative, 2^-8 allowed) of the float64 GELU, plus the erfc
  approximation's 1.5e-7 absolute (x / 2 of it); the negative tail keeps its relative accuracy (XLA's
  x / 2 (1 + erf) cancels to 0 below -5.5), and where |GELU| > 1e-5 it is at most 2^-8 relative off (measured
  2^-8.04, the rounding alone)."""
  from scipy.special import erfc

  bits = (np.arange(2**16, dtype=np.uint32) << 16).view(np.float32)
  # not the tiniest: GELU ~ x / 2 must stay a normal float32 (XLA's threads flush denormals)
  p = bits[np.isfinite(bits) & (np.abs(bits) <= 12) & ((np.abs(bits) >= 2.0**-100) | (bits == 0))]
  p = np.concatenate([p, np.zeros(-len(p) % 32, np.float32)])
  x = jnp.asarray(p.reshape(-1, 32), jnp.bfloat16)
  eye, zero = jnp.eye(32, dtype=jnp.bfloat16), jnp.zeros(32, jnp.bfloat16)
  fused = np.asarray(jax.jit(functools.partial(cpu_kernels.linear, gelu=True))(x, eye, zero), np.float64).ravel()
  p = p.astype(np.float64)
  ref = p / 2 * erfc(-p / np.sqrt(2))
  err = np.abs(fused - ref)
  assert np.all(err <= 2**-8 * np.abs(ref) + 1e-7 * np.abs(p)), p[np.argmax(err - 2**-8 * np.abs(ref))]
  big = np.abs(ref) > 1e-5
  assert np.all(err[big] <= 2**-8 * np.abs(ref[big]))
  # the XLA form, where its own cancellation (~2e-7 absolute) leaves it accurate: at most one bf16 ulp apart
  unfused = np.asarray(linear._gelu_bf16(x), np.float64).ravel()
  big = np.abs(ref) > 1e-3
  assert np.all(np.abs(fused - unfused)[big] <= 2**-7 * np.abs(unfused[big]))


@AMX
def test_linear_shape_errors_name_the_kernel():
  x, w, b = jnp.zeros((4, 40)), jnp.zeros((40, 48)), jnp.zeros((48,))
  with pytest.raises(ValueError, match=r'linear: expected .* float32\[4, 40\], float32\[40, 48\]'):
    cpu_kernels.linear(x, w, b)  # N 48: not a multiple of 32
  with pytest.raises(ValueError, match='bfloat16'):
    cpu_kernels.linear(*(a.astype(jnp.bfloat16) for a in (x[:, :33], w[:33, :32], b[:32])))  # bf16 K 33
  with pytest.raises(ValueError, match='gelu=True is a bf16 kernel, got float32'):
    cpu_kernels.linear(x[:, :32], w[:32, :32], b[:32], gelu=True)


@AMX
@pytest.mark.parametrize('policy, target, activation', [('bfloat16', 'vggt_occ_linear_bf16', None),
                                                         ('float32', 'vggt_occ_linear_f32', None),
                                                         ('bfloat16', 'gelu = true', 'gelu')])
def test_linear_layer_uses_kernel_with_xla_gradients(monkeypatch, policy, target, activation):
  """models/linear.Linear runs the kernel on any leading shape (with activation='gelu' in bf16: the fused one);
  its gradients are the XLA form's: the same bits without an activation (they do not depend on the forward's
  rounding), within bf16 rounding of the pre-activation with GELU."""
  layer = linear.Linear(64, 96, policy=Policy.named(policy), rngs=nnx.Rngs(0))
  x = jax.random.normal(jax.random.key(1), (2, 7, 64), jnp.float32).astype(layer.dtype)
  g = jax.random.normal(jax.random.key(2), (2, 7, 96), jnp.float32)

  def run():
    graphdef, params = nnx.split(layer)
    loss = lambda p, x: jnp.sum(nnx.merge(graphdef, p)(x, activation=activation).astype(jnp.float32) * g)
    f = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    forward = jax.jit(lambda p, x: nnx.merge(graphdef, p)(x, activation=activation))
    return forward.lower(params, x).as_text(), f(params, x)

  hlo, (value, grads) = run()
  assert target in hlo
  monkeypatch.setenv('VGGT_OCC_CPU_KERNELS', '0')
  hlo_xla, (value_xla, grads_xla) = run()
  assert 'vggt_occ_linear' not in hlo_xla
  np.testing.assert_allclose(value, value_xla, rtol=1e-2 if policy == 'bfloat16' else 1e-5)
  for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(grads_xla)):
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    if activation is None:
      np.testing.assert_array_equal(a, b)
    else:  # GELU' at pre-activations one bf16 ulp apart
      assert np.abs(a - b).max() <= 2**-6 * np.abs(b).max()


def test_linear_rejects_unknown_activations():
  layer = linear.Linear(32, 32, policy=Policy.named('float32'), rngs=nnx.Rngs(0))
  with pytest.raises(ValueError, match="activation must be None or 'gelu', got 'relu'"):
    layer(jnp.zeros((2, 32)), activation='relu')


SHARDED_KERNELS = r"""
import json, re, jax, jax.numpy as jnp, numpy as np
from flax import nnx
from vggt_occ_jax.models import linear
from vggt_occ_jax.models.precision import Policy
from vggt_occ_jax.models.vggt import attention
mesh = jax.make_mesh((4, 2), ('data', 'fsdp'), axis_types=(jax.sharding.AxisType.Auto,) * 2)
put = lambda a, *spec: jax.device_put(a, jax.NamedSharding(mesh, jax.P(*spec)))
rng = np.random.default_rng(0)
x, q = rng.standard_normal((16, 10, 64)), rng.standard_normal((8, 40, 4, 32))
for policy in ('float32', 'bfloat16'):
  layer = linear.Linear(64, 128, policy=Policy.named(policy), rngs=nnx.Rngs(0))
  graphdef, params = nnx.split(layer)
  fsdp = jax.tree.map(lambda a: put(a, *(None,) * (a.ndim - 1), 'fsdp'), params)  # ZeRO-3 style weights
  f = jax.jit(lambda p, x: nnx.merge(graphdef, p)(x))
  xs, x1 = put(jnp.asarray(x, layer.dtype), ('data', 'fsdp')), jnp.asarray(x, layer.dtype)
  hlo = f.lower(fsdp, xs).compile().as_text()
  a = jax.jit(lambda q: attention.attention(q, q, q))
  qs, q1 = put(jnp.asarray(q, layer.dtype), ('data', 'fsdp')), jnp.asarray(q, layer.dtype)
  att_hlo = a.lower(qs).compile().as_text()
  diff = lambda u, v: float(jnp.abs((u - v).astype(jnp.float32)).max())
  print(json.dumps(dict(
      policy=policy, calls=re.findall(r'= \w+\[([\d,]+)\]\S* custom-call\(', hlo),
      gathered=sorted(re.findall(r'= \w+\[([\d,]+)\]\S* all-gather\(', hlo)), err=diff(f(fsdp, xs), f(params, x1)),
      att_calls=re.findall(r'custom_call_target="(vggt_occ_\w+)"', att_hlo), att_gathers='all-gather' in att_hlo,
      att_err=diff(a(qs), a(q1)))))
"""


@AMX
def test_kernels_run_per_device_under_a_mesh():
  """On 8 devices (the batch over all of them, the weights FSDP-split) each device runs the kernels on its own
  shards: the Linear's custom call sees 160 / 8 = 20 rows and only the weights are gathered; attention gathers
  nothing. Without the per-device shard_map XLA gathers x and runs the whole call on every device. Results equal
  one device's."""
  env = dict(os.environ, JAX_PLATFORMS='cpu', XLA_FLAGS='--xla_force_host_platform_device_count=8')
  out = subprocess.run([sys.executable, '-c', SHARDED_KERNELS], env=env, capture_output=True, text=True)
  assert out.returncode == 0, out.stderr[-3000:]
  results = [json.loads(line) for line in out.stdout.splitlines() if line.startswith('{')]
  assert [r['policy'] for r in results] == ['float32', 'bfloat16'], out.stdout
  for r in results:
    assert r['calls'] == ['20,128'] and r['gathered'] == ['128', '64,128'], r
    assert r['att_calls'] and not r['att_gathers'], r
    assert r['err'] == 0 and r['att_err'] == 0, r  # the same rows through the same kernel


def test_kernel_sources_ship_with_the_package():
  """A non-editable install builds from the installed package: every source and header must be package data."""
  import fnmatch
  import pathlib
  import tomllib

  pyproject = tomllib.loads((pathlib.Path(__file__).parents[1] / 'pyproject.toml').read_text())
  patterns = pyproject['tool']['setuptools']['package-data']['vggt_occ_jax']
  for name in cpu_kernels.SOURCES + cpu_kernels.HEADERS:
    path = f'ops/csrc/{name}'
    assert (cpu_kernels.CSRC / name).exists(), path
    assert any(fnmatch.fnmatch(path, p) for p in patterns), f'{path} is not in package-data {patterns}'
