"""The Occ3D-nuScenes metric against the official challenge code's results (fixtures occ3d/occ3d_metrics_*.npz:
Metric_mIoU of CVPR2023-3D-Occupancy-Prediction@4781df9 with the camera mask, the LiDAR mask and no mask)."""

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import find, fixture_params

from configs import label_spaces
from vggt_occ_jax import config
from vggt_occ_jax import metrics as metrics_lib
from vggt_occ_jax.train import evaluate as ev

SPACE = config.from_dict(config.LabelSpaceConfig, label_spaces.occ3d(), 'config.data.label_space')
PREFIX = dict(camera='camera_mask', lidar='lidar_mask', none='no_mask')


@pytest.mark.parametrize('path', fixture_params(find('occ3d/occ3d_metrics_*.npz')))
def test_occ3d_metric_equals_the_official_one(path):
  d = np.load(path)
  per_sample, batched = metrics_lib.Occ3DMetrics(18, SPACE.free), metrics_lib.Occ3DMetrics(18, SPACE.free)
  for s in range(len(d['gt'])):  # streaming, one sample at a time, as Metric_mIoU.add_batch
    per_sample.update(d['pred'][s:s + 1], d['gt'][s:s + 1], d['mask_camera'][s:s + 1], d['mask_lidar'][s:s + 1])
  batched.update(d['pred'], d['gt'], d['mask_camera'].astype(np.uint8), d['mask_lidar'].astype(np.uint8))
  np.testing.assert_array_equal(per_sample.hist, batched.hist)  # uint8 0/1 masks select like the bool ones
  for mask, prefix in PREFIX.items():
    np.testing.assert_array_equal(per_sample.hist[metrics_lib.OCC3D_MASKS.index(mask)], d[f'{prefix}_hist'])
    r = per_sample.compute(mask)
    # Same float64 operations on the same integer counts: bit-equal, NaN (class 2, never predicted nor in GT
    # under the mask) included.
    np.testing.assert_array_equal(r['per_class'], d[f'{prefix}_per_class_iou'])
    assert r['miou'] == float(d[f'{prefix}_miou']), (mask, r['miou'], float(d[f'{prefix}_miou']))


@pytest.mark.parametrize('path', fixture_params(find('occ3d/occ3d_metrics_*.npz')))
def test_eval_counts_and_table_of_the_occ3d_label_space(path):
  """The eval step's counts (evaluate.batch_counts) and metrics dict equal the fixture; the table has the 17
  classes (others first, free left out) after the camera-mask mIoU."""
  d = np.load(path)
  labels = dict(occ=jnp.asarray(d['gt']), mask_camera=jnp.asarray(d['mask_camera'].astype(np.uint8)),
                mask_lidar=jnp.asarray(d['mask_lidar'].astype(np.uint8)))
  counts = np.asarray(ev.batch_counts(jnp.asarray(d['pred'], jnp.int32), labels, SPACE))
  assert counts.shape == ev.count_shape(SPACE)
  m = ev.metrics_from_counts(counts, SPACE)
  assert m['miou'] == float(d['camera_mask_miou']) and m['miou_lidar'] == float(d['lidar_mask_miou'])
  assert m['miou_none'] == float(d['no_mask_miou'])
  np.testing.assert_array_equal(m['per_class'], d['camera_mask_per_class_iou'][:17])
  head, _, row = ev.results_table({'x': m}, SPACE).splitlines()
  cols = [c.strip() for c in head.split('|')[1:-1]]
  assert cols[:4] == ['Method', 'mIoU', 'others', 'barrier'] and cols[-1] == 'vegetation' and len(cols) == 19
  assert row.split('|')[2].strip() == f'{100 * float(d["camera_mask_miou"]):.2f}'


def test_masks_are_booleans_and_ignore_is_not_counted():
  gt = np.array([[[[3, 17, 255, 4]]]], np.uint8)  # [1,1,1,4]
  pred = np.array([[[[3, 3, 3, 17]]]], np.int32)
  hist = np.asarray(metrics_lib.confusion_matrix(jnp.asarray(pred), jnp.asarray(gt), 18,
                                                 jnp.asarray(np.array([[[[2, 1, 1, 0]]]], np.uint8))))
  assert hist.sum() == 2 and hist[3, 3] == 1 and hist[17, 3] == 1  # mask value 2 counts as True; 255 never
