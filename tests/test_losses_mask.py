"""train.loss_mask: every loss term at every scale on the visible voxels only, against a reference computation
(the coarse labels and masks by a loop over the blocks, each term on the visible voxels alone)."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vggt_occ_jax import losses

FREE, IGNORE, C = 17, 255, 18  # Occ3D's label space
GRID = (8, 8, 4)


def _reference_coarse(occ, mask, r):
  """Per coarse voxel: visible iff a child is; label of the visible non-free child with the largest fine linear
  index (C order of the offsets inside the block), free if every visible child is free; IGNORE if invisible."""
  b, x, y, z = occ.shape
  out = np.full((b, x // r, y // r, z // r), IGNORE, np.uint8)
  for n, i, j, k in itertools.product(range(b), range(x // r), range(y // r), range(z // r)):
    children = [(i * r + a, j * r + c, k * r + d) for a, c, d in itertools.product(range(r), repeat=3)]
    visible = [p for p in children if mask[(n, *p)]]
    if visible:
      occupied = [p for p in visible if occ[(n, *p)] != FREE]
      out[n, i, j, k] = occ[(n, *max(occupied))] if occupied else FREE
  return out


def _terms(logits, labels):
  return losses.scale_loss(jnp.asarray(logits), jnp.asarray(labels), label_smoothing=0.1, free=FREE, ignore=IGNORE)


@pytest.fixture(scope='module')
def data():
  rng = np.random.default_rng(0)
  occ = rng.choice([0, 3, 4, 11, 15, 16, 17, 17, 17, 17, 255], size=(2, *GRID)).astype(np.uint8)
  mask = (rng.random(occ.shape) < 0.45).astype(np.uint8)
  mask[0, :4, :4] = 0  # S0 voxel (0,0,0) (ratio 4) has no visible child
  logits = [rng.normal(size=(2, GRID[0] // r, GRID[1] // r, GRID[2] // r, C)).astype(np.float32) for r in (4, 2, 1)]
  return occ, mask, logits


@pytest.mark.parametrize('r', [1, 2, 4])
def test_coarse_labels_follow_the_visible_children(data, r):
  occ, mask, _ = data
  got = np.asarray(losses.multiscale_labels(jnp.asarray(occ), r, free=FREE, mask=jnp.asarray(mask), ignore=IGNORE))
  ref = np.where(mask, occ, IGNORE) if r == 1 else _reference_coarse(occ, mask, r)
  np.testing.assert_array_equal(got, ref)
  if r == 4:
    assert got[0, 0, 0, 0] == IGNORE


def test_masked_loss_equals_the_terms_on_the_visible_voxels_alone(data):
  """occupancy_loss(mask=...) = sum_s w_s * terms(logits_s[visible_s], labels_s[visible_s]), term by term and scale
  by scale, with visible_s / labels_s from the reference; gradients are zero on invisible voxels."""
  occ, mask, logits = data
  weights = (0.5, 0.75, 1.0)
  total, parts = jax.jit(lambda ls: losses.occupancy_loss(
      ls, jnp.asarray(occ), scale_weights=weights, label_smoothing=0.1, free=FREE, ignore=IGNORE,
      mask=jnp.asarray(mask)))([jnp.asarray(l) for l in logits])
  ref_total = 0.0
  for s, (lg, w) in enumerate(zip(logits, weights)):
    r = GRID[0] // lg.shape[1]
    lab = np.where(mask, occ, IGNORE) if r == 1 else _reference_coarse(occ, mask, r)
    keep = lab != IGNORE
    # The visible voxels alone, as a [1, N, 1, 1] batch: no ignore label left anywhere.
    ref = _terms(lg[keep][None, :, None, None], lab[keep][None, :, None, None])
    scale_total = w * sum(float(v) for v in ref.values())
    np.testing.assert_allclose(float(parts[f'scale{s}']), scale_total, rtol=2e-6)
    ref_total += scale_total
  np.testing.assert_allclose(float(total), ref_total, rtol=2e-6)
  grads = jax.grad(lambda ls: losses.occupancy_loss(
      ls, jnp.asarray(occ), free=FREE, ignore=IGNORE, mask=jnp.asarray(mask))[0])([jnp.asarray(l) for l in logits])
  invisible = ~np.asarray(mask, bool)
  assert np.all(np.asarray(grads[-1])[invisible] == 0) and np.abs(np.asarray(grads[-1])[~invisible]).max() > 0
  assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)


def test_without_a_mask_nothing_changes(data):
  occ, _, logits = data
  ls = [jnp.asarray(l) for l in logits]
  a, _ = losses.occupancy_loss(ls, jnp.asarray(occ), free=FREE)
  b, _ = losses.occupancy_loss(ls, jnp.asarray(occ), free=FREE, mask=jnp.ones(occ.shape, jnp.uint8))
  np.testing.assert_allclose(float(a), float(b), rtol=1e-6)
