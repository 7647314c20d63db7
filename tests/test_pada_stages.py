"""PA-DA stages: the stage-2 bias, detached geometry, stage-3 fusion, adversarial geometry, check_grads, fisheye."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.test_util import check_grads

from vggt_occ_jax.geometry.cameras import FisheyeCamera, PinholeCamera
from vggt_occ_jax.geometry.jacobian import projection_jacobian
from vggt_occ_jax.gradcheck import perturb_params
from vggt_occ_jax.models.occ.pada import PADA, SIGMA_EPS
from vggt_occ_jax.models.precision import Policy

C, HEADS, LEVELS, POINTS = 16, 2, 2, 2
HW = (48, 64)
SHAPES = ((6, 8), (3, 4))
YAWS = (90.0, 200.0, 340.0)  # three cameras at the origin looking around the horizon (LiDAR frame, degrees)


def _rig(dtype=jnp.float32, yaws=YAWS, fisheye=False):
  """Cameras [1, N] at (0, 0, 0) facing the horizon at the given yaws."""
  k = np.array([[40.0, 0.0, 32.0], [0.0, 40.0, 24.0], [0.0, 0.0, 1.0]])
  ext = []
  for yaw in np.radians(yaws):
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    e = np.eye(4)
    e[:3, :3] = np.stack([right, [0.0, 0.0, -1.0], fwd])
    ext.append(e)
  n = len(yaws)
  ks, ext = jnp.asarray(np.broadcast_to(k, (1, n, 3, 3)), dtype), jnp.asarray(np.stack(ext)[None], dtype)
  if fisheye:
    dist = jnp.asarray(np.broadcast_to([0.05, -0.01, 0.002, -0.0003], (1, n, 4)), dtype)
    return FisheyeCamera(ks, ext, dist, HW)
  return PinholeCamera(ks, ext, HW)


def _layer(stages, dtype=jnp.float32, seed=0, sigma_min='closed_form'):
  """A layer whose every parameter is perturbed away from its (partly zero) init."""
  layer = PADA(C, num_heads=HEADS, num_levels=LEVELS, num_points=POINTS, stage1=stages[0], stage2=stages[1],
               stage3=stages[2], query_chunk=None, sigma_min=sigma_min,
               detach_geometry=True, policy=Policy(dtype, dtype),
               rngs=nnx.Rngs(seed))
  return perturb_params(layer, seed + 1)


@nnx.jit
def _forward(layer, query, ref, feats, cam):
  return layer(query, ref, feats, cam, return_aux=True)


@nnx.jit
def _bias(layer, query, ref, cam):
  points = layer.sampling_points(query, ref)
  return layer.stage2_bias(points, cam), points


def _inputs(dtype=jnp.float32, q=12, seed=0):
  rng = np.random.default_rng(seed)
  yaw = np.radians(rng.uniform(0, 360, q))
  dist = rng.uniform(2, 30, q)
  ref = np.stack([dist * np.cos(yaw), dist * np.sin(yaw), rng.uniform(-3, 2, q)], -1)[None]
  query = rng.normal(size=(1, q, C))
  feats = [rng.normal(size=(1, len(YAWS), h, w, C)) for h, w in SHAPES]
  return jnp.asarray(query, dtype), jnp.asarray(ref, dtype), [jnp.asarray(f, dtype) for f in feats]


def _adversarial_refs():
  """Reference points: camera centre, straight up (depth exactly 0 everywhere), depth -> 0 (1e-6, seen by none;
  slot 2 is replaced by a point behind every camera), depth 2e-5 (just in front), on image borders."""
  yaw = np.radians(YAWS[0])
  fwd, right = np.array([np.cos(yaw), np.sin(yaw), 0.0]), np.array([np.sin(yaw), -np.cos(yaw), 0.0])
  border_u = 10 * fwd - 10 * (32 / 40) * right  # u = 0 exactly in camera 0 (left border)
  border_v = 10 * fwd + np.array([0, 0, 10 * 24 / 40])  # v = 0 (top border)
  tiny = 1e-6 * fwd + np.array([0.0, 0.0, 1e-3])
  return np.stack([np.zeros(3), [0.0, 0.0, 50.0], tiny, 2e-5 * fwd, border_u, border_v, 5 * fwd])


@functools.partial(nnx.jit, static_argnames=('chunk',))
def _loss_and_grads(layer, query, ref, feats, cam, chunk=None):
  def loss(layer, query, ref, feats):
    out, aux = layer(query, ref, feats, cam, query_chunk=chunk, return_aux=True)
    return jnp.sum(jnp.sin(out.astype(jnp.float32))), (out, aux)
  (val, (out, aux)), grads = nnx.value_and_grad(loss, argnums=(0, 1, 2, 3), has_aux=True)(layer, query, ref, feats)
  return val, out, grads, aux


def _pinhole_sigma_min_np(cam, points):
  """Independent sigma_min: analytic pinhole Jacobian in normalised coordinates + numpy SVD. points [..., 3]."""
  k, e = np.asarray(cam.K[0], np.float64), np.asarray(cam.lidar2cam[0], np.float64)
  out = []
  for kn, en in zip(k, e):
    pc = points @ en[:3, :3].T + en[:3, 3]
    x, y, z = pc[..., 0], pc[..., 1], pc[..., 2]
    row_u = np.stack([kn[0, 0] / z, kn[0, 1] / z, -(kn[0, 0] * x + kn[0, 1] * y) / z**2], -1) / HW[1]
    row_v = np.stack([np.zeros_like(z), kn[1, 1] / z, -kn[1, 1] * y / z**2], -1) / HW[0]
    jac = np.stack([row_u, row_v], -2) @ en[:3, :3]
    out.append(np.linalg.svd(jac, compute_uv=False)[..., -1])
  return np.stack(out)


@pytest.mark.parametrize('sigma_min', ['closed_form', 'svd'])
def test_stage2_bias_is_s_log_sigma_min(sigma_min):
  layer = _layer((True, True, False), sigma_min=sigma_min)
  query, ref, _ = _inputs()
  cam = _rig()
  bias, points = _bias(layer, query, ref, cam)
  bias = np.asarray(bias)[0]  # [N, Q, heads, L, P]
  sig = _pinhole_sigma_min_np(cam, np.asarray(points[0], np.float64))
  s = np.asarray(layer.bias_scale[...])[:, :, None]
  front = np.asarray(cam.project(points[:, None])[1])[0] > 0.1
  expected = s * np.log(sig + SIGMA_EPS)
  # f32 Jacobian vs f64 analytic: sigma_min to ~1e-6 relative, log(.) absolute error ~1e-6 * s.
  np.testing.assert_allclose(bias[front], expected[front], rtol=0, atol=1e-5)
  assert np.all(np.isfinite(bias))


def test_no_gradient_reaches_offsets_through_sigma_min():
  layer = _layer((True, True, True))
  query, ref, _ = _inputs()
  cam = _rig()

  def bias_sum(layer, query):
    return jnp.sum(layer.stage2_bias(layer.sampling_points(query, ref), cam))

  g_layer, g_query = nnx.jit(nnx.grad(bias_sum, argnums=(0, 1)))(layer, query)
  assert np.all(np.asarray(g_query) == 0)
  for path, leaf in nnx.to_flat_state(nnx.state(g_layer, nnx.Param)):
    if 'offset_mlp' in path:
      assert np.all(np.asarray(leaf[...]) == 0), path
  assert np.any(np.asarray(g_layer.bias_scale[...]) != 0)  # s itself does learn


def test_stage3_uniform_gates_equal_plain_average():
  """Zero last gate layer -> gamma = 1/2 everywhere -> identical to the stage-3-off average."""
  query, ref, feats = _inputs()
  cam = _rig()
  on, off = _layer((True, True, True)), _layer((True, True, False))
  nnx.update(on, nnx.state(off))  # shared parameters equal
  last = on.gate_mlp.layers[-1]
  last.kernel[...] = jnp.zeros_like(last.kernel[...])
  last.bias[...] = jnp.zeros_like(last.bias[...])
  out_on, aux = _forward(on, query, ref, feats, cam)
  out_off, _ = _forward(off, query, ref, feats, cam)
  np.testing.assert_allclose(out_on, out_off, rtol=1e-6, atol=1e-6)  # f32, same sums in another order
  np.testing.assert_allclose(aux['gate'], 0.5 * aux['mask'], atol=1e-7)


def test_stage3_fusion_formula():
  """output_proj^-1(out - query) == sum_n m g v / sum_n m g for the gates and per-camera samples."""
  with jax.enable_x64(True):
    query, ref, feats = _inputs(jnp.float64, q=5)
    cam = _rig(jnp.float64)
    layer = _layer((False, False, True), jnp.float64)
    out, aux = _forward(layer, query, ref, feats, cam)
    # Per-camera samples v_n: the stage-3-off layer on a one-camera rig returns output_proj(v_n) + query.
    off = _layer((False, False, False), jnp.float64)
    nnx.update(off, nnx.state(layer, nnx.Not(nnx.Any(nnx.PathContains('geo_mlp'), nnx.PathContains('gate_mlp')))))
    singles = [_forward(off, query, ref, [f[:, n:n + 1] for f in feats], jax.tree.map(lambda x: x[:, n:n + 1], cam))[0]
               for n in range(len(YAWS))]
    w, b = layer.output_proj.kernel[...], layer.output_proj.bias[...]
    v = jnp.stack([(s - query - b) @ jnp.linalg.inv(w) for s in singles], 1)  # [1, N, Q, C]
    m = aux['mask'][..., None]
    # The literal stage-3 MLPs: gamma_n = sigmoid(MLP_gate([f || MLP_geo(1000 flatten(J_n))])).
    jac = jnp.where(m[..., None], projection_jacobian(cam, ref[:, None]), 0).reshape(m.shape[:3] + (6,))
    f_n = jnp.broadcast_to(query[:, None], m.shape[:3] + (C,))
    gam = jax.nn.sigmoid(layer.gate_mlp(jnp.concatenate([f_n, layer.geo_mlp(jac * 1000)], -1)))
    expected = jnp.sum(m * gam * v, 1) / jnp.where(jnp.sum(m * gam, 1) > 0, jnp.sum(m * gam, 1), 1)
    np.testing.assert_allclose((out - query - b) @ jnp.linalg.inv(w), expected, rtol=1e-9, atol=1e-9)  # f64


STAGES = [(False, False, False), (True, False, False), (False, True, True), (True, True, True)]


@pytest.mark.parametrize('stages', STAGES, ids=lambda s: 's' + ''.join(str(int(x)) for x in s))
def test_adversarial_geometry_is_finite(stages):
  layer = _layer(stages)
  query, _, feats = _inputs(q=7)
  ref = jnp.asarray(_adversarial_refs(), jnp.float32)[None]
  # Cameras all facing roughly +y: the (0, -10, 0) query is behind every camera and seen by none.
  cam = _rig(yaws=(90.0, 80.0, 100.0))
  ref = ref.at[0, 2].set(jnp.asarray([0.0, -10.0, 0.0]))
  val, out, grads, aux = _loss_and_grads(layer, query, ref, feats, cam)
  assert np.isfinite(float(val)) and np.all(np.isfinite(np.asarray(out)))
  for leaf in jax.tree.leaves(grads):
    assert np.all(np.isfinite(np.asarray(leaf)))
  unseen = ~np.asarray(aux['mask']).any(1)[0]
  assert unseen[:3].all()  # camera centre, straight up (depth 0), behind every camera
  # A query seen by no camera gets output_proj.bias + query exactly (SurroundOcc).
  np.testing.assert_allclose(out[0, unseen], query[0, unseen] + layer.output_proj.bias[...], rtol=1e-6, atol=1e-6)


def test_chunked_gradients_equal_one_pass():
  layer = _layer((True, True, True))
  query, ref, feats = _inputs(q=7)
  cam = _rig(yaws=(90.0, 80.0, 100.0))  # same structure as the adversarial test: shares its compiled step
  _, o1, g1, _ = _loss_and_grads(layer, query, ref, feats, cam)
  _, o2, g2, _ = _loss_and_grads(layer, query, ref, feats, cam, chunk=4)
  np.testing.assert_allclose(o1, o2, rtol=1e-5, atol=1e-6)  # f32, same math, different fusion
  for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2)):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_batch_of_two_in_chunks_equals_each_sample():
  """query_chunk counts the batch's queries: 4 over B = 2 is 2 queries of each sample per chunk (4 chunks of 7)."""
  layer = _layer((True, True, True))
  ins = [_inputs(q=7, seed=s) for s in (0, 1)]
  query, ref = (jnp.concatenate([x[i] for x in ins]) for i in (0, 1))
  feats = [jnp.concatenate([x[2][lv] for x in ins]) for lv in range(len(SHAPES))]
  cam = _rig()
  cam2 = jax.tree.map(lambda a: jnp.concatenate([a, a]), cam)
  out = nnx.jit(lambda m, q, r, f, c: m(q, r, f, c, query_chunk=4))(layer, query, ref, feats, cam2)
  jaxpr = jax.make_jaxpr(lambda q: layer(q, ref, feats, cam2, query_chunk=4))(query)
  assert [e.params['length'] for e in jaxpr.eqns if e.primitive.name == 'scan'] == [4]
  for i in (0, 1):
    np.testing.assert_allclose(out[i], _forward(layer, *ins[i], cam)[0][0], rtol=1e-5, atol=1e-6)  # f32 fusion order


def test_check_grads_float64():
  """Reverse-mode gradients vs finite differences in float64 through the whole layer.

  Stage 2 / 3 geometry is detached by design, so finite differences through it would differ from autodiff:
  wrt query and features with stages (1, 0, 1); wrt features and the non-offset parameters with (1, 1, 1).
  """
  with jax.enable_x64(True):
    query, ref, feats = _inputs(jnp.float64, q=4, seed=3)
    cam = _rig(jnp.float64)
    layer = _layer((True, False, True), jnp.float64)
    check_grads(jax.jit(lambda q, f: layer(q, ref, f, cam)), (query, feats), order=1, modes=('rev',), eps=1e-6,
                atol=1e-6, rtol=1e-6)
    layer = _layer((True, True, True), jnp.float64)
    free = nnx.All(nnx.Param, nnx.Not(nnx.PathContains('offset_mlp')))
    graphdef, params, rest = nnx.split(layer, free, ...)
    check_grads(jax.jit(lambda p, f: nnx.merge(graphdef, p, rest)(query, ref, f, cam)), (params, feats), order=1,
                modes=('rev',), eps=1e-6, atol=1e-6, rtol=1e-6)


def test_fisheye_rig():
  """The same layer runs unchanged on fisheye cameras; its stage-2 bias matches finite-difference Jacobians."""
  layer = _layer((True, True, True))
  query, ref, feats = _inputs()
  cam = _rig(fisheye=True)
  val, _, grads, aux = _loss_and_grads(layer, query, ref, feats, cam)
  assert np.isfinite(float(val)) and all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(grads))
  np.testing.assert_array_equal(aux['mask'], cam.project(ref[:, None])[2])
  assert np.asarray(aux['mask']).any()
  with jax.enable_x64(True):
    cam64 = jax.tree.map(lambda x: x.astype(jnp.float64), cam)
    bias, pts = _bias(layer, query, ref, cam)
    pts = np.asarray(pts[0], np.float64)  # [Q, heads, L, P, 3]
    h = 1e-6
    proj = jax.jit(lambda p: cam64.project(p[None, None]))
    fd = np.stack([(np.asarray(proj(jnp.asarray(pts + h * e))[0]) - np.asarray(proj(jnp.asarray(pts - h * e))[0]))
                   / (2 * h) for e in np.eye(3)], -1)
    sig = np.linalg.svd(fd[0], compute_uv=False)[..., -1]  # [N, Q, heads, L, P]
    depth = np.asarray(proj(jnp.asarray(pts))[1])[0]
  bias = np.asarray(bias)[0]
  expected = np.asarray(layer.bias_scale[...])[:, :, None] * np.log(sig + SIGMA_EPS)
  # f32 jacfwd vs f64 central differences (error ~1e-9 relative); bias error ~1e-6 * s.
  np.testing.assert_allclose(bias[depth > 0.1], expected[depth > 0.1], rtol=0, atol=1e-5)
