"""The per-voxel class prior against a hand count on a toy dataset."""

import dataclasses

import numpy as np

from configs import synthetic_tiny
from vggt_occ_jax import config
from vggt_occ_jax.train import prior


def _toy_labels():
  """Three 2x1x2 samples; voxel by voxel the labels are listed in the comments of the test."""
  a = np.array([[[3, 0]], [[255, 7]]], np.uint8)
  b = np.array([[[3, 5]], [[255, 7]]], np.uint8)
  c = np.array([[[4, 5]], [[255, 0]]], np.uint8)
  return [a[None], np.stack([b, c])]  # batches of 1 and 2 samples


def test_prior_equals_hand_count():
  counts = prior.label_counts(_toy_labels(), 17, 255)
  assert counts.shape == (2, 1, 2, 17)
  # voxel (0,0,0): 3,3,4 -> 3; (0,0,1): 0,5,5 -> 5; (1,0,0): all ignored -> 0 (free); (1,0,1): 7,7,0 -> 7.
  assert counts[0, 0, 0, 3] == 2 and counts[0, 0, 0, 4] == 1 and counts[0, 0, 0].sum() == 3
  assert counts[1, 0, 0].sum() == 0
  np.testing.assert_array_equal(prior.prior_from_counts(counts, 0), np.array([[[3, 5]], [[0, 7]]], np.uint8))


def test_prior_ties_go_to_the_lowest_label():
  counts = prior.label_counts([np.array([[[[2, 9]]], [[[9, 2]]]], np.uint8)], 17, 255)  # [2,1,1,2]
  np.testing.assert_array_equal(prior.prior_from_counts(counts, 0), np.array([[[2, 2]]], np.uint8))


def test_prior_ties_with_free_go_to_free():
  """Occ3D's free is the last label (17): a tie with it, or a voxel never labelled, is free, not `others` (0)."""
  counts = prior.label_counts([np.array([[[[0, 17, 255]]], [[[17, 3, 255]]]], np.uint8)], 18, 255)  # [2,1,1,3]
  np.testing.assert_array_equal(prior.prior_from_counts(counts, 17), np.array([[[17, 17, 17]]], np.uint8))


def test_class_prior_is_cached_and_evaluated(tmp_path, monkeypatch):
  calls = []

  def fake_split_labels(data_cfg, split, **kw):
    calls.append(split)
    labels = _toy_labels() if split == 'train' else [np.array([[[[3, 5]], [[7, 7]]]], np.uint8)]
    return iter([dict(occ=occ) for occ in labels])

  monkeypatch.setattr(prior, 'split_labels', fake_split_labels)
  cfg = dataclasses.replace(config.parse(synthetic_tiny.get_config()).data, root=str(tmp_path), train_info='t.pkl',
                            grid_size=(2, 1, 2), pc_range=(0.0, 0.0, 0.0, 1.0, 1.0, 1.0))
  first = prior.class_prior(cfg, progress=False)
  second = prior.class_prior(cfg, progress=False)
  assert calls == ['train'], 'the second call must read the cache'
  np.testing.assert_array_equal(first, second)
  # val gt [[3,5],[7,7]] vs prior [[3,5],[0,7]]: occupied tp 3 / gt 4 / pred 3 -> IoU 3/4; classes 3 and 5
  # exact (1), class 7: tp 1, gt 2, pred 1 -> 1/2.
  m = prior.prior_metrics(cfg, 'val', progress=False)
  np.testing.assert_allclose(m['iou'], 0.75)
  per_class = np.asarray(m['per_class'], np.float64)
  np.testing.assert_allclose(per_class[[2, 4, 6]], [1.0, 1.0, 0.5])
