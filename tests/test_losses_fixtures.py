"""Losses and multiscale labels against the upstream SurroundOcc / GaussianFormer fixtures."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import fixture_params, occ_fixtures

from vggt_occ_jax import losses

# f32 port vs f32 torch reference: the fixture's own f32-vs-f64 spread is <= 3e-7 relative.
RTOL, ATOL = 1e-5, 1e-7

LOSSES = dict(
    ce=lambda l, y, w: losses.cross_entropy(l, y),
    ce_weighted=lambda l, y, w: losses.cross_entropy(l, y, class_weights=w),
    ce_ls=lambda l, y, w: losses.cross_entropy(l, y, label_smoothing=0.1),
    ce_ls_weighted=lambda l, y, w: losses.cross_entropy(l, y, class_weights=w, label_smoothing=0.1),
    sem_scal=lambda l, y, w: losses.sem_scal_loss(l, y),
    geo_scal=lambda l, y, w: losses.geo_scal_loss(l, y),
    lovasz_softmax=lambda l, y, w: losses.lovasz_softmax(l, y, classes='present'),
    lovasz_softmax_all=lambda l, y, w: losses.lovasz_softmax(l, y, classes='all'),
    lovasz_softmax_ignore_free=lambda l, y, w: losses.lovasz_softmax(l, y, ignore=(255, 0)),
)
# Berman's 4-D reference gives the same numbers as GaussianFormer's 5-D variant.
LOSSES['lovasz_softmax_berman4d'] = LOSSES['lovasz_softmax']


@functools.cache
def _vg(fn):
  return jax.jit(jax.value_and_grad(fn))


def _cl(x):
  """[B,C,X,Y,Z] -> [B,X,Y,Z,C]."""
  return jnp.asarray(np.moveaxis(x, 1, -1))


@pytest.mark.parametrize('path', fixture_params(occ_fixtures('losses')))
def test_losses_match_fixture(path):
  d = np.load(path)
  logits, target = _cl(d['logits']), jnp.asarray(d['target'])
  names = [k for k in LOSSES if k in d.files]
  assert names
  for name in names:
    value, grad = _vg(LOSSES[name])(logits, target, jnp.asarray(d['class_weights']))
    np.testing.assert_allclose(float(value), float(d[name]), rtol=RTOL, err_msg=name)
    np.testing.assert_allclose(np.moveaxis(np.asarray(grad), -1, 1), d[f'grad_{name}'], rtol=RTOL, atol=ATOL,
                               err_msg=name)
  if 'surroundocc_scale_loss' in d.files:
    parts = losses.scale_loss(logits, target, terms=('ce', 'sem_scal', 'geo_scal'), label_smoothing=0.0)
    np.testing.assert_allclose(float(sum(parts.values())), float(d['surroundocc_scale_loss']), rtol=RTOL)


def _dense_from_sparse(sparse, shape):
  """SurroundOcc LoadOccupancy + gt_to_voxel: label 0 (noise) -> 255, unlisted -> 0."""
  dense = np.zeros(shape, np.uint8)
  lab = np.where(sparse[:, 3] == 0, 255, sparse[:, 3])
  dense[sparse[:, 0], sparse[:, 1], sparse[:, 2]] = lab
  return dense


def _levels(d):
  return sorted(int(k[len('gt_level'):]) for k in d.files if k.startswith('gt_level'))


@pytest.mark.parametrize('path', fixture_params(occ_fixtures('multiscale')))
def test_multiscale_labels_exact(path):
  d = np.load(path)
  levels = _levels(d)
  fine = d[f'gt_level{levels[-1]}']
  sparse = [d[k] for k in sorted(k for k in d.files if k.startswith('gt_sparse_'))]
  dense = np.stack([_dense_from_sparse(s, fine.shape[1:]) for s in sparse])
  np.testing.assert_array_equal(dense, fine)
  for lvl in levels:
    ratio = fine.shape[1] // d[f'gt_level{lvl}'].shape[1]
    got = jax.jit(losses.multiscale_labels, static_argnums=1)(jnp.asarray(fine), ratio)
    assert got.dtype == jnp.uint8
    np.testing.assert_array_equal(np.asarray(got), d[f'gt_level{lvl}'])


@pytest.mark.parametrize('path', fixture_params(occ_fixtures('multiscale')))
def test_multiscale_surroundocc_total(path):
  """The deep-supervision mechanism with SurroundOcc's settings: weights 0.5**(L-1-s), CE+sem+geo, no smoothing."""
  d = np.load(path)
  levels = _levels(d)
  fine = jnp.asarray(d[f'gt_level{levels[-1]}'])
  preds = [_cl(d[f'pred_level{i}']) for i in levels]
  weights = tuple(0.5 ** (len(levels) - 1 - i) for i in range(len(levels)))

  def f(ps):
    return losses.occupancy_loss(ps, fine, scale_weights=weights, label_smoothing=0.0,
                                 terms=('ce', 'sem_scal', 'geo_scal'))

  (total, parts), grads = jax.jit(jax.value_and_grad(f, has_aux=True))(preds)
  np.testing.assert_allclose(float(total), float(d['loss_total']), rtol=RTOL)
  for s, i in enumerate(levels):
    np.testing.assert_allclose(float(parts[f'scale{s}']), float(d[f'loss_occ_{i}']), rtol=RTOL)
    np.testing.assert_allclose(np.moveaxis(np.asarray(grads[s]), -1, 1), d[f'grad_total_level{i}'],
                               rtol=RTOL, atol=ATOL)
