"""Orbax checkpoints of the whole run: TrainState (params, opt state, EMA, step, RNG, counters), the frozen
params (when any) and the grain iterator state, so a killed run resumes on the same trajectory.

Layout: <workdir>/checkpoints/<step>/{state,frozen,data}. Saves are async and atomic (orbax writes a tmp
dir and renames it), so a kill during a save leaves the previous checkpoint intact. Kept: the last
`keep` checkpoints plus the best by val mIoU (from the metrics passed with the evaluated saves).
"""

import json
import os

import grain
import jax
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as policies

from vggt_occ_jax.train.step import all_finite


class NonFiniteCheckpointError(RuntimeError):
  pass


class _IteratorSnapshot:
  """The iterator's state taken at save time (the async save may serialise it later)."""

  def __init__(self, iterator):
    state = iterator.get_state()
    self._state = state if isinstance(state, bytes) else json.dumps(state, indent=4).encode()

  def get_state(self) -> bytes:
    return self._state


def _best_metric(metrics) -> float:
  return float(metrics['miou'])


class Checkpointer:
  """CheckpointManager for `TrainState` + frozen params + data iterator."""

  def __init__(self, workdir: str, *, keep: int = 3, async_save: bool = True):
    preservation = policies.AnyPreservationPolicy([
        policies.LatestN(n=keep),
        policies.BestN(get_metric_fn=_best_metric, n=1, keep_checkpoints_without_metrics=False),
    ])
    self.directory = os.path.abspath(os.path.join(workdir, 'checkpoints'))
    self.manager = ocp.CheckpointManager(self.directory, options=ocp.CheckpointManagerOptions(
        preservation_policy=preservation, enable_async_checkpointing=async_save, create=True))
    self._finite = jax.jit(all_finite)

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def best_step(self) -> int | None:
    return self.manager.best_step()

  def save(self, step: int, state, frozen=None, data_iterator=None, metrics: dict | None = None) -> bool:
    """Starts an async save of everything at `step`; refuses (raises) a state holding NaN/Inf."""
    if not bool(self._finite((state.params, state.ema, state.opt_state))):
      raise NonFiniteCheckpointError(f'step {step}: the train state holds NaN/Inf; not saving it')
    items = dict(state=ocp.args.StandardSave(state))
    if frozen is not None and jax.tree.leaves(frozen):
      items['frozen'] = ocp.args.StandardSave(frozen)
    if data_iterator is not None:
      items['data'] = grain.checkpoint.CheckpointSave(_IteratorSnapshot(data_iterator))
    metrics = None if metrics is None else {k: float(v) for k, v in metrics.items()}
    return self.manager.save(step, args=ocp.args.Composite(**items), metrics=metrics, force=True)

  def restore(self, abstract_state, abstract_frozen=None, data_iterator=None, step: int | None = None):
    """-> (state, frozen or None) from `step` (default: latest); restores the iterator in place.

    `abstract_*` are pytrees of jax.ShapeDtypeStruct with shardings (jax.eval_shape + mesh shardings)."""
    step = self.manager.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f'no checkpoint under {self.directory}')
    items = dict(state=ocp.args.StandardRestore(abstract_state))
    if abstract_frozen is not None and jax.tree.leaves(abstract_frozen):
      items['frozen'] = ocp.args.StandardRestore(abstract_frozen)
    if data_iterator is not None:
      items['data'] = grain.checkpoint.CheckpointRestore(data_iterator)
    restored = self.manager.restore(step, args=ocp.args.Composite(**items))
    return restored['state'], restored.get('frozen') if 'frozen' in items else None

  def wait(self):
    self.manager.wait_until_finished()

  def close(self):
    self.manager.wait_until_finished()
    self.manager.close()
