"""The AMX CPU kernels (ops/cpu_kernels.py, ops/csrc): against float64 references, and how the dispatch picks them.

The kernels need a CPU with AMX-BF16; on one without, the tests that run them are skipped (the hardware, not a
fixture, is missing) and the dispatch test checks that 'auto' does not pick them.
"""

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
  monkeypatch.setenv('VGGT_OCC_CPU_KERNELS', '0')
  assert backend.attention_impl('cpu', jnp.bfloat16, 64) == 'chunked'
  assert backend.linear_impl('cpu') == 'xla'
  with pytest.raises(cpu_kernels.KernelUnavailable, match='VGGT_OCC_CPU_KERNELS=0'):
    cpu_kernels.require()


@AMX
@pytest.mark.parametrize('m, k, n, bias', [(37, 64, 96, True), (64, 1024, 288, True), (5, 32, 32, False)])
def test_linear_matches_xla_and_float64(m, k, n, bias):
  rng = np.random.default_rng(3)
  x = jnp.asarray(rng.standard_normal((m, k)), jnp.bfloat16)
  w = jnp.asarray(rng.standard_normal((k, n)) / np.sqrt(k), jnp.bfloat16)
  b = jnp.asarray(rng.standard_normal(n) if bias else np.zeros(n), jnp.bfloat16)
  y = np.asarray(jax.jit(cpu_kernels.linear_bf16)(x, w, b), np.float64)
  xla = np.asarray(jax.jit(linear._xla_dense)(x, w, b), np.float64)
  ref = np.asarray(x, np.float64) @ np.asarray(w, np.float64) + np.asarray(b, np.float64)
  # one bf16 rounding of a float32 sum: half a bf16 ulp (2^-9 relative) plus float32 accumulation
  assert np.all(np.abs(y - ref) <= 2**-8 * np.abs(ref) + 1e-4 * np.sqrt(k))
  assert np.all(np.abs(y - xla) <= 2**-7 * np.abs(xla) + 1e-4 * np.sqrt(k))  # at most one ulp apart


@AMX
def test_linear_layer_uses_kernel_with_xla_gradients(monkeypatch):
  """models/linear.Linear in bf16 runs the kernel on any leading shape; its gradients are the XLA form's."""
  layer = linear.Linear(64, 96, policy=Policy.named('bfloat16'), rngs=nnx.Rngs(0))
  x = jax.random.normal(jax.random.key(1), (2, 7, 64), jnp.float32).astype(jnp.bfloat16)
  g = jax.random.normal(jax.random.key(2), (2, 7, 96), jnp.float32)

  def run():
    graphdef, params = nnx.split(layer)
    loss = lambda p, x: jnp.sum(nnx.merge(graphdef, p)(x).astype(jnp.float32) * g)
    f = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    return f.lower(params, x).as_text(), f(params, x)

  hlo, (value, grads) = run()
  assert 'vggt_occ_linear_bf16' in hlo
  monkeypatch.setenv('VGGT_OCC_CPU_KERNELS', '0')
  hlo_xla, (value_xla, grads_xla) = run()
  assert 'vggt_occ_linear_bf16' not in hlo_xla
  np.testing.assert_allclose(value, value_xla, rtol=1e-2)
  for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(grads_xla)):
    np.testing.assert_array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32))


@AMX
def test_kernel_results_keep_the_mesh():
  """FFI results carry the inputs' mesh: the TPU program traced beside the CPU branch (splash attention's
  shard_map) looks for it in the types of what the Linear layers return."""
  mesh = jax.make_mesh((1,), ('data',), axis_types=(jax.sharding.AxisType.Auto,))
  spec = lambda shape: jax.ShapeDtypeStruct(shape, jnp.bfloat16, sharding=jax.NamedSharding(mesh, jax.P()))
  layer = linear.Linear(64, 96, policy=Policy.named('bfloat16'), rngs=nnx.Rngs(0))
  graphdef, params = nnx.split(layer)
  seen = []

  def f(x, q):
    y = nnx.merge(graphdef, params)(x)
    out, lse = cpu_kernels.attention(q, q, q)
    seen.extend(jax.typeof(a).sharding.mesh.empty for a in (y, out, lse))
    return y

  jax.jit(f).lower(spec((2, 7, 64)), spec((1, 16, 2, 32)))
  assert seen == [False, False, False]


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
