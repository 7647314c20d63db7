"""Voxel grid <-> metric LiDAR frame (DESIGN conventions).

pc_range = (x_min, y_min, z_min, x_max, y_max, z_max); voxel (i, j, k) spans
[min + idx * size, min + (idx + 1) * size) with size = (max - min) / grid_size and centre min + (idx + 0.5) * size.
"""

from collections.abc import Sequence

import jax
import jax.numpy as jnp


def voxel_size(grid_size: Sequence[int], pc_range: Sequence[float]) -> jax.Array:
  """[3] metres per voxel along x, y, z."""
  lo, hi = jnp.asarray(pc_range[:3], jnp.float32), jnp.asarray(pc_range[3:], jnp.float32)
  return (hi - lo) / jnp.asarray(grid_size, jnp.float32)


def index_to_center(index: jax.Array, grid_size: Sequence[int], pc_range: Sequence[float]) -> jax.Array:
  """Integer (or float) indices [..., 3] (i, j, k) -> voxel centres [..., 3] float32 in metres."""
  lo = jnp.asarray(pc_range[:3], jnp.float32)
  return lo + (jnp.asarray(index, jnp.float32) + 0.5) * voxel_size(grid_size, pc_range)


def voxel_centers(grid_size: Sequence[int], pc_range: Sequence[float]) -> jax.Array:
  """[X, Y, Z, 3] float32 centres of every voxel, indexed [i, j, k]."""
  idx = jnp.stack(jnp.meshgrid(*(jnp.arange(n) for n in grid_size), indexing='ij'), axis=-1)
  return index_to_center(idx, grid_size, pc_range)
