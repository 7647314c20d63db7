"""The paper's 3-scale total and degenerate levels (no free / no occupied / all ignored)."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vggt_occ_jax import losses


def _manual_total(logits_list, occ):
  total = 0.0
  for lg, w in zip(logits_list, (0.5, 0.75, 1.0)):
    y = losses.multiscale_labels(occ, occ.shape[1] // lg.shape[1])
    total += w * (losses.cross_entropy(lg, y, label_smoothing=0.1) + losses.sem_scal_loss(lg, y)
                  + losses.geo_scal_loss(lg, y) + losses.lovasz_softmax(lg, y))
  return total


def test_paper_total_three_scales():
  rng = np.random.default_rng(0)
  occ = rng.choice([0, 0, 0, 1, 4, 11, 16, 255], size=(2, 8, 8, 4)).astype(np.uint8)
  logits = [jnp.asarray(rng.normal(size=(2, 8 // r, 8 // r, 4 // r, 17)), jnp.float32) for r in (4, 2, 1)]
  total, parts = jax.jit(losses.occupancy_loss)(logits, jnp.asarray(occ))
  # Same f32 ops in a different summation order.
  np.testing.assert_allclose(float(total), float(jax.jit(_manual_total)(logits, jnp.asarray(occ))), rtol=1e-6)
  np.testing.assert_allclose(float(sum(parts[t] for t in losses.TERMS)), float(total), rtol=1e-6)
  np.testing.assert_allclose(float(sum(parts[f'scale{s}'] for s in range(3))), float(total), rtol=1e-6)


@pytest.mark.parametrize('fill', [0, 7, 255], ids=['all_free', 'all_occupied', 'all_ignored'])
def test_degenerate_levels_finite(fill):
  occ = jnp.full((1, 4, 4, 2), fill, jnp.uint8)
  logits = [jnp.asarray(np.random.default_rng(1).normal(size=(1, 4 // r, 4 // r, 2 // r, 17)), jnp.float32)
            for r in (2, 1)]
  f = lambda ls: losses.occupancy_loss(ls, occ, scale_weights=(0.5, 1.0))[0]
  value, grads = jax.jit(jax.value_and_grad(f))(logits)
  assert np.isfinite(float(value))
  assert all(np.isfinite(np.asarray(g)).all() for g in grads)
  if fill == 255:
    assert float(value) == 0.0


def test_geo_scal_drops_undefined_terms():
  lg = jnp.asarray(np.random.default_rng(2).normal(size=(1, 2, 2, 2, 17)), jnp.float32)
  empty = jax.nn.softmax(lg, -1)[..., 0]
  # No occupied voxel: only specificity = mean empty probability remains.
  np.testing.assert_allclose(float(losses.geo_scal_loss(lg, jnp.zeros((1, 2, 2, 2), jnp.uint8))),
                             -np.log(float(empty.mean())), rtol=1e-6)


def test_multiscale_noise_wins_and_free():
  occ = np.zeros((1, 4, 4, 4), np.uint8)
  occ[0, 0, 0, 0] = 3      # block (0,0,0): 3 then noise at a larger index -> 255
  occ[0, 1, 1, 1] = 255
  occ[0, 2, 2, 3] = 9      # block (1,1,1): 9 at index (0,0,1) loses to 5 at (1,0,0)
  occ[0, 3, 2, 2] = 5
  got = np.asarray(losses.multiscale_labels(jnp.asarray(occ), 2))
  expect = np.zeros((1, 2, 2, 2), np.uint8)
  expect[0, 0, 0, 0], expect[0, 1, 1, 1] = 255, 5
  np.testing.assert_array_equal(got, expect)


def test_lovasz_groups_is_the_mean_of_per_group_losses():
  """groups=2 on 4 samples = mean of the Lovasz of samples (0, 1) and (2, 3) (DDP's per-device loss)."""
  rng = np.random.default_rng(2)
  occ = jnp.asarray(rng.choice([0, 0, 1, 4, 255], size=(4, 4, 4, 2)).astype(np.uint8))
  lg = jnp.asarray(rng.normal(size=(4, 4, 4, 2, 17)), jnp.float32)
  grouped = jax.jit(lambda l: losses.lovasz_softmax(l, occ, groups=2))(lg)
  each = [losses.lovasz_softmax(lg[i:i + 2], occ[i:i + 2]) for i in (0, 2)]
  np.testing.assert_allclose(float(grouped), float(np.mean(each)), rtol=1e-6)  # same f32 ops per group
  total, _ = losses.occupancy_loss([lg], occ, scale_weights=(1.0,), lovasz_groups=2)
  ref, _ = losses.occupancy_loss([lg], occ, scale_weights=(1.0,))
  np.testing.assert_allclose(float(total - ref), float(grouped - losses.lovasz_softmax(lg, occ)), rtol=1e-5,
                             atol=1e-6)  # only the Lovasz term changes


@pytest.mark.parametrize('n', [5, 24, 29])  # shorter than a block, whole blocks, a ragged last block
def test_blocked_cumsum_equals_cumsum(n):
  x = np.random.default_rng(n).normal(size=(3, n)).astype(np.float32)
  np.testing.assert_allclose(losses.blocked_cumsum(jnp.asarray(x), block=8), np.cumsum(x, -1), rtol=1e-5,
                             atol=1e-5)  # float32 sums in another order


SHARDED_CUMSUM = """
import math, re, jax, jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from vggt_occ_jax.losses import blocked_cumsum
x = jax.ShapeDtypeStruct((17, 8192), jnp.float32, sharding=NamedSharding(Mesh(jax.devices(), ('d',)), P(None, 'd')))
hlo = jax.jit(lambda x: blocked_cumsum(x, block=256)).lower(x).compile().as_text()
windows = re.findall(r'reduce-window\\(.*window=\\{size=([0-9x]+)', hlo)
print(max(math.prod(map(int, w.split('x'))) for w in windows))
"""


def test_blocked_cumsum_keeps_short_windows_when_sharded():
  """On 8 devices with the scanned axis sharded, XLA's plain cumsum becomes one 8192-wide reduce-window."""
  env = dict(os.environ, JAX_PLATFORMS='cpu', XLA_FLAGS='--xla_force_host_platform_device_count=8')
  out = subprocess.run([sys.executable, '-c', SHARDED_CUMSUM], env=env, capture_output=True, text=True, check=True)
  assert int(out.stdout.split()[-1]) <= 256, out.stdout
