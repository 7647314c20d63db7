"""Evaluation over a split: a jitted step (argmax of the finest logits -> confusion counts), summed on device.

`evaluate(model_or_state, loader)` streams a loader (T = 1 or 2 cameras sets per sample, whatever the loader
yields), accumulates `metrics.confusion_counts` on device, and returns the SurroundOcc metrics dict.
`make_predict_fn` is the same forward pass returning the predictions (and the fusion gates) for pictures.
"""

from collections.abc import Callable, Iterable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import tqdm
from flax import nnx

from vggt_occ_jax import metrics as metrics_lib

NUM_CAMERAS = 6
NUM_CLASSES = metrics_lib.NUM_CLASSES
IGNORE = metrics_lib.IGNORE
INT32_MAX = 2**31 - 1
MODEL_KEYS = ('images', 'intrinsics', 'lidar2cam')


def eval_graph_and_state(model_or_state) -> tuple[nnx.GraphDef, tuple]:
  """-> (graphdef, states) with nnx.merge(graphdef, *states) the model to evaluate.

  Accepts an nnx.Module or a (graphdef, states) pair, e.g. from `ema_model_state` for a train state.
  """
  if isinstance(model_or_state, nnx.Module):
    graphdef, state = nnx.split(model_or_state)
    return graphdef, (state,)
  graphdef, states = model_or_state
  return graphdef, tuple(states)


def ema_model_state(graphdef: nnx.GraphDef, train_state, frozen) -> tuple[nnx.GraphDef, tuple]:
  """The EMA model of a `train.state.TrainState` (split by `state.split_model`) as (graphdef, states)."""
  return graphdef, (train_state.ema, frozen, train_state.rest)


def model_inputs(batch: dict) -> dict:
  """The model's inputs of a loader batch (numpy or jax), images still uint8 [B,S,H,W,3]."""
  return {k: batch[k] for k in MODEL_KEYS}


def _forward(graphdef, states, inputs, return_gates):
  model = nnx.merge(graphdef, *states)
  images = inputs['images'].astype(jnp.float32) / 255.0
  return model(images, inputs['intrinsics'], inputs['lidar2cam'], return_gates=return_gates)


def make_predict_fn(graphdef: nnx.GraphDef, *, return_gates: bool = True) -> Callable:
  """jitted (states, inputs) -> dict(pred=[per scale int32 [B,X_s,Y_s,Z_s]], gates=[...] if asked).

  Predictions are the argmax over the 17 classes of every scale's logits, coarse to fine.
  """

  @jax.jit
  def predict(states, inputs):
    out = _forward(graphdef, states, inputs, return_gates)
    res = dict(pred=[jnp.argmax(l, axis=-1).astype(jnp.int32) for l in out['logits']])
    if return_gates:
      res['gates'] = out['gates']
    return res

  return predict


def make_eval_step(graphdef: nnx.GraphDef) -> Callable:
  """jitted (states, counts [17,3] int, inputs, occ [B,X,Y,Z] uint8) -> counts + this batch's counts.

  `counts` is donated, so the running sum stays on device without copies.
  """

  def step(states, counts, inputs, occ):
    logits = _forward(graphdef, states, inputs, False)['logits'][-1]
    pred = jnp.argmax(logits, axis=-1).astype(jnp.int32)
    return counts + metrics_lib.confusion_counts(pred, occ).astype(counts.dtype)

  return jax.jit(step, donate_argnums=1)


def pad_batch(batch: dict, size: int) -> dict:
  """Pads a short (last) batch to `size` samples by repeating its last one with labels 255 (ignored, so the
  counts are unchanged); keeps one compiled shape and a batch divisible over the mesh."""
  n = int(batch['occ'].shape[0])
  if n >= size:
    return batch
  out = {k: np.concatenate([v, np.repeat(v[-1:], size - n, 0)]) for k, v in batch.items()}
  out['occ'][n:] = IGNORE
  return out


def _to_host(counts) -> np.ndarray:
  return np.zeros((NUM_CLASSES, 3), np.int64) if counts is None else np.asarray(jax.device_get(counts), np.int64)


def evaluate(model_or_state, loader: Iterable[dict], *, num_batches: int | None = None,
             eval_step: Callable | None = None, put_batch: Callable[[dict], Any] | None = None,
             pad_to: int | None = None, progress: bool = True, desc: str = 'eval') -> dict:
  """Metrics of the (EMA) model over one pass of `loader`.

  Args:
    model_or_state: see `eval_graph_and_state`.
    loader: iterable of batches with images, intrinsics, lidar2cam, occ (one epoch, or cut by num_batches).
    num_batches: stop after this many batches (None: the whole loader).
    eval_step: a `make_eval_step(graphdef)` to reuse across calls (periodic validation compiles once).
    put_batch: places a batch dict on devices (e.g. sharded over the mesh); default jnp.asarray.
    pad_to: pad short batches to this many samples (default: the first batch's size), see `pad_batch`.
  Returns:
    dict(iou, miou, per_class (16), counts [17,3] list, num_samples, num_frames); fractions in [0,1].
  """
  graphdef, states = eval_graph_and_state(model_or_state)
  step = eval_step or make_eval_step(graphdef)
  put = put_batch or (lambda b: jax.tree.map(jnp.asarray, b))
  total = np.zeros((NUM_CLASSES, 3), np.int64)
  counts, voxels = None, 0  # the device-side int32 running sum and the voxels it holds
  num_samples, num_frames = 0, None
  bar = tqdm.tqdm(loader, desc=desc, total=num_batches, disable=not progress, leave=False)
  for i, batch in enumerate(bar):
    if num_batches is not None and i >= num_batches:
      break
    num_samples += int(batch['occ'].shape[0])
    num_frames = int(batch['images'].shape[1]) // NUM_CAMERAS
    pad_to = pad_to or int(batch['occ'].shape[0])
    batch = pad_batch({k: batch[k] for k in (*MODEL_KEYS, 'occ')}, pad_to)
    batch_voxels = int(np.prod(batch['occ'].shape))
    if counts is None or voxels + batch_voxels > INT32_MAX:  # flush before an int32 count could overflow
      total += _to_host(counts)
      counts, voxels = jnp.zeros((NUM_CLASSES, 3), jnp.int32), 0
    dev = put(batch)
    counts = step(states, counts, model_inputs(dev), dev['occ'])
    voxels += batch_voxels
  bar.close()
  counts = total + _to_host(counts)
  result = metrics_lib.iou_from_counts(counts)
  return dict(iou=result['iou'], miou=result['miou'], per_class=[float(v) for v in result['per_class']],
              counts=counts.tolist(), num_samples=num_samples, num_frames=num_frames)


def results_table(rows: dict[str, dict]) -> str:
  """Markdown table in the paper's Table 1 layout (percent): name -> dict(iou, miou, per_class [16])."""
  head = ['Method', 'IoU', 'mIoU', *metrics_lib.TABLE_HEADERS]
  lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
  for name, r in rows.items():
    vals = [f'{100 * float(v):.2f}' for v in (r['iou'], r['miou'], *r['per_class'])]
    lines.append('| ' + ' | '.join([name, *vals]) + ' |')
  return '\n'.join(lines)
