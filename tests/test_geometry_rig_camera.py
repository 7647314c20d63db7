"""RigCamera: a per-camera model id (pinhole / fisheye) in one static-shape camera, through projection, Jacobian
and a PA-DA layer (values, gradients, check_grads in float64)."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.test_util import check_grads

from vggt_occ_jax.geometry import cameras, jacobian
from vggt_occ_jax.gradcheck import perturb_params
from vggt_occ_jax.models.occ.pada import PADA
from vggt_occ_jax.models.precision import Policy

HW = (48, 64)
C, HEADS, LEVELS, POINTS = 16, 2, 2, 2
SHAPES = ((6, 8), (3, 4))
MODELS = (cameras.PINHOLE, cameras.FISHEYE, cameras.FISHEYE, cameras.PINHOLE)  # a mixed rig of four


def _rig(dtype, models=MODELS):
  """Four cameras [1, 4] at the origin looking at yaw 0, 90, 180, 270 deg (LiDAR frame), models as given."""
  n = len(models)
  rng = np.random.default_rng(0)
  k = np.tile([[30.0, 0.0, 32.0], [0.0, 30.0, 24.0], [0.0, 0.0, 1.0]], (1, n, 1, 1))
  k[..., :2, :2] *= rng.uniform(0.9, 1.1, (1, n, 1, 1))
  ext = []
  for yaw in np.radians(np.arange(n) * 360.0 / n):
    fwd, right = np.array([np.cos(yaw), np.sin(yaw), 0.0]), np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    e = np.eye(4)
    e[:3, :3] = np.stack([right, [0.0, 0.0, -1.0], fwd])
    e[:3, 3] = rng.normal(0, 0.3, 3)
    ext.append(e)
  dist = rng.uniform(-0.02, 0.05, (1, n, 4))
  model = np.asarray(models, np.int32)[None]
  arr = lambda x: jnp.asarray(x, dtype)
  return cameras.RigCamera(arr(k), arr(np.stack(ext)[None]), jnp.asarray(model), arr(dist), HW)


def _points(dtype, q=40, seed=1):
  rng = np.random.default_rng(seed)
  yaw, r = rng.uniform(0, 2 * np.pi, q), rng.uniform(1, 30, q)
  return jnp.asarray(np.stack([r * np.cos(yaw), r * np.sin(yaw), rng.uniform(-3, 3, q)], -1)[None, None], dtype)


@jax.jit
def _project(cam, pts):
  return jacobian.projection_jacobian(cam, pts, with_projection=True)


def test_rows_equal_the_single_model_cameras():
  """Each row of a mixed rig projects (uv, depth, valid, Jacobian) as PinholeCamera / FisheyeCamera would."""
  cam = _rig(jnp.float32)
  pts = _points(jnp.float32)
  jac, (uv, depth, valid) = _project(cam, pts)
  pinhole = cameras.PinholeCamera(cam.K, cam.lidar2cam, HW)
  fisheye = cameras.FisheyeCamera(cam.K, cam.lidar2cam, cam.dist, HW)
  for ref_cam, model in ((pinhole, cameras.PINHOLE), (fisheye, cameras.FISHEYE)):
    rows = np.asarray(MODELS) == model
    rjac, (ruv, rdepth, rvalid) = _project(ref_cam, pts)
    # The same float32 operations on the selected branch: equal up to XLA's fusion order.
    np.testing.assert_allclose(np.asarray(uv)[:, rows], np.asarray(ruv)[:, rows], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(jac)[:, rows], np.asarray(rjac)[:, rows], rtol=1e-5, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(depth)[:, rows], np.asarray(rdepth)[:, rows])
    np.testing.assert_array_equal(np.asarray(valid)[:, rows], np.asarray(rvalid)[:, rows])
  assert np.asarray(valid).any(axis=-1).all()  # every camera sees some points


def test_fisheye_rows_match_opencv_float64():
  with jax.enable_x64(True):
    cam = _rig(jnp.float64)
    pts = _points(jnp.float64)
    jac, (uv, _, _) = _project(cam, pts)
    wh = np.array([HW[1], HW[0]], np.float64)
    for c, model in enumerate(MODELS):
      l2c = np.asarray(cam.lidar2cam[0, c])
      rvec, tvec = cv2.Rodrigues(l2c[:3, :3])[0], l2c[:3, 3].copy()
      p = np.asarray(pts[0, 0])
      front = (p @ l2c[:3, :3].T + l2c[:3, 3])[:, 2] > 0.1
      k = np.asarray(cam.K[0, c])
      if model == cameras.FISHEYE:
        pix, dj = cv2.fisheye.projectPoints(p[front][:, None], rvec, tvec, k, np.asarray(cam.dist[0, c]))
        dpt = dj[:, 11:14]
      else:
        pix, dj = cv2.projectPoints(p[front], rvec, tvec, k, np.zeros(5))
        dpt = dj[:, 3:6]
      # Float64 on both sides: agreement to rounding. The tvec columns of OpenCV's Jacobian are d pixel / d p_cam,
      # ours d uv / d p_lidar = (d uv / d p_cam) R.
      np.testing.assert_allclose(np.asarray(uv)[0, c][front] * wh, pix.reshape(-1, 2), rtol=0, atol=1e-8)
      ours = np.asarray(jac)[0, c][front] * wh[:, None]
      np.testing.assert_allclose(ours, dpt.reshape(-1, 2, 3) @ l2c[:3, :3], rtol=1e-8, atol=1e-8)


def _layer(dtype, stages=(True, True, True), seed=0):
  layer = PADA(C, num_heads=HEADS, num_levels=LEVELS, num_points=POINTS, stage1=stages[0], stage2=stages[1],
               stage3=stages[2], query_chunk=None, sigma_min='closed_form',
               detach_geometry=True, policy=Policy(dtype, dtype),
               rngs=nnx.Rngs(seed))
  return perturb_params(layer, seed + 1)


def _inputs(dtype, q=10, seed=2):
  rng = np.random.default_rng(seed)
  query = jnp.asarray(rng.normal(size=(1, q, C)), dtype)
  ref = _points(dtype, q, seed)[:, 0]
  feats = [jnp.asarray(rng.normal(size=(1, len(MODELS), h, w, C)), dtype) for h, w in SHAPES]
  return query, ref, feats


@nnx.jit
def _loss_and_grads(layer, query, ref, feats, cam):
  def loss(layer, query, feats):
    return jnp.sum(jnp.sin(layer(query, ref, feats, cam)))
  return nnx.value_and_grad(loss, argnums=(0, 1, 2))(layer, query, feats)


def test_all_pinhole_rig_equals_pinhole_camera_in_pada():
  """A RigCamera of pinholes (what the loader gives SurroundOcc samples) gives PinholeCamera's values and grads."""
  layer = _layer(jnp.float32)
  query, ref, feats = _inputs(jnp.float32)
  rig = _rig(jnp.float32, models=(cameras.PINHOLE,) * 4)
  val, grads = _loss_and_grads(layer, query, ref, feats, rig)
  ref_val, ref_grads = _loss_and_grads(layer, query, ref, feats, cameras.PinholeCamera(rig.K, rig.lidar2cam, HW))
  np.testing.assert_allclose(val, ref_val, rtol=1e-6)
  for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(ref_grads)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)  # float32, XLA fusion order


def test_check_grads_float64_through_the_mixed_rig():
  """Reverse-mode gradients vs finite differences (float64) through a PA-DA layer over the mixed rig.

  Stage 2 / 3 geometry is detached by design (finite differences would see it), so stages (1, 0, 1): wrt the
  query, the features and the offset MLP, whose 3D offsets move the samples through both projections.
  eps 1e-6 in float64: truncation ~1e-12, rounding ~1e-10; tolerances 1e-6 as the pinhole layer's test.
  """
  with jax.enable_x64(True):
    cam = _rig(jnp.float64)
    query, ref, feats = _inputs(jnp.float64)
    layer = _layer(jnp.float64, (True, False, True))
    _, aux = jax.jit(lambda q: layer(q, ref, feats, cam, return_aux=True))(query)
    assert np.asarray(aux['mask'])[0][np.asarray(MODELS) == cameras.FISHEYE].any()  # the fisheyes take part
    graphdef, offsets, rest = nnx.split(layer, nnx.All(nnx.Param, nnx.PathContains('offset_mlp')), ...)
    fn = jax.jit(lambda q, f, p: nnx.merge(graphdef, p, rest)(q, ref, f, cam))
    check_grads(fn, (query, feats, offsets), order=1, modes=('rev',), eps=1e-6, atol=1e-6, rtol=1e-6)
