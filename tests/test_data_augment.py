"""Augmentation keeps images, cameras and labels describing the same scene (the sceptic's test).

A synthetic scene is rendered in flat class colours, so each pixel's colour names the class it shows. Labelled
voxel centres and visible surface points are projected into the images before and after augmentation: they must
land on the same content, and each negative control (a camera or label update left out) must visibly fail.
"""
import numpy as np
import pytest

from vggt_occ_jax.config import AugmentConfig
from vggt_occ_jax.data import augment, rig, synthetic

HW = (112, 196)
GRID = (48, 48, 8)
PC_RANGE = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
PALETTE = np.round(synthetic.BASE_COLOUR * 255)
AUG = AugmentConfig(flip=True, rotate_deg=5.4, resize_max=0.05)


def _classes(img):
  """Class [H,W] of each pixel of a flat-coloured image (nearest palette colour; bilinear edges blend)."""
  d = ((img[:, :, None].astype(np.float64) - PALETTE) ** 2).sum(-1)
  return d.argmin(-1)


def _project(sample, pts, c):
  l2c = sample['lidar2cam'][c].astype(np.float64)
  xyz = pts @ l2c[:3, :3].T + l2c[:3, 3]
  uvw = xyz @ sample['intrinsics'][c].astype(np.float64).T
  uv = uvw[:, :2] / np.maximum(uvw[:, 2:], 1e-5)
  ok = (xyz[:, 2] > 0.1) & np.all((uv >= 0) & (uv < np.array(HW[::-1]) - 1e-6), -1)
  return uv, ok


def _voxel_hit_rate(sample):
  """Fraction of labelled voxel centres (projected into every camera that sees them) showing their class."""
  occ = sample['occ']
  idx = np.argwhere((occ > 0) & (occ <= 16))
  lo = np.asarray(PC_RANGE[:3])
  centres = lo + (idx + 0.5) * (np.asarray(PC_RANGE[3:]) - lo) / GRID
  hits = total = 0
  for c in range(6):
    uv, ok = _project(sample, centres, c)
    px = _classes(sample['images'][c])[uv[ok, 1].astype(int), uv[ok, 0].astype(int)]
    hits += np.sum(px == occ[tuple(idx[ok].T)])
    total += ok.sum()
  return hits / total


@pytest.fixture(scope='module')
def scene_sample():
  """A flat-coloured sample plus visible surface points [6] x ([N,3] LiDAR, [N] class) from the generator."""
  scene = synthetic.make_scene(np.random.default_rng(7))
  k, cam2lidar = rig.rig(HW)
  images, surface = [], []
  for c in range(6):
    img, label, depth = synthetic.render(scene, k[c], cam2lidar[c], HW, flat=True)
    images.append(img)
    v, u = np.nonzero(np.isfinite(depth) & (label > 0))
    sel = np.random.default_rng(c).choice(len(u), min(len(u), 1500), replace=False)
    u, v = u[sel], v[sel]
    cam = depth[v, u, None] * (np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1) @ np.linalg.inv(k[c]).T)
    surface.append((cam @ cam2lidar[c][:3, :3].T + cam2lidar[c][:3, 3], label[v, u]))
  sample = dict(images=np.stack(images), intrinsics=k.astype(np.float32),
                lidar2cam=np.linalg.inv(cam2lidar).astype(np.float32), occ=synthetic.voxelize(scene, GRID, PC_RANGE))
  return sample, surface


def _surface_hit_rate(sample, surface, a=np.eye(4)):
  """Fraction of surface points, moved by the world transform a, landing on a pixel of their class."""
  hits = total = 0
  for c, (pts, label) in enumerate(surface):
    uv, ok = _project(sample, pts @ a[:3, :3].T + a[:3, 3], c)
    px = _classes(sample['images'][c])[uv[ok, 1].astype(int), uv[ok, 0].astype(int)]
    hits += np.sum(px == label[ok])
    total += ok.sum()
  return hits / max(total, 1)


def _label_agreement(before, after, surface, a):
  """Fraction of surface points whose voxel label before == the label of the moved point's voxel after."""
  lo, vs = np.asarray(PC_RANGE[:3]), (np.asarray(PC_RANGE[3:]) - PC_RANGE[:3]) / GRID
  pts = np.concatenate([p for p, _ in surface])
  i0 = np.floor((pts - lo) / vs).astype(int)
  i1 = np.floor((pts @ a[:3, :3].T + a[:3, 3] - lo) / vs).astype(int)
  ok = np.all((i0 >= 0) & (i0 < GRID) & (i1 >= 0) & (i1 < GRID), 1)
  return np.mean(before[tuple(i0[ok].T)] == after[tuple(i1[ok].T)])


def test_surface_points_land_on_their_class(scene_sample):
  sample, surface = scene_sample
  assert _surface_hit_rate(sample, surface) > 0.99  # exact geometry, flat colours: only JPEG-free rounding


BEV_CASES = {'flip_x': (True, False, 0.0), 'flip_y': (False, True, 0.0), 'rot+5.4': (False, False, 5.4),
             'rot-5.4': (False, False, -5.4), 'flip+rot': (True, True, 4.0)}


@pytest.mark.parametrize('case', BEV_CASES)
def test_bev_augmentation_is_consistent(scene_sample, case):
  sample, surface = scene_sample
  fx, fy, deg = BEV_CASES[case]
  a = augment.bev_matrix(PC_RANGE, fx, fy, np.deg2rad(deg))
  out = augment.apply_bev(sample, a, PC_RANGE)
  np.testing.assert_array_equal(out['images'], sample['images'])
  assert _surface_hit_rate(out, surface, a) > 0.99
  # Labels moved with the world: identical for flips; for rotations nearest-neighbour resampling on 2 m voxels
  # moves about a fifth of the surface points (all of them lie on class boundaries) into a neighbour's label.
  agree = _label_agreement(sample['occ'], out['occ'], surface, a)
  stale_agree = _label_agreement(sample['occ'], sample['occ'], surface, a)
  assert agree > (0.999 if deg == 0 else 0.78) and agree > stale_agree + 0.05, (agree, stale_agree)
  before, after = _voxel_hit_rate(sample), _voxel_hit_rate(out)
  assert abs(after - before) < (1e-9 if deg == 0 else 0.01), (before, after)
  # Negative control: cameras not moved with the world.
  stale_cams = dict(out, lidar2cam=sample['lidar2cam'])
  assert _surface_hit_rate(stale_cams, surface, a) < 0.8
  assert _voxel_hit_rate(stale_cams) < before - (0.1 if deg == 0 else 0.02)


def test_zoom_is_consistent(scene_sample):
  sample, surface = scene_sample
  images, ks = [], []
  for img, k in zip(sample['images'], sample['intrinsics']):
    zi, zk = augment.zoom_camera(img, k.astype(np.float64), 1.05, (0.05 * HW[1], 0.05 * HW[0]))
    images.append(zi)
    ks.append(zk)
  out = dict(sample, images=np.stack(images), intrinsics=np.stack(ks).astype(np.float32))
  assert _surface_hit_rate(out, surface) > 0.97  # bilinear resampling blends colours at edges
  assert _surface_hit_rate(dict(out, intrinsics=sample['intrinsics']), surface) < 0.93
  np.testing.assert_array_equal(out['occ'], sample['occ'])


def test_random_augment_consistent_and_reproducible(scene_sample):
  sample, _ = scene_sample
  before = _voxel_hit_rate(sample)
  for seed in range(3):
    out = augment.random_augment(sample, np.random.default_rng(seed), AUG, PC_RANGE)
    again = augment.random_augment(sample, np.random.default_rng(seed), AUG, PC_RANGE)
    for key in out:
      np.testing.assert_array_equal(out[key], again[key])
    assert abs(_voxel_hit_rate(out) - before) < 0.04  # rotation resampling and zoom blur only
  assert not np.array_equal(augment.random_augment(sample, np.random.default_rng(0), AUG, PC_RANGE)['occ'],
                            augment.random_augment(sample, np.random.default_rng(1), AUG, PC_RANGE)['occ'])


def test_label_transform_properties():
  occ = np.random.default_rng(0).integers(0, 17, GRID).astype(np.uint8)
  flip = augment.bev_matrix(PC_RANGE, True, True, 0.0)
  np.testing.assert_array_equal(augment.transform_labels(augment.transform_labels(occ, flip, PC_RANGE), flip,
                                                         PC_RANGE), occ)
  np.testing.assert_array_equal(augment.transform_labels(occ, np.eye(4), PC_RANGE), occ)
  rot = augment.transform_labels(occ, augment.bev_matrix(PC_RANGE, angle=np.deg2rad(5.4)), PC_RANGE)
  assert rot[0, 0, 0] == 255 and rot[24, 24, 3] == occ[24, 24, 3]  # corner unknown; centre fixed
