"""Interleaved batch splits: [B, ...] -> [k, B / k, ...] where part a holds samples a, a + k, a + 2k, ...

A batch sharded on its leading dim in contiguous blocks (B / devices samples per device, k dividing that)
stays spread over every device in every part, so a loop over the parts runs on all devices at once with no
data movement between them. Used by the train step's gradient accumulation and the model's batch passes.
"""

import jax
import jax.numpy as jnp


def split(x: jax.Array, k: int, what: str = 'batch') -> jax.Array:
  """[B, ...] -> [k, B / k, ...], part a = samples a, a + k, ...; ``what`` names the setting k comes from."""
  if x.shape[0] % k:
    raise ValueError(f'batch {x.shape[0]} is not divisible by {what} {k}')
  return jnp.swapaxes(x.reshape(x.shape[0] // k, k, *x.shape[1:]), 0, 1)


def merge(x: jax.Array) -> jax.Array:
  """The inverse of ``split``: [k, B / k, ...] -> [B, ...]."""
  return jnp.swapaxes(x, 0, 1).reshape(x.shape[0] * x.shape[1], *x.shape[2:])
