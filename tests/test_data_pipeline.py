"""grain pipeline: batch format, seeded order and augmentation, checkpointing, per-process shards, workers."""

import grain
import numpy as np
import pytest
from test_data_synthetic import tiny_cfg

from vggt_occ_jax.data import pipeline, synthetic


@pytest.fixture(scope='module')
def cfg(tmp_path_factory):
  cfg = tiny_cfg(tmp_path_factory.mktemp('syn'), num_train=8, num_val=3)
  synthetic.ensure_dataset(cfg, progress=False)
  return cfg


def _batches(cfg, n, split='train', **kw):
  kw = dict(dict(seed=3, shuffle=True, process_index=0, process_count=1), **kw)
  it = iter(pipeline.make_loader(cfg, split, **kw))
  return [next(it) for _ in range(n)]


def test_batch_format(cfg):
  (b,) = _batches(cfg, 1)
  bsz, (h, w), s = cfg.batch_size, cfg.image_size, 6 * cfg.num_frames
  expect = dict(images=((bsz, s, h, w, 3), np.uint8), intrinsics=((bsz, s, 3, 3), np.float32),
                lidar2cam=((bsz, s, 4, 4), np.float32), camera_model=((bsz, s), np.int32),
                distortion=((bsz, s, 4), np.float32), occ=((bsz, *cfg.grid_size), np.uint8),
                index=((bsz,), np.int32))
  assert set(b) == set(expect)
  for key, (shape, dtype) in expect.items():
    assert b[key].shape == shape and b[key].dtype == dtype, key


def test_val_keeps_remainder_and_no_augmentation(cfg):
  batches = list(pipeline.make_loader(cfg, 'val', seed=0, shuffle=False, num_epochs=1, process_index=0,
                                      process_count=1))
  assert [len(b['index']) for b in batches] == [2, 1]
  src = pipeline.make_source(cfg, 'val')
  np.testing.assert_array_equal(batches[1]['images'][0], src[2]['images'])
  np.testing.assert_array_equal(batches[0]['intrinsics'][1], src[1]['intrinsics'])


def test_seeded_order_and_augmentation(cfg):
  a, b = _batches(cfg, 8), _batches(cfg, 8)
  for x, y in zip(a, b):
    for key in x:
      np.testing.assert_array_equal(x[key], y[key])
  c = _batches(cfg, 2, seed=4)
  assert any(not np.array_equal(x['index'], y['index']) for x, y in zip(a, c))
  # Each sample is augmented differently in each epoch (4 batches of 2 = one epoch of 8).
  first = {int(i): k for bt in a[:4] for i, k in zip(bt['index'], bt['intrinsics'])}
  second = {int(i): k for bt in a[4:] for i, k in zip(bt['index'], bt['intrinsics'])}
  assert sorted(first) == list(range(8)) and sorted(second) == list(range(8))
  assert all(not np.allclose(first[i], second[i]) for i in range(8))


def test_checkpoint_resumes_exactly(cfg, tmp_path):
  loader = pipeline.make_loader(cfg, 'train', seed=1, shuffle=True, process_index=0, process_count=1)
  it = iter(loader)
  for _ in range(3):
    next(it)
  state = it.get_state()
  (tmp_path / 'it').mkdir()
  handler = grain.checkpoint.CheckpointHandler()
  handler.save(tmp_path / 'it', args=grain.checkpoint.CheckpointSave(it))
  expected = [next(it) for _ in range(3)]
  for restore in ('state', 'handler'):
    it2 = iter(pipeline.make_loader(cfg, 'train', seed=1, shuffle=True, process_index=0, process_count=1))
    if restore == 'state':
      it2.set_state(state)
    else:
      handler.restore(tmp_path / 'it', args=grain.checkpoint.CheckpointRestore(it2))
    for want in expected:
      got = next(it2)
      for key in want:
        np.testing.assert_array_equal(got[key], want[key])


def test_process_shards_are_disjoint_and_cover(cfg):
  shards = [_batches(cfg, 4, process_index=p, process_count=2, augment_data=False) for p in range(2)]
  for bt in shards[0] + shards[1]:
    assert len(bt['index']) == cfg.batch_size // 2
  seen = [np.concatenate([b['index'] for b in s]) for s in shards]
  assert not set(seen[0][:4]) & set(seen[1][:4])  # first epoch
  assert sorted(np.concatenate([seen[0][:4], seen[1][:4]])) == list(range(8))


def test_workers_give_the_same_samples(cfg):
  """With 2 worker processes each record n gets the same sample and augmentation (only batching differs)."""
  def by_index(batches):
    return {int(i): (im, k) for b in batches for i, im, k in zip(b['index'], b['images'], b['intrinsics'])}
  ref = by_index(_batches(cfg, 4, num_workers=0))
  got = by_index(_batches(cfg, 4, num_workers=2))
  assert sorted(got) == sorted(ref) == list(range(8))
  for i, (im, k) in ref.items():
    np.testing.assert_array_equal(got[i][0], im)
    np.testing.assert_array_equal(got[i][1], k)
