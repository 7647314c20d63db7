"""The paper's optimizer: clip_by_global_norm -> AdamW with linear warmup and cosine decay.

Gradient accumulation is not an optax wrapper here: the train step averages the gradients of
`train.accum_steps` micro-batches (a `lax.scan` inside one jitted call), so one call = one optimizer step
and the schedule counts optimizer steps.
"""

import jax
import jax.numpy as jnp
import optax

from vggt_occ_jax.config import TrainConfig


def lr_schedule(train_cfg: TrainConfig) -> optax.Schedule:
  """0 -> lr linearly over warmup_steps, then cosine to end_lr at `steps`."""
  return optax.warmup_cosine_decay_schedule(
      init_value=0.0,
      peak_value=train_cfg.lr,
      warmup_steps=train_cfg.warmup_steps,
      decay_steps=max(train_cfg.steps, train_cfg.warmup_steps + 1),
      end_value=train_cfg.end_lr)


def global_norm(tree) -> jax.Array:
  """sqrt(sum of squares) over every leaf, behind an optimization barrier.

  Without the barrier XLA fuses the 300-leaf reduction chain into each per-leaf update kernel, which made
  the tiny train step's compile 5x slower (136 s against 27 s for its gradient alone) and recomputes it.
  """
  return jax.lax.optimization_barrier(optax.tree.norm(tree))


def clip_by_global_norm(max_norm: float) -> optax.GradientTransformationExtraArgs:
  """``optax.clip_by_global_norm`` (g * max_norm / |g| when |g| >= max_norm).

  ``update(..., grad_norm=n)`` takes the norm the caller already has (the train step computes it once for its
  non-finite check and its metric); without it the norm is computed here.
  """
  def update(updates, state, params=None, *, grad_norm=None, **extra_args):
    del params, extra_args
    norm = global_norm(updates) if grad_norm is None else grad_norm
    scale = jnp.where(norm < max_norm, 1.0, max_norm / norm)
    return jax.tree.map(lambda g: g * scale.astype(g.dtype), updates), state
  return optax.GradientTransformationExtraArgs(lambda params: optax.EmptyState(), update)


def make_optimizer(train_cfg: TrainConfig) -> optax.GradientTransformationExtraArgs:
  """clip_by_global_norm(clip_norm) -> AdamW(schedule, weight_decay) on every trainable param (torch default).

  ``update`` accepts ``grad_norm=`` (the gradients' global norm, if already known) for the clip.
  """
  return optax.chain(
      clip_by_global_norm(train_cfg.clip_norm),
      optax.adamw(lr_schedule(train_cfg), b1=0.9, b2=0.999, eps=1e-8, weight_decay=train_cfg.weight_decay))
