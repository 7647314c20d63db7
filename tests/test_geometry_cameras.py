"""Camera models against OpenCV (pixels and point Jacobians), batching, voxel helpers, the real rig."""

import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import fixtures_dir

from vggt_occ_jax.geometry import cameras, jacobian, voxels

HW = (900, 1600)
K = np.array([[1266.4, 0.3, 816.3], [0.0, 1260.8, 491.5], [0.0, 0.0, 1.0]])
K_NO_SKEW = K * [[1, 0, 1], [1, 1, 1], [1, 1, 1]]  # cv2.projectPoints ignores K[0, 1]
DIST = np.array([0.08, -0.02, 0.004, -0.0007])


def _points(n=64, seed=0):
  """Camera-frame points in front of the camera, some far off-axis (fisheye angles up to ~70 deg)."""
  rng = np.random.default_rng(seed)
  z = rng.uniform(0.5, 60.0, n)
  xy = rng.uniform(-2.5, 2.5, (n, 2)) * z[:, None]
  return np.concatenate([xy, z[:, None]], axis=1)


def _camera(kind, dtype):
  eye = jnp.eye(4, dtype=dtype)
  if kind == 'pinhole':
    return cameras.PinholeCamera(jnp.asarray(K_NO_SKEW, dtype), eye, HW)
  return cameras.FisheyeCamera(jnp.asarray(K, dtype), eye, jnp.asarray(DIST, dtype), HW)


def _opencv(kind, pts):
  """(pixels [n,2], point Jacobian in pixels [n,2,3]) from OpenCV with rvec = tvec = 0."""
  zero = np.zeros(3)
  if kind == 'pinhole':
    pix, jac = cv2.projectPoints(pts, zero, zero, K_NO_SKEW, np.zeros(5))
    dpt = jac[:, 3:6]  # tvec columns
  else:
    # cv2.fisheye takes the skew as alpha = K[0, 1] / fx instead of reading K[0, 1].
    pix, jac = cv2.fisheye.projectPoints(pts[:, None, :], zero, zero, K, DIST, alpha=K[0, 1] / K[0, 0])
    dpt = jac[:, 11:14]  # T columns of the 2x15 blocks
  return pix.reshape(-1, 2), dpt.reshape(-1, 2, 3)


@jax.jit
def _jac_and_projection(cam, pts):
  return jacobian.projection_jacobian(cam, pts, with_projection=True)


@pytest.mark.parametrize('kind', ['pinhole', 'fisheye'])
def test_against_opencv(kind):
  pts = _points()
  pix_ref, jac_ref = _opencv(kind, pts)
  wh = np.array([HW[1], HW[0]], np.float64)
  with jax.enable_x64(True):
    cam = _camera(kind, jnp.float64)
    jac, (uv, depth, _) = _jac_and_projection(cam, jnp.asarray(pts))
    # float64 on both sides: agreement to rounding.
    np.testing.assert_allclose(np.asarray(uv) * wh, pix_ref, rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(jac) * wh[:, None], jac_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(depth), pts[:, 2])
  cam32 = _camera(kind, jnp.float32)
  uv32 = np.asarray(_jac_and_projection(cam32, jnp.asarray(pts, jnp.float32))[1][0])
  # float32 pixels: relative rounding 1e-7 of ~1e4-pixel intermediate values.
  np.testing.assert_allclose(uv32 * wh, pix_ref, rtol=0, atol=5e-3)


def test_validity_is_strict_and_needs_depth():
  # Exactly representable geometry: u = 0 and u = 1 are the image borders (invalid, strict as SurroundOcc).
  k = jnp.asarray([[512.0, 0.0, 512.0], [0.0, 512.0, 256.0], [0.0, 0.0, 1.0]])
  cam = cameras.PinholeCamera(k, jnp.eye(4), (512, 1024))
  pts = jnp.asarray([[-2.0, 0.0, 2.0], [2.0, 0.0, 2.0], [-1.99, 0.0, 2.0], [0.0, 0.0, 3.0],
                     [0.0, 0.0, -3.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1e-6]])
  uv, _, valid = cam.project(pts)
  np.testing.assert_array_equal(uv[:2, 0], [0.0, 1.0])
  assert valid.tolist() == [False, False, True, True, False, False, False]
  assert np.all(np.isfinite(np.asarray(uv)))


def test_batched_broadcasting():
  """Cameras [B, N] against points [B, 1, Q, 3] -> [B, N, Q]; each entry equals the single-camera call."""
  rng = np.random.default_rng(1)
  b, n, q = 2, 3, 5
  ks = np.broadcast_to(K, (b, n, 3, 3)) * rng.uniform(0.8, 1.2, (b, n, 1, 1))
  ks[..., 2, :] = [0, 0, 1]
  rot, _ = np.linalg.qr(rng.normal(size=(b, n, 3, 3)))
  ext = np.zeros((b, n, 4, 4))
  ext[..., :3, :3], ext[..., :3, 3], ext[..., 3, 3] = rot, rng.normal(size=(b, n, 3)), 1
  dist = rng.uniform(-0.05, 0.05, (b, n, 4))
  pts = rng.normal(size=(b, 1, q, 3)) * 10
  for cam_cls, extra in [(cameras.PinholeCamera, ()), (cameras.FisheyeCamera, (dist,))]:
    cam = cam_cls(jnp.asarray(ks, jnp.float32), jnp.asarray(ext, jnp.float32), *map(jnp.asarray, extra), image_hw=HW)
    jac, (uv, depth, valid) = jax.jit(
        lambda c, p: jacobian.projection_jacobian(c, p, with_projection=True))(cam, jnp.asarray(pts, jnp.float32))
    assert uv.shape == (b, n, q, 2) and depth.shape == valid.shape == (b, n, q) and jac.shape == (b, n, q, 2, 3)
    one = jax.tree.map(lambda x: x[1, 2], cam)
    uv1, depth1, _ = jax.jit(lambda c, p: c.project(p))(one, jnp.asarray(pts[1, 0], jnp.float32))
    np.testing.assert_allclose(uv[1, 2], uv1, rtol=1e-6)
    np.testing.assert_allclose(depth[1, 2], depth1, rtol=1e-6)


def test_real_rig_matches_surroundocc_lidar2img():
  """K @ lidar2cam of the real nuScenes rig reproduces SurroundOcc's lidar2img and the documented sanity point."""
  rig = json.loads((fixtures_dir() / 'occ' / 'nuscenes_rig_demo.json').read_text())
  names = rig['camera_order']
  ks = jnp.asarray([rig['cams'][c]['cam2img'] for c in names], jnp.float32)
  ext = jnp.asarray([rig['cams'][c]['lidar2cam'] for c in names], jnp.float32)
  cam = cameras.PinholeCamera(ks, ext, (900, 1600))
  np.testing.assert_allclose(cam.lidar2img, np.asarray(rig['lidar2img_surroundocc']), rtol=1e-5, atol=1e-3)
  _, (uv, depth, valid) = _jac_and_projection(cam, jnp.asarray([[0.0, 10.0, 0.0]]))
  # Points [1, 3] against cameras [6]: outputs [6, ...].
  np.testing.assert_allclose(uv[0] * jnp.array([1600, 900]), [823.0, 473.9], atol=0.05)  # reference §6
  np.testing.assert_allclose(depth[0], 9.5688, atol=1e-3)
  assert bool(valid[0]) and not bool(valid[3])  # the back camera does not see it


def test_voxel_centres():
  grid, pc_range = (200, 200, 16), (-50, -50, -5, 50, 50, 3)
  centres = voxels.voxel_centers((4, 3, 2), pc_range)
  np.testing.assert_allclose(centres[0, 0, 0], [-50 + 12.5, -50 + 100 / 6, -5 + 2])
  idx = jnp.asarray([[0, 0, 0], [199, 57, 15], [100, 100, 6]])
  c = voxels.index_to_center(idx, grid, pc_range)
  np.testing.assert_allclose(c, [[-49.75, -49.75, -4.75], [49.75, -21.25, 2.75], [0.25, 0.25, -1.75]])
