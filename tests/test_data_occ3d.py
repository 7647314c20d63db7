"""The Occ3D-nuScenes layout: the synthetic set written in it, its reader (frame, masks), the real GT file through
that reader, and bad labels.npz files (an error naming the sample and the file)."""

import dataclasses
import os
import shutil

import numpy as np
import pytest
from conftest import find, fixture_params
from test_data_errors import copy_dataset, write_infos

from configs import synthetic_occ3d
from vggt_occ_jax import config
from vggt_occ_jax.data import occ3d, pipeline, rig, surroundocc, synthetic
from vggt_occ_jax.data.synthetic import dataset as synthetic_dataset
from vggt_occ_jax.data.synthetic import raycast, visibility

FREE = 17


def occ3d_cfg(root, num_train=2, num_val=2, **kw):
  """configs/synthetic_occ3d.py's (typed) data section, pointed at `root` with few samples."""
  cfg = synthetic_occ3d.get_config()
  data = cfg.data
  data.root = str(root)
  data.synthetic.num_train, data.synthetic.num_val = num_train, num_val
  data.batch_size, data.num_workers, data.synthetic.workers = 2, 0, 1
  data.update(kw)
  return config.parse(cfg).data


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
  cfg = occ3d_cfg(tmp_path_factory.mktemp('occ3d'))
  synthetic.ensure_dataset(cfg, progress=False)
  return cfg


def test_layout_and_labels(dataset):
  cfg = dataset
  infos = surroundocc.load_infos(pipeline.info_path(cfg, 'train'))
  assert len(infos) == 2 and os.path.basename(pipeline.info_path(cfg, 'val')) == 'occ_infos_temporal_val.pkl'
  for info in infos:
    assert info['occ_gt_path'] == f"gts/train-00000/{info['token']}/labels.npz" and 'occ_path' not in info
    with np.load(os.path.join(cfg.root, info['occ_gt_path'])) as f:
      assert sorted(f.files) == ['mask_camera', 'mask_lidar', 'semantics']
      sem, cam, lidar = f['semantics'], f['mask_camera'], f['mask_lidar']
    assert sem.shape == cam.shape == lidar.shape == tuple(cfg.grid_size) and sem.dtype == cam.dtype == np.uint8
    assert set(np.unique(sem)) <= set(range(1, 18)) and set(np.unique(cam)) == {0, 1} == set(np.unique(lidar))
    assert 0.05 < cam.mean() < 0.6 and np.any((sem != FREE) & (cam == 1)) and np.any((sem != FREE) & (cam == 0))
    assert np.all(cam[:, :, 0] == 0)  # the layer under the ground (ego z -1..-0.2 m) is never seen


def test_reader_gives_ego_frame_cameras_and_masks(dataset):
  cfg = dataset
  src = pipeline.make_source(cfg, 'train')
  assert isinstance(src, occ3d.Occ3DSource)
  sample = src[1]
  info = src.infos[1]
  with np.load(os.path.join(cfg.root, info['occ_gt_path'])) as f:
    np.testing.assert_array_equal(sample['occ'], f['semantics'])
    np.testing.assert_array_equal(sample['mask_camera'], f['mask_camera'])
    np.testing.assert_array_equal(sample['mask_lidar'], f['mask_lidar'])
  for c, name in enumerate(rig.CAM_NAMES):  # ego -> cam = inv(cam2ego): same keyframe, same ego pose
    cam = info['cams'][name]
    cam2ego = rig.pose(cam['sensor2ego_rotation'], cam['sensor2ego_translation'])
    np.testing.assert_allclose(sample['lidar2cam'][c].astype(np.float64) @ cam2ego, np.eye(4), atol=2e-6)


def test_labels_agree_with_the_rendered_depth(dataset):
  """Every camera pixel's ray-cast surface point (the scene rebuilt from its seed), taken into the ego frame with
  the reader's lidar2cam, lands in an occupied voxel of the labels (3 cm behind the surface)."""
  cfg = dataset
  sample = pipeline.make_source(cfg, 'train')[0]
  scene = synthetic.make_scene(synthetic.scene_rng(cfg.synthetic.seed, 'train', 0), cfg.synthetic.frames_per_scene,
                               cfg.synthetic.max_slope_deg)
  _, k, _, cam2lidar = synthetic_dataset.cameras(cfg.synthetic.rig, cfg.image_size)
  lo, vs = np.asarray(cfg.pc_range[:3]), np.asarray(cfg.voxel_size)
  hits = []
  for c in range(6):
    depth, _, _, _, _ = raycast.cast(scene, k[c], rig.pose(np.eye(3), scene.ego_path[0]) @ cam2lidar[c],
                                     cfg.image_size)
    v, u = np.nonzero(np.isfinite(depth))
    d_cam = np.stack([u + 0.5, v + 0.5, np.ones_like(u, float)], -1) @ np.linalg.inv(k[c]).T
    p_cam = d_cam * (depth[v, u] + 0.03 / np.linalg.norm(d_cam, axis=-1))[:, None]
    ego2cam = sample['lidar2cam'][c].astype(np.float64)
    p = (p_cam - ego2cam[:3, 3]) @ ego2cam[:3, :3]  # inv(ego2cam), a rotation
    idx = np.floor((p - lo) / vs).astype(int)
    ok = np.all((idx >= 0) & (idx < cfg.grid_size), -1)
    hits.append(sample['occ'][tuple(idx[ok].T)] != FREE)
  hits = np.concatenate(hits)
  assert len(hits) > 10000 and hits.mean() > 0.95, hits.mean()


def test_march_equals_a_ray_by_ray_loop():
  rng = np.random.default_rng(0)
  occupied = rng.random((10, 9, 5)) < 0.08
  pc_range = (-5.0, -4.5, -1.0, 5.0, 4.5, 1.5)
  origin = np.array([0.3, -0.2, 0.1])
  occupied[5, 4, 2] = False
  d = rng.normal(size=(300, 3))
  got = visibility.march(occupied, pc_range, origin, d, segment=7)
  lo, hi = np.asarray(pc_range[:3]), np.asarray(pc_range[3:])
  vs = (hi - lo) / occupied.shape
  step = vs.min() / 4
  ref = np.zeros_like(occupied)
  for ray in d / np.linalg.norm(d, axis=-1, keepdims=True):
    for i in range(10 ** 6):
      idx = tuple(np.floor((origin + ray * i * step - lo) / vs).astype(int))
      if not all(0 <= a < n for a, n in zip(idx, occupied.shape)):
        break
      ref[idx] = True
      if occupied[idx]:
        break
  np.testing.assert_array_equal(got, ref)
  with pytest.raises(ValueError, match='outside the grid'):
    visibility.march(occupied, pc_range, np.array([9.0, 0, 0]), d)


@pytest.fixture
def broken(dataset, tmp_path):
  return copy_dataset(dataset, tmp_path, 'occ3d')


def _labels_path(cfg, data):
  return os.path.join(cfg.root, data['infos'][1]['occ_gt_path'])


def _edit_labels(**change):
  def edit(cfg, data):
    path = _labels_path(cfg, data)
    with np.load(path) as f:
      arrays = {k: f[k] for k in f.files}
    for k, v in change.items():
      if v is None:
        del arrays[k]
      else:
        arrays[k] = v(arrays[k])
    np.savez_compressed(path, **arrays)
  return edit


def _set(index, value):
  def f(a):
    a = a.copy()
    a[index] = value
    return a
  return f


def _no_gt_path(cfg, data):
  del data['infos'][1]['occ_gt_path']
  write_infos(cfg, data)


CASES = {
  'missing labels.npz': (lambda cfg, data: os.remove(_labels_path(cfg, data)), r'labels\.npz: missing occupancy'),
  'not an npz': (lambda cfg, data: open(_labels_path(cfg, data), 'wb').write(b'garbage' * 9),
                 r'labels\.npz: cannot read labels\.npz'),
  'no mask_camera': (_edit_labels(mask_camera=None), r'labels\.npz: no mask_camera array'),
  'wrong shape': (_edit_labels(semantics=lambda a: a[:, :, :4]), r'labels\.npz: semantics has shape \(32, 32, 4\)'),
  'label 18': (_edit_labels(semantics=_set((0, 0, 0), 18)), r'labels\.npz: 1 labels outside 0\.\.17, e\.g\. 18'),
  'float labels': (_edit_labels(semantics=lambda a: a.astype(np.float32)), r'semantics: expected integer labels'),
  'mask 2': (_edit_labels(mask_lidar=_set((1, 2, 3), 2)), r'labels\.npz: mask_lidar: 1 values that are not 0 / 1'),
  'no occ_gt_path': (_no_gt_path, r'occ_infos_temporal_train\.pkl: no occ_gt_path'),
}


@pytest.mark.parametrize('case', CASES)
def test_bad_labels_raise_naming_sample_and_file(broken, case):
  cfg, data = broken
  edit, pattern = CASES[case]
  edit(cfg, data)
  src = pipeline.make_source(cfg, 'train')
  src[0]  # the other sample still loads
  token = data['infos'][1]['token']
  with pytest.raises(surroundocc.SampleError, match=rf"^sample 1 \(token '{token}'\): .*{pattern}"):
    src[1]
  skipping = pipeline.make_source(dataclasses.replace(cfg, skip_bad_samples=True), 'train')
  assert skipping[1] is None and skipping.num_skipped == 1


@pytest.mark.parametrize('path', fixture_params(find('occ3d/occ3d_sample_*.npz')))
def test_the_real_gt_file_reads_unchanged(broken, path):
  """The dataset's own labels.npz (200x200x16) in place of a synthetic one: the reader returns its arrays."""
  cfg, data = broken
  cfg = dataclasses.replace(cfg, grid_size=(200, 200, 16))
  shutil.copyfile(path, _labels_path(cfg, data))
  sample = pipeline.make_source(cfg, 'train')[1]
  with np.load(path) as f:
    np.testing.assert_array_equal(sample['occ'], f['semantics'])
    np.testing.assert_array_equal(sample['mask_camera'], f['mask_camera'])
    np.testing.assert_array_equal(sample['mask_lidar'], f['mask_lidar'])
  assert sample['occ'].dtype == sample['mask_camera'].dtype == np.uint8
