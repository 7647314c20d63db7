"""Occupancy metrics of the two benchmarks, streaming over a split (counts summed, ratios at the end).

SurroundOcc (``evaluation_semantic``, SurroundOcc@419bf5b): count triples over voxels with gt != ignore,
row 0 = geometry [#(gt!=0 & pred!=0), #gt!=0, #pred!=0], row j = [#(gt==j & pred==j), #gt==j, #pred==j] for
j = 1..C-1. IoU_j = tp / (gt + pred - tp) on counts summed over the whole dataset (SurroundOcc's mean of
per-sample triples is the same ratio).

Occ3D-nuScenes (``Metric_mIoU``, CVPR2023-3D-Occupancy-Prediction@4781df9): a C x C confusion matrix (rows gt,
columns pred) over the voxels a mask selects (the camera mask, the LiDAR mask, or all) with 0 <= gt < C, summed
over the split; per-class IoU = diag / (row sum + column sum - diag), mIoU = nanmean over every class but free
(``others`` included). The masks are booleans: the official evaluation casts them with ``.astype(bool)``
(indexing with the uint8 array would select by position).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

# The paper's Table 1 column headers for the class names that it abbreviates.
HEADERS = {'construction_vehicle': 'const. veh.', 'traffic_cone': 'traffic cone', 'driveable_surface': 'drive. surf.',
           'other_flat': 'other flat'}
OCC3D_MASKS = ('camera', 'lidar', 'none')  # the official evaluation's use_image_mask / use_lidar_mask / neither


def header(name: str) -> str:
  """A class's column header (the paper's abbreviation where it has one)."""
  return HEADERS.get(name, name)


def confusion_counts(pred, gt, num_classes: int, ignore: int):
  """Jittable SurroundOcc count triples. pred [...] int (0..C-1), gt [...] uint8 (0..C-1 or ignore) -> [C, 3] int32.

  Sums over every leading axis (the batch included).
  """
  pred = pred.reshape(-1).astype(jnp.int32)
  gt = gt.reshape(-1).astype(jnp.int32)
  valid = gt != ignore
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
  """Streaming SurroundOcc metrics: ``update`` with predictions and labels (or with counts), ``compute`` at the end."""
  num_classes: int
  ignore: int
  convention: str = 'surroundocc'
  counts: np.ndarray = None

  def __post_init__(self):
    self.reset()

  def reset(self):
    self.counts = np.zeros((self.num_classes, 3), np.int64)

  def update(self, pred, gt):
    """pred [B,X,Y,Z] int, gt [B,X,Y,Z] uint8."""
    self.update_counts(_confusion_jit(jnp.asarray(pred), jnp.asarray(gt), num_classes=self.num_classes,
                                      ignore=self.ignore))

  def update_counts(self, counts):
    """Add a [C,3] (or [..., C, 3]) count array, e.g. from ``confusion_counts`` inside an eval step."""
    self.counts += np.asarray(counts, np.int64).reshape(-1, self.num_classes, 3).sum(0)

  def compute(self, convention: str | None = None):
    return iou_from_counts(self.counts, convention or self.convention)


def confusion_matrix(pred, gt, num_classes: int, mask=None):
  """Jittable Occ3D confusion matrix: [C, C] int32, hist[g, p] = #voxels with gt g and prediction p.

  pred [...] int, gt [...] uint8, mask [...] (any dtype, cast to bool; None: every voxel); voxels with gt
  outside 0..C-1 (255) are not counted, as ``Metric_mIoU.hist_info``. Sums over every leading axis.
  """
  c = num_classes
  pred = pred.reshape(-1).astype(jnp.int32)
  gt = gt.reshape(-1).astype(jnp.int32)
  keep = (gt >= 0) & (gt < c)
  if mask is not None:
    keep &= mask.reshape(-1).astype(bool)
  flat = jnp.where(keep, gt * c + jnp.clip(pred, 0, c - 1), c * c)
  return jnp.bincount(flat, length=c * c + 1)[:c * c].reshape(c, c).astype(jnp.int32)


def iou_from_confusion(hist, free: int) -> dict:
  """[C,C] confusion -> dict(miou, per_class [C] (free's too), iou) as float64 fractions.

  miou: nanmean of the per-class IoU over every class but `free` (a class with zero union is NaN and left
  out); iou: the geometry IoU of occupied (any label but free) against free.
  """
  hist = np.asarray(hist, np.float64)
  tp = np.diag(hist)
  with np.errstate(invalid='ignore', divide='ignore'):
    per_class = tp / (hist.sum(1) + hist.sum(0) - tp)
    occ = np.arange(len(hist)) != free
    geo_tp = hist[np.ix_(occ, occ)].sum()
    geo = geo_tp / (hist[occ].sum() + hist[:, occ].sum() - geo_tp)
    miou = np.nanmean(per_class[occ]) if np.any(~np.isnan(per_class[occ])) else np.nan
  return dict(miou=float(miou), per_class=per_class, iou=float(geo))


@dataclasses.dataclass
class Occ3DMetrics:
  """Streaming Occ3D metrics, one confusion matrix per mask in OCC3D_MASKS (camera, lidar, none)."""
  num_classes: int
  free: int
  hist: np.ndarray = None

  def __post_init__(self):
    self.reset()

  def reset(self):
    self.hist = np.zeros((len(OCC3D_MASKS), self.num_classes, self.num_classes), np.int64)

  def update(self, pred, gt, mask_camera, mask_lidar):
    """pred [B,X,Y,Z] int, gt [B,X,Y,Z] uint8, masks [B,X,Y,Z] (0/1 or bool)."""
    self.update_hist(_occ3d_jit(jnp.asarray(pred), jnp.asarray(gt), jnp.asarray(mask_camera),
                                jnp.asarray(mask_lidar), num_classes=self.num_classes))

  def update_hist(self, hist):
    """Add a [3, C, C] stack (camera, lidar, none) of confusion matrices, e.g. from ``occ3d_confusion``."""
    self.hist += np.asarray(hist, np.int64).reshape(len(OCC3D_MASKS), self.num_classes, self.num_classes)

  def compute(self, mask: str = 'camera') -> dict:
    return iou_from_confusion(self.hist[OCC3D_MASKS.index(mask)], self.free)


def occ3d_confusion(pred, gt, mask_camera, mask_lidar, num_classes: int):
  """Jittable [3, C, C] confusion matrices over the camera mask, the LiDAR mask and every voxel."""
  return jnp.stack([confusion_matrix(pred, gt, num_classes, mask_camera),
                    confusion_matrix(pred, gt, num_classes, mask_lidar),
                    confusion_matrix(pred, gt, num_classes)])


_confusion_jit = jax.jit(confusion_counts, static_argnames=('num_classes', 'ignore'))
_occ3d_jit = jax.jit(occ3d_confusion, static_argnames='num_classes')
