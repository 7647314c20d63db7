"""SurroundOcc metrics against the upstream fixtures, and the absent-class conventions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import fixture_params, occ_fixtures

from configs import synthetic_tiny
from vggt_occ_jax import config
from vggt_occ_jax import metrics as metrics_lib
from vggt_occ_jax.train.evaluate import results_table

_counts = jax.jit(lambda p, g: metrics_lib.confusion_counts(p, g, 17, 255))


@pytest.mark.parametrize('path', fixture_params(occ_fixtures('metrics')))
def test_metrics_match_fixture(path):
  d = np.load(path)
  metrics = metrics_lib.OccMetrics(17, 255)
  for s in range(d['gt'].shape[0]):
    counts = np.asarray(_counts(jnp.asarray(d['pred'][s]), jnp.asarray(d['gt'][s])))
    np.testing.assert_array_equal(counts, d['per_sample_scores'][s])
    metrics.update_counts(counts)
  np.testing.assert_array_equal(metrics.counts, d['per_sample_scores'].astype(np.int64).sum(0))
  r = metrics.compute()
  # Same float64 ratios of the same integer counts.
  np.testing.assert_allclose(np.r_[r['iou'], r['per_class']], d['iou_per_class_f64'], rtol=1e-12)
  np.testing.assert_allclose(r['miou'], float(d['miou_f64']), rtol=1e-12, equal_nan=True)
  np.testing.assert_allclose(r['iou'], float(d['geo_iou_f64']), rtol=1e-12)
  # GaussRender / GaussianFormer accumulate in float32 and report percent.
  g = metrics.compute('gaussrender')
  for key in ('gaussrender', 'gaussianformer'):
    if f'{key}_miou_f64' in d.files:
      np.testing.assert_allclose(100 * g['miou'], float(d[f'{key}_miou_f64']), rtol=1e-6)
      np.testing.assert_allclose(100 * g['iou'], float(d[f'{key}_iou_f64']), rtol=1e-6)


def test_streaming_batched_update_equals_per_sample():
  rng = np.random.default_rng(0)
  gt = rng.choice([0, 1, 2, 5, 255], size=(3, 6, 6, 2)).astype(np.uint8)
  pred = rng.integers(0, 17, size=gt.shape)
  a, b = metrics_lib.OccMetrics(17, 255), metrics_lib.OccMetrics(17, 255)
  a.update(pred, gt)
  for s in range(3):
    b.update(pred[s:s + 1], gt[s:s + 1])
  np.testing.assert_array_equal(a.counts, b.counts)


def test_absent_class_conventions_and_table():
  gt = np.zeros((1, 4, 4, 2), np.uint8)
  gt[0, :2] = 1
  pred = np.zeros_like(gt)
  pred[0, :2] = 1
  pred[0, 3, 3, 1] = 2        # class 2 predicted, never in GT
  m = metrics_lib.OccMetrics(17, 255)
  m.update(pred, gt)
  s = m.compute()
  assert s['per_class'][0] == 1.0 and s['per_class'][1] == 0.0 and np.isnan(s['per_class'][2])
  assert np.isnan(s['miou'])
  g = m.compute('gaussrender')
  assert g['per_class'][1] == 1.0 and g['per_class'][2] == 1.0
  np.testing.assert_allclose(g['miou'], 1.0)
  space = config.parse(synthetic_tiny.get_config()).data.label_space
  table = results_table({'x': dict(g, per_class=list(g['per_class']))}, space).splitlines()
  assert len(table) == 3 and table[0].split('|')[4].strip() == 'barrier'
  assert table[0].split('|')[-2].strip() == 'vegetation'
