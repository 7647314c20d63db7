"""Synthetic scenes: generation, determinism, the round trip through the real loader, class coverage."""

import dataclasses
import os
import pickle

import numpy as np
import pytest

from configs import synthetic_tiny
from vggt_occ_jax import config
from vggt_occ_jax.data import pipeline, rig, surroundocc, synthetic
from vggt_occ_jax.data.synthetic import __main__ as synthetic_cli

SPLITS = ('train', 'val')


def tiny_cfg(root, num_train=4, num_val=2, **kw):
  """The default config's (typed) data section, pointed at `root` with few samples."""
  cfg = synthetic_tiny.get_config()
  data = cfg.data
  data.root = str(root)
  data.synthetic.num_train, data.synthetic.num_val = num_train, num_val
  data.batch_size, data.num_workers = 2, 0
  data.synthetic.workers = 1  # generation in-process: no spawn start-up in tests
  data.update(kw)
  return config.parse(cfg).data


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
  cfg = tiny_cfg(tmp_path_factory.mktemp('syn'))
  paths = synthetic.generate_dataset(cfg, cfg.root, progress=False, workers=1)
  return cfg, paths


def test_layout_and_info_fields(dataset):
  cfg, paths = dataset
  for split, n in zip(SPLITS, (cfg.synthetic.num_train, cfg.synthetic.num_val)):
    assert paths[split] == pipeline.info_path(cfg, split)
    infos = surroundocc.load_infos(paths[split])
    assert len(infos) == n
    for info in infos:
      assert tuple(info['cams']) == surroundocc.CAM_NAMES
      for cam in info['cams'].values():
        assert os.path.isfile(os.path.join(cfg.root, cam['data_path']))
        assert cam['data_path'].startswith(f"samples/{cam['type']}/") and cam['data_path'].endswith('.jpg')
      sparse = np.load(os.path.join(cfg.root, info['occ_path']))
      assert sparse.dtype == np.int64 and sparse.shape[1] == 4
      flat = np.ravel_multi_index(tuple(sparse[:, :3].T), cfg.grid_size)
      assert np.all(np.diff(flat) > 0)  # unique rows in C order, as SurroundOcc's GT


def test_deterministic_by_seed(dataset, tmp_path):
  cfg, _ = dataset
  job = (synthetic.plain_config(cfg), 'train', 1, str(tmp_path))
  infos = synthetic.scene_samples(job)
  for info in infos:
    a = np.load(os.path.join(cfg.root, info['occ_path']))
    np.testing.assert_array_equal(a, np.load(os.path.join(tmp_path, info['occ_path'])))
    for cam in info['cams'].values():
      with open(os.path.join(cfg.root, cam['data_path']), 'rb') as f1, \
           open(os.path.join(tmp_path, cam['data_path']), 'rb') as f2:
        assert f1.read() == f2.read()
  other = synthetic.make_scene(synthetic.scene_rng(cfg.synthetic.seed + 1, 'train', 1))
  assert not np.allclose(other.centre[:3], synthetic.make_scene(synthetic.scene_rng(cfg.synthetic.seed, 'train', 1)
                                                                 ).centre[:3])


def test_round_trip_labels_and_projections(dataset):
  """Loader labels == the generator's voxelisation; generator surface points re-project onto their pixels."""
  cfg, _ = dataset
  src = pipeline.make_source(cfg, 'train')
  frames = cfg.synthetic.frames_per_scene
  hw = tuple(cfg.image_size)
  k, cam2lidar = rig.rig(hw)
  agree, occupied = [], []
  for i in range(len(src)):
    sample = src[i]
    scene_id, f = divmod(i, frames)
    scene = synthetic.make_scene(synthetic.scene_rng(cfg.synthetic.seed, 'train', scene_id), frames)
    origin = scene.ego_path[f]
    np.testing.assert_array_equal(sample['occ'], synthetic.voxelize(scene, cfg.grid_size, cfg.pc_range, origin))
    lidar2world = rig.pose(np.eye(3), origin)
    for c in range(6):
      _, label, depth = synthetic.render(scene, k[c], lidar2world @ cam2lidar[c], hw, flat=True)
      v, u = np.nonzero(np.isfinite(depth) & (label > 0))
      cam = depth[v, u, None] * (np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1) @ np.linalg.inv(k[c]).T)
      pts = cam @ cam2lidar[c][:3, :3].T + cam2lidar[c][:3, 3]  # generator's own LiDAR-frame surface points
      l2c = sample['lidar2cam'][c].astype(np.float64)
      uvw = (pts @ l2c[:3, :3].T + l2c[:3, 3]) @ sample['intrinsics'][c].astype(np.float64).T
      np.testing.assert_allclose(uvw[:, :2] / uvw[:, 2:], np.stack([u + 0.5, v + 0.5], -1), atol=1e-3)
      lo = np.asarray(cfg.pc_range[:3])
      idx = np.floor((pts - lo) / ((np.asarray(cfg.pc_range[3:]) - lo) / cfg.grid_size)).astype(int)
      ok = np.all((idx >= 0) & (idx < cfg.grid_size), 1)
      voxel = sample['occ'][tuple(idx[ok].T)]
      occupied.append(np.mean(voxel > 0))
      agree.append(np.mean(voxel == label[v, u][ok]))
  # Surfaces lie in labelled voxels (misses: box corners cutting a voxel thinner than the half-voxel sampling
  # step, sloped ground crossing a layer inside its column); the class is the voxel's unless another class
  # shares the 2 m voxel (objects over ground, or a ground class boundary: a ground voxel takes
  # the class under its centre).
  assert np.min(occupied) > 0.98 and np.mean(occupied) > 0.995, occupied
  assert np.mean(agree) > 0.8, agree


def test_temporal_previous_keyframe(dataset):
  cfg, _ = dataset
  cfg = dataclasses.replace(cfg, num_frames=2)
  src = pipeline.make_source(cfg, 'train')
  first, second = src[0], src[1]  # frames 0 and 1 of scene 0
  np.testing.assert_array_equal(first['images'][6:], first['images'][:6])
  np.testing.assert_array_equal(second['images'][6:], first['images'][:6])
  # A world point seen from frame 0's cameras through frame 1's LiDAR frame: same pixel.
  scene = synthetic.make_scene(synthetic.scene_rng(cfg.synthetic.seed, 'train', 0), 2)
  shift = scene.ego_path[1] - scene.ego_path[0]
  pts = np.random.default_rng(0).uniform(-20, 20, (100, 3))
  for c in range(6):
    for s, p in ((first, pts), (second, pts - shift)):
      l2c = s['lidar2cam'][6 + c].astype(np.float64)
      uvw = (p @ l2c[:3, :3].T + l2c[:3, 3]) @ s['intrinsics'][6 + c].astype(np.float64).T
      if s is first:
        ref = uvw
      else:
        np.testing.assert_allclose(uvw, ref, atol=2e-3)  # float32 extrinsics, points up to 20 m away


def test_every_class_and_a_weak_per_voxel_prior():
  """All 16 classes occur; the per-voxel majority class of 24 scenes predicts 12 others poorly."""
  grid, pcr = (48, 48, 8), (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
  labels = np.stack([synthetic.voxelize(synthetic.make_scene(np.random.default_rng(i)), grid, pcr)
                     for i in range(36)])
  counts = np.bincount(labels.ravel(), minlength=17)
  assert np.all(counts[1:17] > 0), counts
  assert all(len(np.unique(l)) >= 14 for l in labels[:6])  # most classes in every scene
  votes = np.stack([(labels[:24] == c).sum(0) for c in range(17)])
  prior = votes.argmax(0)
  ious = []
  for c in range(1, 17):
    inter = np.sum((prior == c) & (labels[24:] == c))
    union = np.sum((prior == c) | (labels[24:] == c))
    ious.append(inter / union)
  assert np.mean(ious) < 0.2, ious  # mIoU of the prior


def test_ensure_dataset_generates_once(tmp_path):
  cfg = tiny_cfg(tmp_path, num_train=1, num_val=1)
  cfg = dataclasses.replace(cfg, synthetic=dataclasses.replace(cfg.synthetic, frames_per_scene=1))
  paths = synthetic.ensure_dataset(cfg, progress=False)
  stamp = os.path.getmtime(paths['train'])
  assert synthetic.ensure_dataset(cfg, progress=False) == paths
  assert os.path.getmtime(paths['train']) == stamp
  cfg = dataclasses.replace(cfg, synthetic=dataclasses.replace(cfg.synthetic, seed=cfg.synthetic.seed + 1))
  synthetic.ensure_dataset(cfg, progress=False)
  with open(paths['train'], 'rb') as f:
    assert pickle.load(f)['metadata']['config']['synthetic']['seed'] == cfg.synthetic.seed


def test_cli(tmp_path):
  cfg_file = tmp_path / 'cfg.py'
  cfg_file.write_text(
    'from configs import synthetic_tiny\n'
    'def get_config():\n'
    '  c = synthetic_tiny.get_config()\n'
    '  c.data.synthetic.num_train, c.data.synthetic.num_val = 1, 1\n'
    '  return c\n')
  synthetic_cli.main(['--config', str(cfg_file), '--root', str(tmp_path / 'out'), '--workers', '1'])
  assert (tmp_path / 'out' / 'infos_train.pkl').is_file() and (tmp_path / 'out' / 'infos_val.pkl').is_file()
