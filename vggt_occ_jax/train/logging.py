"""Run metrics: one JSON line per record in <workdir>/metrics.jsonl and TensorBoard events in <workdir>/tb.

Only process 0 writes; every process may call. Values are scalars (python or 0-d arrays); nested dicts are
flattened with '/' (e.g. 'val/miou').
"""

import json
import os
import time
from collections.abc import Mapping

import jax
import numpy as np


def flatten(metrics: Mapping, prefix: str = '') -> dict[str, float]:
  out = {}
  for k, v in metrics.items():
    key = f'{prefix}{k}'
    if isinstance(v, Mapping):
      out.update(flatten(v, f'{key}/'))
    elif np.ndim(v) == 0:
      out[key] = float(v)
  return out


class MetricLogger:
  """JSONL + TensorBoard writer (tensorboardX)."""

  def __init__(self, workdir: str, *, tensorboard: bool = True):
    self.active = jax.process_index() == 0
    self._jsonl = self._tb = None
    if self.active:
      os.makedirs(workdir, exist_ok=True)
      self._jsonl = open(os.path.join(workdir, 'metrics.jsonl'), 'a', encoding='utf-8')
      if tensorboard:
        import tensorboardX
        self._tb = tensorboardX.SummaryWriter(os.path.join(workdir, 'tb'))

  def write(self, step: int, metrics: Mapping, prefix: str = ''):
    if not self.active:
      return
    flat = flatten(metrics, prefix)
    self._jsonl.write(json.dumps(dict(step=int(step), time=time.time(), **flat)) + '\n')
    self._jsonl.flush()
    if self._tb is not None:
      for k, v in flat.items():
        self._tb.add_scalar(k, v, int(step))

  def write_text(self, step: int, tag: str, text: str):
    if self.active and self._tb is not None:
      self._tb.add_text(tag, text, int(step))

  def close(self):
    if self._jsonl is not None:
      self._jsonl.close()
    if self._tb is not None:
      self._tb.close()
