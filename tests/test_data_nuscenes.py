"""The loader against a real nuScenes keyframe in the SurroundOcc layout (fixtures/nuscenes_*/).

Projecting reference.npz's LiDAR points with the loader's K and lidar2cam must give SurroundOcc's own pixel
coordinates (get_data_info run upstream) in all six cameras, at 1600x900, after the resize to the model size,
and after every augmentation.
"""

import json

import cv2
import numpy as np
import pytest
from conftest import Found, find, fixture_params, fixtures_dir

from configs import surroundocc_nuscenes
from vggt_occ_jax import config
from vggt_occ_jax.config import AugmentConfig
from vggt_occ_jax.data import augment, rig, surroundocc

_FOUND = find('nuscenes_*/reference.npz')
DEMOS = Found([p.parent for p in _FOUND], _FOUND.pattern)
GRID = (200, 200, 16)
PC_RANGE = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
# float32 K / lidar2cam (what the batch holds) projected in float64: the reference's own f32 check is 3e-4 px.
TOL_PX = 1e-3
SPACE = config.parse(surroundocc_nuscenes.get_config()).data.label_space


def _source(demo, image_hw, num_frames=1):
  return surroundocc.SurroundOccSource(str(demo), str(next(demo.glob('*.pkl'))), image_hw, GRID, SPACE,
                                       num_frames=num_frames, with_labels=False)


def _project(sample, points, cam):
  """uv [N,2] px, depth [N] of LiDAR points [N,3] in camera `cam` of a loader sample (float64 maths)."""
  l2c = sample['lidar2cam'][cam].astype(np.float64)
  xyz = points @ l2c[:3, :3].T + l2c[:3, 3]
  uvw = xyz @ sample['intrinsics'][cam].astype(np.float64).T
  return uvw[:, :2] / np.maximum(uvw[:, 2:], 1e-5), xyz[:, 2]


@pytest.fixture(scope='module', params=fixture_params(DEMOS))
def demo(request):
  root = request.param
  ref = dict(np.load(root / 'reference.npz'))
  return root, ref, {hw: _source(root, hw)[0] for hw in ((900, 1600), (378, 672))}


@pytest.mark.parametrize('hw', [(900, 1600), (378, 672)])
def test_projection_matches_surroundocc(demo, hw):
  _, ref, samples = demo
  sample = samples[hw]
  assert sample['images'].shape == (6, *hw, 3) and sample['images'].dtype == np.uint8
  scale = np.array([hw[1] / ref['image_size_wh'][0], hw[0] / ref['image_size_wh'][1]])
  pts = ref['points'].astype(np.float64)
  for c in range(6):
    uv, depth = _project(sample, pts, c)
    v = ref['valid'][c]
    assert v.sum() == ref['valid_count'][c]
    np.testing.assert_allclose(uv[v], ref['uv'][c][v] * scale, atol=TOL_PX * scale.max(), err_msg=str(c))
    np.testing.assert_allclose(depth, ref['depth'][c], rtol=1e-5, atol=1e-5)  # f32 matrices
    inside = (depth > 1e-5) & np.all((uv > 0) & (uv < hw[::-1]), -1)
    assert np.array_equal(inside, v)


def test_images_are_rgb_and_resized(demo):
  root, _, samples = demo
  info = surroundocc.load_infos(next(root.glob('*.pkl')))[0]
  for c, name in enumerate(surroundocc.CAM_NAMES):
    bgr = cv2.imread(str(root / info['cams'][name]['data_path']))
    np.testing.assert_array_equal(samples[(900, 1600)]['images'][c], bgr[..., ::-1])
    small = cv2.resize(bgr[..., ::-1], (672, 378), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(samples[(378, 672)]['images'][c], small)


def test_resize_keeps_pixel_geometry():
  """A bright square at known continuous coordinates stays where the scaled K says (cv2 half-pixel centres)."""
  img = np.zeros((900, 1600, 3), np.uint8)
  img[400:420, 1000:1020] = 255  # centre (1010, 410) in continuous coords
  k = np.array([[1000.0, 0, 800], [0, 1000, 450], [0, 0, 1]])
  out, k2 = surroundocc.resize_to(img, k, (378, 672))
  w = out[..., 0].astype(np.float64)
  yy, xx = np.mgrid[:378, :672] + 0.5
  centre = np.array([(w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()])
  expected = np.diag(k2 @ np.linalg.inv(k))[:2] * (1010, 410)
  np.testing.assert_allclose(centre, expected, atol=0.02)  # area-filter centroid, sub-pixel


def test_temporal_first_sample_repeats_itself(demo):
  root, _, samples = demo
  s2 = _source(root, (378, 672), num_frames=2)[0]
  assert s2['images'].shape[0] == 12
  np.testing.assert_array_equal(s2['images'][6:], samples[(378, 672)]['images'])
  np.testing.assert_allclose(s2['lidar2cam'][6:], s2['lidar2cam'][:6], atol=1e-6)


def test_global_chain_equals_sensor2lidar(demo):
  """lidar2cam through global (ego poses, quaternions) == SurroundOcc's sensor2lidar form on the same keyframe."""
  root, _, _ = demo
  info = surroundocc.load_infos(next(root.glob('*.pkl')))[0]
  for name in surroundocc.CAM_NAMES:
    cam = info['cams'][name]
    np.testing.assert_allclose(surroundocc.lidar2cam_across(info, cam), surroundocc.lidar2cam_current(cam),
                               atol=1e-6)  # quaternions recovered from float32 matrices


def test_embedded_rig_matches_fixture():
  path = fixtures_dir() / 'occ' / 'nuscenes_rig_demo.json'
  rig_json = json.loads(path.read_text())
  k, cam2lidar = rig.rig()
  for c, name in enumerate(rig_json['camera_order']):
    cam = rig_json['cams'][name]
    np.testing.assert_allclose(k[c], cam['cam2img'], atol=1e-9)
    np.testing.assert_allclose(cam2lidar[c][:3, :3], cam['sensor2lidar_rotation'], atol=2e-9)
    np.testing.assert_allclose(cam2lidar[c][:3, 3], cam['sensor2lidar_translation'], atol=1e-9)


AUGMENTS = {
  'flip_x': dict(flip_x=True), 'flip_y': dict(flip_y=True), 'rot+': dict(angle=np.deg2rad(5.4)),
  'rot-': dict(angle=np.deg2rad(-5.4)), 'all': dict(flip_x=True, flip_y=True, angle=np.deg2rad(3.0)),
}


@pytest.mark.parametrize('name', AUGMENTS)
def test_projection_after_bev_augmentation(demo, name):
  """The moved world A p, seen by the moved cameras, lands on SurroundOcc's pixels of p (images unchanged)."""
  _, ref, samples = demo
  sample = samples[(378, 672)]
  a = augment.bev_matrix(PC_RANGE, **AUGMENTS[name])
  out = augment.apply_bev(sample, a, PC_RANGE)
  pts = ref['points'].astype(np.float64)
  moved = pts @ a[:3, :3].T + a[:3, 3]
  for c in range(6):
    uv, _ = _project(out, moved, c)
    v = ref['valid'][c]
    np.testing.assert_allclose(uv[v], ref['uv'][c][v] * 0.42, atol=TOL_PX)


def test_projection_after_zoom_and_random_augmentation(demo):
  _, ref, samples = demo
  sample = samples[(378, 672)]
  pts = ref['points'].astype(np.float64)
  cfg = AugmentConfig(flip=True, rotate_deg=5.4, resize_max=0.05)
  for seed in range(3):
    # Replay random_augment's draws to know its parameters.
    rng = np.random.default_rng(seed)
    flips = rng.random(2) < 0.5
    angle = np.deg2rad(rng.uniform(-5.4, 5.4))
    scales = 1.0 + rng.uniform(0.0, 0.05, 6)
    offsets = rng.random((6, 2)) * (scales[:, None] - 1) * (672, 378)
    out = augment.random_augment(sample, np.random.default_rng(seed), cfg, PC_RANGE)
    a = augment.bev_matrix(PC_RANGE, flips[0], flips[1], angle)
    moved = pts @ a[:3, :3].T + a[:3, 3]
    for c in range(6):
      uv, _ = _project(out, moved, c)
      v = ref['valid'][c]
      np.testing.assert_allclose(uv[v], ref['uv'][c][v] * 0.42 * scales[c] - offsets[c], atol=TOL_PX)


def test_demo_has_no_gt_and_labels_on_fails_naming_the_file(demo):
  root, _, _ = demo
  src = surroundocc.SurroundOccSource(str(root), str(next(root.glob('*.pkl'))), (378, 672), GRID, SPACE)
  with pytest.raises(surroundocc.SampleError, match=r'sample 0 .*\.npy: missing occupancy file'):
    src[0]
