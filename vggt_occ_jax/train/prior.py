"""The per-voxel class prior baseline: the most frequent training label at each voxel.

The prior ignores images entirely; it predicts, for every voxel (i, j, k) of the finest grid, the label that
occurs most often there over the training split (the ignore label skipped; ties and voxels never labelled go to
free first, then to the lowest label). Evaluated on val with the same metrics as the model, it is the floor
the main job has to beat.
"""

import hashlib
import json
import os
from collections.abc import Iterable

import jax
import numpy as np
import tqdm

from vggt_occ_jax.config import DataConfig, to_dict
from vggt_occ_jax.train import evaluate as eval_lib


def label_counts(labels: Iterable[np.ndarray], num_classes: int, ignore: int, grid_size=None) -> np.ndarray:
  """Per-voxel histogram of labels.

  Args:
    labels: iterable of uint8 arrays [B,X,Y,Z] (or [X,Y,Z]) in 0..num_classes-1 or `ignore` (skipped).
    grid_size: (X,Y,Z), only needed when `labels` may be empty.
  Returns:
    int64 [X,Y,Z,num_classes] counts.
  """
  c = num_classes
  counts = None if grid_size is None else np.zeros((*grid_size, c), np.int64)
  for occ in labels:
    occ = np.asarray(occ)
    occ = occ.reshape((-1,) + occ.shape[-3:])
    if counts is None:
      counts = np.zeros((*occ.shape[1:], c), np.int64)
    num_voxels = int(np.prod(occ.shape[1:]))
    flat = occ.reshape(occ.shape[0], num_voxels).astype(np.int64)
    voxel = np.broadcast_to(np.arange(num_voxels), flat.shape)
    keep = flat != ignore
    counts += np.bincount(voxel[keep] * c + flat[keep], minlength=num_voxels * c).reshape(counts.shape)
  if counts is None:
    raise ValueError('label_counts: no labels and no grid_size')
  return counts


def prior_from_counts(counts: np.ndarray, free: int) -> np.ndarray:
  """[X,Y,Z,C] counts -> uint8 [X,Y,Z] most frequent label; a tie with free (unseen voxels too) goes to free,
  other ties to the lowest label."""
  best = np.argmax(counts, axis=-1)
  tie_free = np.take_along_axis(counts, best[..., None], -1)[..., 0] == counts[..., free]
  return np.where(tie_free, free, best).astype(np.uint8)


def split_labels(data_cfg: DataConfig, split: str, *, progress: bool = True, desc: str = ''):
  """Yields the unaugmented label batches of one split, each sample once, in dataset order: dicts of the
  `evaluate.label_keys` entries (occ [B,X,Y,Z], Occ3D's masks)."""
  from vggt_occ_jax.data import pipeline  # local: the data stack is heavy and only needed here
  loader = pipeline.make_loader(data_cfg, split, seed=0, shuffle=False, num_epochs=1, augment_data=False,
                                drop_remainder=False, process_index=0, process_count=1)
  keys = eval_lib.label_keys(data_cfg.label_space)
  for batch in tqdm.tqdm(loader, desc=desc or f'labels[{split}]', disable=not progress, leave=False):
    yield {k: np.asarray(batch[k]) for k in keys}


def _cache_path(data_cfg: DataConfig, mask: str | None) -> str:
  """The prior's cache file inside the data root, keyed by everything that changes the train labels (the
  train info file's size and mtime included, so a regenerated dataset gets a new prior)."""
  from vggt_occ_jax.data import pipeline  # local: see split_labels
  info = pipeline.info_path(data_cfg, 'train')
  stat = os.stat(info) if os.path.exists(info) else None
  key = json.dumps(dict(info=info, stat=stat and [stat.st_size, stat.st_mtime_ns], grid=list(data_cfg.grid_size),
                        pc_range=[float(v) for v in data_cfg.pc_range], labels=to_dict(data_cfg.label_space), mask=mask,
                        synthetic=to_dict(data_cfg.synthetic) if data_cfg.kind == 'synthetic' else None),
                   sort_keys=True, default=str)
  digest = hashlib.sha1(key.encode()).hexdigest()[:12]
  return os.path.join(data_cfg.root, f'class_prior_{digest}.npz')


def class_prior(data_cfg: DataConfig, *, mask: str | None = None, progress: bool = True) -> np.ndarray:
  """The per-voxel prior [X,Y,Z] uint8 of the train split, computed once and cached in data_cfg.root.

  mask: 'camera' | 'lidar' counts only the voxels Occ3D's mask_<mask> marks visible (the voxels a model
  trained with that `train.loss_mask` learns from); None: every labelled voxel.
  """
  path = _cache_path(data_cfg, mask)
  if os.path.exists(path):
    with np.load(path) as f:
      return f['prior']
  space = data_cfg.label_space
  labels = (b['occ'] if mask is None else np.where(b[f'mask_{mask}'] != 0, b['occ'], space.ignore)
            for b in split_labels(data_cfg, 'train', progress=progress, desc='prior[train]'))
  counts = label_counts(labels, space.num_classes, space.ignore, grid_size=tuple(data_cfg.grid_size))
  prior = prior_from_counts(counts, space.free)
  path = _cache_path(data_cfg, mask)  # again: reading the split may have generated the (synthetic) dataset
  os.makedirs(data_cfg.root, exist_ok=True)
  tmp = path + '.tmp.npz'
  np.savez_compressed(tmp, prior=prior, counts=counts.astype(np.int32))
  os.replace(tmp, path)
  return prior


def prior_metrics(data_cfg: DataConfig, split: str = 'val', *, mask: str | None = None,
                  progress: bool = True) -> dict:
  """Metrics (`evaluate.metrics_from_counts` dict) of the train-split prior (`class_prior(mask=...)`) on `split`."""
  space = data_cfg.label_space
  prior = class_prior(data_cfg, mask=mask, progress=progress)
  step = jax.jit(lambda pred, labels: eval_lib.batch_counts(pred, labels, space))
  counts = np.zeros(eval_lib.count_shape(space), np.int64)
  for labels in split_labels(data_cfg, split, progress=progress, desc=f'prior[{split}]'):
    pred = np.broadcast_to(prior, labels['occ'].shape).astype(np.int32)
    counts += np.asarray(step(pred, labels), np.int64)
  return eval_lib.metrics_from_counts(counts, space)
