"""SurroundOcc's occupancy metrics: summed count triples over a dataset, geometry IoU, per-class IoU, mIoU.

Counts follow ``evaluation_semantic``: over voxels with gt != 255, row 0 = geometry
[#(gt!=0 & pred!=0), #gt!=0, #pred!=0], row j = [#(gt==j & pred==j), #gt==j, #pred==j] for j = 1..16.
IoU_j = tp / (gt + pred - tp) on counts summed over the whole dataset (SurroundOcc's mean of per-sample
triples is the same ratio).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

NUM_CLASSES = 17
IGNORE = 255
CLASS_NAMES = ('barrier', 'bicycle', 'bus', 'car', 'construction_vehicle', 'motorcycle', 'pedestrian',
               'traffic_cone', 'trailer', 'truck', 'driveable_surface', 'other_flat', 'sidewalk', 'terrain',
               'manmade', 'vegetation')
# The paper's Table 1 column headers, in its order (= SurroundOcc label order 1..16).
TABLE_HEADERS = ('barrier', 'bicycle', 'bus', 'car', 'const. veh.', 'motorcycle', 'pedestrian',
                 'traffic cone', 'trailer', 'truck', 'drive. surf.', 'other flat', 'sidewalk', 'terrain',
                 'manmade', 'vegetation')


def confusion_counts(pred, gt, num_classes: int = NUM_CLASSES):
  """Jittable count triples. pred [...] int (0..C-1), gt [...] uint8 (0..C-1 or 255) -> [C, 3] int32.

  Sums over every leading axis (the batch included).
  """
  pred = pred.reshape(-1).astype(jnp.int32)
  gt = gt.reshape(-1).astype(jnp.int32)
  valid = gt != IGNORE
  c = num_classes
  count = lambda m, lab: jnp.bincount(jnp.where(m, lab, c), length=c + 1)[:c]
  tp = count(valid & (gt == pred), gt)
  n_gt = count(valid, gt)
  n_pred = count(valid, pred)
  geo = jnp.stack([(valid & (gt != 0) & (pred != 0)).sum(), (valid & (gt != 0)).sum(),
                   (valid & (pred != 0)).sum()]).astype(jnp.int32)
  return jnp.stack([tp, n_gt, n_pred], -1).astype(jnp.int32).at[0].set(geo)


def iou_from_counts(counts, convention: str = 'surroundocc'):
  """[C,3] counts -> dict(iou=geometry IoU, miou, per_class [C-1]) as fractions (float64).

  convention 'surroundocc': a class with zero union is NaN (and so is the mIoU; predicted but never in
  GT gives 0). 'gaussrender' (GaussRender / GaussianFormer MeanIoU): a class never seen in GT has IoU 1.
  """
  counts = np.asarray(counts, np.float64)
  tp, g, p = counts[:, 0], counts[:, 1], counts[:, 2]
  union = g + p - tp
  with np.errstate(invalid='ignore', divide='ignore'):
    iou = tp / union
  if convention == 'gaussrender':
    iou = np.where(g > 0, iou, 1.0)
    iou[0] = tp[0] / union[0] if union[0] > 0 else np.nan
  elif convention != 'surroundocc':
    raise ValueError(f'unknown convention {convention!r}')
  return dict(iou=float(iou[0]), miou=float(np.mean(iou[1:])), per_class=iou[1:])


@dataclasses.dataclass
class OccMetrics:
  """Streaming metrics: ``update`` with predictions and labels (or with counts), ``compute`` at the end."""
  num_classes: int = NUM_CLASSES
  convention: str = 'surroundocc'
  counts: np.ndarray = None

  def __post_init__(self):
    self.reset()

  def reset(self):
    self.counts = np.zeros((self.num_classes, 3), np.int64)

  def update(self, pred, gt):
    """pred [B,X,Y,Z] int, gt [B,X,Y,Z] uint8."""
    self.update_counts(_confusion_jit(jnp.asarray(pred), jnp.asarray(gt), num_classes=self.num_classes))

  def update_counts(self, counts):
    """Add a [C,3] (or [..., C, 3]) count array, e.g. from ``confusion_counts`` inside an eval step."""
    self.counts += np.asarray(counts, np.int64).reshape(-1, self.num_classes, 3).sum(0)

  def compute(self, convention: str | None = None):
    return iou_from_counts(self.counts, convention or self.convention)

  def table(self, convention: str | None = None, name: str = 'VGGT-Occ (ours)') -> str:
    """Markdown row in the paper's Table 1 layout (percent, 2 decimals)."""
    r = self.compute(convention)
    head = ['Method', 'IoU', 'mIoU', *TABLE_HEADERS]
    vals = [name] + [f'{100 * v:.2f}' for v in (r['iou'], r['miou'], *r['per_class'])]
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head), '| ' + ' | '.join(vals) + ' |']
    return '\n'.join(lines)


_confusion_jit = jax.jit(confusion_counts, static_argnames='num_classes')
