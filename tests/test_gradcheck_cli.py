"""python -m vggt_occ_jax.gradcheck: the float64 gradient checks on a pinhole and a fisheye rig (in-process, the
two synthetic rigs share their compiled programs), a bad rig path, and the detach_geometry switch."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vggt_occ_jax import gradcheck

CHECKS = ('check_grads_detached', 'check_grads_through_geometry', 'jacobian_vs_fd')


@pytest.mark.parametrize('model', ['pinhole', 'fisheye'])
def test_gradcheck_passes(model, capsys):
  assert gradcheck.main(['--camera', model]) == 0
  report = json.loads(capsys.readouterr().out)
  assert report['ok'] and report['models'] == [model, model] and report['queries_seen'] == gradcheck.QUERIES
  for key in CHECKS[:2]:
    assert report[key]['check_grads'] == 'pass'
    assert 0 < report[key]['max_rel_err_fwd'] <= gradcheck.TOLERANCE
    assert 0 < report[key]['max_rel_err_rev'] <= gradcheck.TOLERANCE
  assert 0 < report['jacobian_vs_fd']['max_rel_err'] <= gradcheck.TOLERANCE
  assert report['jacobian_vs_fd']['points'] > gradcheck.QUERIES  # shifted points too


def test_bad_rig_path_exits_2(tmp_path, capsys):
  assert gradcheck.main(['--rig', str(tmp_path / 'missing.json')]) == 2
  assert 'missing.json' in capsys.readouterr().err


def test_detach_geometry_switch_changes_gradients():
  """Stage 2's bias wrt the query (through the shifted points) and stage 3's gate wrt p_ref (through J):
  zero with detach_geometry=True (the paper), non-zero with False."""
  with jax.enable_x64(True):
    cam = gradcheck.synthetic_camera('fisheye')
    query, ref, _ = gradcheck._inputs(cam, 0)

    def stage2(layer, query, ref):
      return jnp.sum(layer.stage2_bias(layer.sampling_points(query, ref), cam))

    def stage3(layer, query, ref):
      jac, (_, _, seen) = gradcheck.projection_jacobian(cam, ref[:, None], with_projection=True)
      return jnp.sum(jnp.sin(layer._gates(query, jac, seen)))

    grads = {}
    for detach in (True, False):
      layer = gradcheck.build_layer(detach, 0)
      grads[detach] = [nnx.jit(nnx.grad(f, argnums=(1, 2)))(layer, query, ref) for f in (stage2, stage3)]
    (q2, r2), (q3, r3) = grads[True]
    assert not np.any(np.asarray(q2)) and not np.any(np.asarray(r2)) and not np.any(np.asarray(r3))
    assert np.any(np.asarray(q3))  # the gate's f half
    (q2f, r2f), (q3f, r3f) = grads[False]
    for g in (q2f, r2f, r3f):
      assert np.abs(np.asarray(g)).max() > 1e-6
    np.testing.assert_allclose(q3f, q3, rtol=1e-12, atol=1e-15)  # J does not depend on the query
