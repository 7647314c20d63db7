"""python -m vggt_occ_jax.gradcheck (--rig RIG.json | --camera pinhole|fisheye): functional-gradient checks of
PA-DA's Jacobian bias and gate over a rig, in float64. Prints one JSON object; exit 0 when every check is within
TOLERANCE, 1 when one is not, 2 on a user error (e.g. a bad rig file).

One small PA-DA layer (C = 16, 2 heads, 2 levels of 6x8 / 3x4 feature maps, 2 points, stages 1-3 on, parameters
perturbed off their init so that every path carries gradient) on 8 queries placed in front of the rig's cameras
(query i in camera i mod N, inside the middle 60% of its image, 3-20 m deep):

* ``check_grads_detached`` (model.head.pada.detach_geometry=True, the paper): ``jax.test_util.check_grads``
  (order 1, modes fwd and rev) with respect to the features and every parameter except the offset MLP. The
  query, p_ref and the offset MLP are left out: they move the geometry whose gradient is detached by design,
  which finite differences would see.
* ``check_grads_through_geometry`` (detach_geometry=False): check_grads with respect to the query, p_ref, the
  features and every parameter: gradients through jacfwd's J in stage 2's log sigma_min and stage 3's gate.
* ``jacobian_vs_fd``: ``geometry.jacobian.projection_jacobian`` (jacfwd) against central differences of the
  projection, step 1e-6 m, at the reference points and at stage 1's shifted points in every camera that sees
  them; error per point ||J - J_fd||_F / ||J_fd||_F.

For the check_grads checks the JSON also gives the worst relative error |ad - fd| / max(|ad|, |fd|) of the
scalars check_grads compares (<v, J t> forward, <J^T w, t> reverse; 4 random t, w each) at the same step.

TOLERANCE = 1e-6 relative, for all: in float64 a central difference with step h = 1e-6 has truncation error
~h^2 |f'''| ~ 1e-12 and rounding error ~1e-16 |f| / h ~ 1e-10 relative to these derivatives; an error above
1e-6 is a wrong derivative, not noise. The bilinear sampling and the visibility masks are piecewise smooth:
a step crossing a pixel edge would show as an error ~1e-3, which at h = 1e-6 and 8 queries is very unlikely
(the point sets are fixed by --seed).
"""

import argparse
import functools
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.test_util import check_grads

from vggt_occ_jax import cli
from vggt_occ_jax.data import rig_file
from vggt_occ_jax.errors import UserError
from vggt_occ_jax.geometry import cameras
from vggt_occ_jax.geometry.jacobian import projection_jacobian
from vggt_occ_jax.models.occ.pada import PADA
from vggt_occ_jax.models.precision import Policy

TOLERANCE = 1e-6
EPS = 1e-6  # finite-difference step (metres for points; parameter and feature units otherwise)
C, HEADS, POINTS, QUERIES = 16, 2, 2, 8
SHAPES = ((6, 8), (3, 4))
SYNTHETIC_HW = (48, 64)
FISHEYE_DIST = (0.03, -0.01, 0.002, -0.0005)  # k1..k4, as the synthetic fisheye rig


def synthetic_camera(model: str) -> cameras.RigCamera:
  """Two cameras [1, 2] of one model, looking along LiDAR +y and -x from 0.3 m off the origin, float64."""
  k = np.array([[30.0, 0.0, 32.0], [0.0, 31.0, 24.0], [0.0, 0.0, 1.0]])
  l2c = []
  for yaw, t in ((np.pi / 2, (0.1, -0.2, 0.3)), (np.pi, (-0.2, 0.1, 0.3))):
    fwd, right = np.array([np.cos(yaw), np.sin(yaw), 0.0]), np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    e = np.eye(4)
    e[:3, :3] = np.stack([right, [0.0, 0.0, -1.0], fwd])
    e[:3, 3] = t
    l2c.append(e)
  mid = cameras.CAMERA_MODELS.index(model)
  dist = np.tile(FISHEYE_DIST if mid == cameras.FISHEYE else (0.0,) * 4, (1, 2, 1))
  return cameras.RigCamera(jnp.asarray(np.tile(k, (1, 2, 1, 1))), jnp.asarray(np.stack(l2c)[None]),
                           jnp.full((1, 2), mid, jnp.int32), jnp.asarray(dist), SYNTHETIC_HW)


def rig_camera(path: str) -> cameras.RigCamera:
  """The cameras [1, N] of a rig file (data/rig_file.py), float64; every K rescaled to the first camera's
  image_size (uv is normalised by the image size, so the projection is unchanged)."""
  specs = rig_file.load_rig(path)
  h0, w0 = specs[0].image_size
  ks = [np.diag([w0 / s.image_size[1], h0 / s.image_size[0], 1.0]) @ s.K for s in specs]
  arr = lambda xs: jnp.asarray(np.stack(xs)[None], jnp.float64)
  return cameras.RigCamera(arr(ks), arr([s.lidar2cam for s in specs]),
                           jnp.asarray([[s.model for s in specs]], jnp.int32), arr([s.distortion for s in specs]),
                           (h0, w0))


def reference_points(camera: cameras.RigCamera, seed: int) -> jax.Array:
  """[1, QUERIES, 3] LiDAR-frame points, query i on the pinhole ray of a pixel in the middle 60% of camera i mod
  N's image at 3-20 m depth (for a fisheye the point lands nearer the image centre)."""
  rng = np.random.default_rng(seed)
  n = camera.K.shape[1]
  h, w = camera.image_hw
  out = []
  for i in range(QUERIES):
    c = i % n
    pix = np.array([rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h, 1.0])
    ray = np.linalg.solve(np.asarray(camera.K[0, c]), pix)
    p_cam = np.append(ray * rng.uniform(3.0, 20.0), 1.0)
    out.append((np.linalg.inv(np.asarray(camera.lidar2cam[0, c])) @ p_cam)[:3])
  return jnp.asarray(np.stack(out)[None])


def build_layer(detach_geometry: bool, seed: int) -> PADA:
  """A float64 PA-DA layer, stages 1-3 on, every parameter moved by N(0, 0.1) off its init (zero-initialised
  attention and offset kernels would leave paths without gradient)."""
  layer = PADA(C, num_heads=HEADS, num_levels=len(SHAPES), num_points=POINTS, stage1=True, stage2=True,
               stage3=True, query_chunk=None, sigma_min='closed_form', detach_geometry=detach_geometry,
               policy=Policy(jnp.float64, jnp.float64), rngs=nnx.Rngs(seed))
  return perturb_params(layer, seed + 1)


def perturb_params(module: nnx.Module, seed: int, scale: float = 0.1) -> nnx.Module:
  """A copy of ``module`` with every nnx.Param moved by N(0, scale) draws of numpy seed ``seed``."""
  graphdef, params, rest = nnx.split(module, nnx.Param, ...)
  rng = np.random.default_rng(seed)
  params = jax.tree.map(lambda p: jnp.asarray(np.asarray(p) + scale * rng.normal(size=p.shape), p.dtype), params)
  return nnx.merge(graphdef, params, rest)


def _inputs(camera, seed):
  rng = np.random.default_rng(seed + 2)
  query = jnp.asarray(rng.normal(size=(1, QUERIES, C)))
  feats = [jnp.asarray(rng.normal(size=(1, camera.K.shape[1], h, w, C))) for h, w in SHAPES]
  return query, reference_points(camera, seed), feats


def _directional_errors(fn, args, seed, trials=4):
  """Worst |ad - fd| / max(|ad|, |fd|) over random tangents t and cotangents w: <w, J t> (jvp) and <J^T w, t>
  (vjp) against <w, (f(x + h t) - f(x - h t)) / 2h>."""
  rng = np.random.default_rng(seed)
  rand = lambda tree: jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape)), tree)
  dot = lambda a, b: sum(float(jnp.vdot(x, y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
  shift = lambda s: jax.tree.map(lambda x, d: x + s * d, args, t)
  out, vjp = jax.vjp(fn, *args)
  worst = {'fwd': 0.0, 'rev': 0.0}
  for _ in range(trials):
    t, w = rand(args), rand(out)
    fd = dot(w, (fn(*shift(EPS)) - fn(*shift(-EPS))) / (2 * EPS))
    ad = {'fwd': dot(w, jax.jvp(fn, args, t)[1]), 'rev': dot(vjp(w), t)}
    for mode, value in ad.items():
      worst[mode] = max(worst[mode], abs(value - fd) / max(abs(value), abs(fd), 1e-300))
  return worst


@functools.partial(jax.jit, static_argnums=0)
def _apply(graphdef, rest, camera, query, ref, feats, params):
  """The layer's output [1, Q, C]; module-level so that rigs of equal shapes share the compiled programs."""
  return nnx.merge(graphdef, params, rest)(query, ref, feats, camera)


@functools.partial(jax.jit, static_argnums=0)
def _probe(graphdef, state, camera, query, ref, feats):
  """(which cameras see p_ref [1, N, Q], p_ref and the shifted points [1, 1, Q (1 + heads L P), 3])."""
  layer = nnx.merge(graphdef, state)
  _, aux = layer(query, ref, feats, camera, return_aux=True)
  shifted = layer.sampling_points(query, ref).reshape(1, -1, 3)
  return aux['mask'], jnp.concatenate([ref, shifted], axis=1)[:, None]


def _check_grads(layer, camera, inputs, seed, *, through_geometry: bool) -> dict:
  query, ref, feats = inputs
  if through_geometry:
    graphdef, params, rest = nnx.split(layer, nnx.Param, ...)
    fn = lambda q, r, f, p: _apply(graphdef, rest, camera, q, r, f, p)
    args = (query, ref, feats, params)
  else:
    graphdef, params, rest = nnx.split(layer, nnx.All(nnx.Param, nnx.Not(nnx.PathContains('offset_mlp'))), ...)
    fn = lambda f, p: _apply(graphdef, rest, camera, query, ref, f, p)
    args = (feats, params)
  result = {f'max_rel_err_{k}': v for k, v in _directional_errors(fn, args, seed + 3).items()}
  try:
    check_grads(fn, args, order=1, modes=('fwd', 'rev'), eps=EPS, atol=TOLERANCE, rtol=TOLERANCE)
    result['check_grads'] = 'pass'
  except AssertionError as e:
    result['check_grads'] = 'fail: ' + ' '.join(str(e).split())[:300]
  result['ok'] = result['check_grads'] == 'pass' and max(result['max_rel_err_fwd'], result['max_rel_err_rev']) \
      <= TOLERANCE
  return result


@jax.jit
def _jacobian_and_fd(camera, points):
  """jacfwd J [1, N, M, 2, 3], its central-difference twin, and visibility [1, N, M] at points [1, 1, M, 3]."""
  jac, (_, _, seen) = projection_jacobian(camera, points, with_projection=True)
  cols = []
  for k in range(3):
    step = jnp.zeros(3, points.dtype).at[k].set(EPS)
    cols.append((camera.project(points + step)[0] - camera.project(points - step)[0]) / (2 * EPS))
  return jac, jnp.stack(cols, -1), seen


def jacobian_fd_error(camera, points: jax.Array) -> dict:
  """Worst ||J - J_fd||_F / ||J_fd||_F over the points [1, 1, M, 3] that a camera sees (J by jacfwd)."""
  jac, fd, seen = (np.asarray(x) for x in _jacobian_and_fd(camera, points))
  err = (np.linalg.norm(jac - fd, axis=(-2, -1)) / np.linalg.norm(fd, axis=(-2, -1)))[seen]
  return {'max_rel_err': float(err.max()), 'points': int(err.size), 'ok': bool(err.max() <= TOLERANCE)}


def run_checks(camera: cameras.RigCamera, seed: int = 0) -> dict:
  """Every check of the module docstring on one rig -> the JSON-able report (``ok``: all within TOLERANCE)."""
  report = {'cameras': int(camera.K.shape[1]), 'models': [cameras.CAMERA_MODELS[int(m)] for m in camera.model[0]],
            'tolerance': TOLERANCE, 'eps': EPS}
  inputs = _inputs(camera, seed)
  layer = build_layer(False, seed)
  mask, points = _probe(*nnx.split(layer), camera, *inputs)
  report['queries_seen'] = int(np.asarray(mask).any(axis=1).sum())
  if report['queries_seen'] == 0:
    raise UserError('no reference point is seen by any camera of the rig (points behind or outside every image)')
  report['check_grads_detached'] = _check_grads(build_layer(True, seed), camera, inputs, seed, through_geometry=False)
  report['check_grads_through_geometry'] = _check_grads(layer, camera, inputs, seed, through_geometry=True)
  report['jacobian_vs_fd'] = jacobian_fd_error(camera, points)
  report['ok'] = all(report[k]['ok'] for k in ('check_grads_detached', 'check_grads_through_geometry',
                                               'jacobian_vs_fd'))
  return report


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  which = parser.add_mutually_exclusive_group(required=True)
  which.add_argument('--rig', help='a rig file (vggt_occ_jax/data/rig_file.py)')
  which.add_argument('--camera', choices=('pinhole', 'fisheye'), help='a synthetic two-camera rig of this model')
  parser.add_argument('--seed', type=int, default=0)
  cli.add_verbosity(parser)
  args = parser.parse_args(argv)

  def check():
    with jax.enable_x64(True):
      camera = rig_camera(args.rig) if args.rig else synthetic_camera(args.camera)
      report = run_checks(camera, args.seed)
    print(json.dumps(report), flush=True)
    return 0 if report['ok'] else 1

  return cli.run(check, prog='vggt_occ_jax.gradcheck', verbose=args.verbosity >= 1)


if __name__ == '__main__':
  sys.exit(main())
