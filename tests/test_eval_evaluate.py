"""evaluate() on a model whose prediction is known gives the hand-counted confusion and metrics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from configs import synthetic_occ3d, synthetic_tiny
from vggt_occ_jax import config
from vggt_occ_jax import metrics as metrics_lib
from vggt_occ_jax.train import evaluate as ev

GRID = (4, 4, 2)
NUM = 5
SPACE = config.parse(synthetic_tiny.get_config()).data.label_space  # SurroundOcc's


class TablePredictor(nnx.Module):
  """Stands in for VGGTOcc: sample b predicts table[id], id = images[b,0,0,0,0] * 255 (a known answer)."""

  def __init__(self, table: np.ndarray, num_classes: int = 17):
    self.table = nnx.Variable(jnp.asarray(table, jnp.int32))
    self.bias = nnx.Param(jnp.zeros((num_classes,), jnp.float32))  # a param, so EMA-style states have something

  def __call__(self, images, intrinsics, lidar2cam, camera_model, distortion, *, return_gates=False):
    ids = jnp.round(images[:, 0, 0, 0, 0] * 255).astype(jnp.int32)
    fine = jax.nn.one_hot(self.table[...][ids], self.bias.shape[0]) + self.bias[...]
    coarse = fine[:, ::2, ::2, ::2]
    out = dict(logits=[coarse, fine])
    if return_gates:
      out['gates'] = [jnp.full(coarse.shape[:-1] + (3,), 0.25)]
    return out


def _data(rng):
  pred = rng.integers(0, 17, (NUM,) + GRID).astype(np.uint8)
  gt = rng.integers(0, 17, (NUM,) + GRID).astype(np.uint8)
  gt[rng.random(gt.shape) < 0.2] = 255
  gt[:, 0, 0, 0] = pred[:, 0, 0, 0]  # some agreement
  return pred, gt


def _batches(gt, batch_size):
  for start in range(0, len(gt), batch_size):
    ids = np.arange(start, min(start + batch_size, len(gt)))
    images = np.zeros((len(ids), 6, 14, 14, 3), np.uint8)
    images[:, 0, 0, 0, 0] = ids
    yield dict(images=images, intrinsics=np.tile(np.eye(3, dtype=np.float32), (len(ids), 6, 1, 1)),
               lidar2cam=np.tile(np.eye(4, dtype=np.float32), (len(ids), 6, 1, 1)),
               camera_model=np.zeros((len(ids), 6), np.int32), distortion=np.zeros((len(ids), 6, 4), np.float32),
               occ=gt[ids],
               index=ids.astype(np.int32))


def _hand_counts(pred, gt):
  """SurroundOcc's score rows: [tp, gt, pred] for geometry (row 0) and classes 1..16, mask gt != 255."""
  keep = gt != 255
  p, g = pred[keep].astype(np.int64), gt[keep].astype(np.int64)
  rows = [[np.sum((g != 0) & (p != 0)), np.sum(g != 0), np.sum(p != 0)]]
  rows += [[np.sum((g == j) & (p == j)), np.sum(g == j), np.sum(p == j)] for j in range(1, 17)]
  return np.asarray(rows, np.int64)


@pytest.fixture(scope='module')
def setup():
  pred, gt = _data(np.random.default_rng(0))
  model = TablePredictor(pred)
  graphdef, _ = ev.eval_graph_and_state(model)
  return pred, gt, model, ev.make_eval_step(graphdef, SPACE)


def test_evaluate_counts_a_known_prediction(setup):
  pred, gt, model, step = setup
  res = ev.evaluate(model, _batches(gt, 2), SPACE, num_cameras=6, eval_step=step, progress=False)
  counts = _hand_counts(pred, gt)
  np.testing.assert_array_equal(np.asarray(res['counts']), counts)
  assert res['num_samples'] == NUM and res['num_frames'] == 1
  tp, g, p = counts[0]
  np.testing.assert_allclose(res['iou'], tp / (g + p - tp), rtol=1e-6)  # float32 vs float64 division
  cls = counts[1:, 0] / (counts[1:, 1] + counts[1:, 2] - counts[1:, 0])
  np.testing.assert_allclose(res['miou'], cls.mean(), rtol=1e-6)


def test_evaluate_flushes_int32_counts_and_stops_at_num_batches(setup, monkeypatch):
  pred, gt, model, step = setup
  monkeypatch.setattr(ev, 'INT32_MAX', 2 * int(np.prod(GRID)))  # forces a host flush every second batch
  res = ev.evaluate(model, _batches(gt, 1), SPACE, num_cameras=6, eval_step=step, progress=False)
  np.testing.assert_array_equal(np.asarray(res['counts']), _hand_counts(pred, gt))
  res = ev.evaluate(model, _batches(gt, 1), SPACE, num_cameras=6, num_batches=3, eval_step=step, progress=False)
  np.testing.assert_array_equal(np.asarray(res['counts']), _hand_counts(pred[:3], gt[:3]))


def test_predict_fn_returns_per_scale_argmax_and_gates(setup):
  pred, gt, model, _ = setup
  graphdef, states = ev.eval_graph_and_state(model)
  batch = next(_batches(gt, 2))
  out = ev.make_predict_fn(graphdef)(states, ev.model_inputs(batch))
  np.testing.assert_array_equal(np.asarray(out['pred'][-1]), pred[:2])
  assert out['pred'][0].shape == (2, 2, 2, 1) and out['gates'][0].shape == (2, 2, 2, 1, 3)


def test_evaluate_occ3d_counts_under_the_masks_with_a_padded_last_batch():
  """Occ3D label space: the loop reads the two masks, pads the short last batch with masks 0, and gives the
  official metric's confusion matrices (metrics.Occ3DMetrics on the whole split at once)."""
  space = config.parse(synthetic_occ3d.get_config()).data.label_space
  rng = np.random.default_rng(1)
  pred = rng.integers(0, 18, (NUM,) + GRID).astype(np.uint8)
  gt = rng.integers(0, 18, (NUM,) + GRID).astype(np.uint8)
  masks = {k: (rng.random(gt.shape) < 0.6).astype(np.uint8) for k in ev.MASK_KEYS}
  model = TablePredictor(pred, num_classes=18)
  batches = [dict(b, **{k: m[b['index']] for k, m in masks.items()}) for b in _batches(gt, 2)]  # 2, 2, 1
  res = ev.evaluate(model, batches, space, num_cameras=6, progress=False)
  ref = metrics_lib.Occ3DMetrics(18, space.free)
  ref.update(pred, gt, masks['mask_camera'], masks['mask_lidar'])
  np.testing.assert_array_equal(np.asarray(res['counts']), ref.hist)
  assert res['miou'] == ref.compute('camera')['miou'] and res['miou_lidar'] == ref.compute('lidar')['miou']
  assert len(res['per_class']) == 17 and res['num_samples'] == NUM
