"""The per-voxel class prior baseline: the most frequent training label at each voxel.

The prior ignores images entirely; it predicts, for every voxel (i, j, k) of the finest grid, the label that
occurs most often there over the training split (255 ignored, ties to the lowest label, i.e. free first).
Evaluated on val with the same metrics as the model, it is the floor the main job has to beat.
"""

import hashlib
import json
import os
from collections.abc import Iterable

import numpy as np
import tqdm

from vggt_occ_jax import metrics as metrics_lib
from vggt_occ_jax.config import DataConfig, to_dict

NUM_CLASSES = 17
IGNORE = 255


def label_counts(labels: Iterable[np.ndarray], grid_size=None) -> np.ndarray:
  """Per-voxel histogram of labels.

  Args:
    labels: iterable of uint8 arrays [B,X,Y,Z] (or [X,Y,Z]); 255 is skipped.
    grid_size: (X,Y,Z), only needed when `labels` may be empty.
  Returns:
    int64 [X,Y,Z,17] counts.
  """
  counts = None if grid_size is None else np.zeros((*grid_size, NUM_CLASSES), np.int64)
  for occ in labels:
    occ = np.asarray(occ)
    occ = occ.reshape((-1,) + occ.shape[-3:])
    if counts is None:
      counts = np.zeros((*occ.shape[1:], NUM_CLASSES), np.int64)
    num_voxels = int(np.prod(occ.shape[1:]))
    flat = occ.reshape(occ.shape[0], num_voxels).astype(np.int64)
    voxel = np.broadcast_to(np.arange(num_voxels), flat.shape)
    keep = flat != IGNORE
    counts += np.bincount(voxel[keep] * NUM_CLASSES + flat[keep],
                          minlength=num_voxels * NUM_CLASSES).reshape(counts.shape)
  if counts is None:
    raise ValueError('label_counts: no labels and no grid_size')
  return counts


def prior_from_counts(counts: np.ndarray) -> np.ndarray:
  """[X,Y,Z,17] counts -> uint8 [X,Y,Z] most frequent label (ties and unseen voxels -> lowest label, 0 free)."""
  return np.argmax(counts, axis=-1).astype(np.uint8)


def split_labels(data_cfg: DataConfig, split: str, *, progress: bool = True, desc: str = ''):
  """Yields the unaugmented occ batches [B,X,Y,Z] of one split, each sample once, in dataset order."""
  from vggt_occ_jax.data import pipeline  # local: the data stack is heavy and only needed here
  loader = pipeline.make_loader(data_cfg, split, seed=0, shuffle=False, num_epochs=1, augment_data=False,
                                drop_remainder=False, process_index=0, process_count=1)
  for batch in tqdm.tqdm(loader, desc=desc or f'labels[{split}]', disable=not progress, leave=False):
    yield np.asarray(batch['occ'])


def _cache_path(data_cfg: DataConfig) -> str:
  """The prior's cache file inside the data root, keyed by everything that changes the train labels (the
  train info file's size and mtime included, so a regenerated dataset gets a new prior)."""
  from vggt_occ_jax.data import pipeline  # local: see split_labels
  info = pipeline.info_path(data_cfg, 'train')
  stat = os.stat(info) if os.path.exists(info) else None
  key = json.dumps(dict(info=info, stat=stat and [stat.st_size, stat.st_mtime_ns], grid=list(data_cfg.grid_size),
                        pc_range=[float(v) for v in data_cfg.pc_range],
                        synthetic=to_dict(data_cfg.synthetic) if data_cfg.kind == 'synthetic' else None),
                   sort_keys=True, default=str)
  digest = hashlib.sha1(key.encode()).hexdigest()[:12]
  return os.path.join(data_cfg.root, f'class_prior_{digest}.npz')


def class_prior(data_cfg: DataConfig, *, progress: bool = True) -> np.ndarray:
  """The per-voxel prior [X,Y,Z] uint8 of the train split, computed once and cached in data_cfg.root."""
  path = _cache_path(data_cfg)
  if os.path.exists(path):
    with np.load(path) as f:
      return f['prior']
  counts = label_counts(split_labels(data_cfg, 'train', progress=progress, desc='prior[train]'),
                        grid_size=tuple(data_cfg.grid_size))
  prior = prior_from_counts(counts)
  path = _cache_path(data_cfg)  # again: reading the split may have generated the (synthetic) dataset
  os.makedirs(data_cfg.root, exist_ok=True)
  tmp = path + '.tmp.npz'
  np.savez_compressed(tmp, prior=prior, counts=counts.astype(np.int32))
  os.replace(tmp, path)
  return prior


def prior_metrics(data_cfg: DataConfig, split: str = 'val', *, progress: bool = True) -> dict:
  """Metrics (metrics.OccMetrics.compute() dict) of the train-split prior evaluated on `split`."""
  prior = class_prior(data_cfg, progress=progress)
  metrics = metrics_lib.OccMetrics()
  for occ in split_labels(data_cfg, split, progress=progress, desc=f'prior[{split}]'):
    metrics.update(np.broadcast_to(prior, occ.shape), occ)
  return metrics.compute()
