"""Kernels that XLA does not partition (Pallas TPU kernels, the CPU FFI custom calls), run once per device.

Under a mesh of several devices XLA sees such a kernel as one indivisible op: Mosaic refuses to partition it
("Mosaic kernels cannot be automatically partitioned"), and an FFI custom call has its operands all-gathered
and runs whole on every device (each device computing every sample). ``call`` runs the kernel in a
``shard_map`` instead, on the shards of a dim the mesh divides (``split_spec``).
"""

from collections.abc import Callable, Sequence

import jax
from jax.sharding import PartitionSpec as P


def mesh_of(x: jax.Array):
  """The mesh x is traced on (its aval's, else the context's abstract mesh); None without one of > 1 device."""
  mesh = jax.typeof(x).sharding.mesh
  if mesh.empty:
    mesh = jax.sharding.get_abstract_mesh()
  return None if mesh.empty or mesh.size == 1 else mesh


def split_spec(mesh, shape: Sequence[int], dims: Sequence[int]) -> P:
  """The first of ``dims`` whose size the mesh's size divides, split over every mesh axis; else (or with no
  mesh) replicated."""
  if mesh is None:
    return P()
  for dim in dims:
    if shape[dim] % mesh.size == 0:
      return P(*(None,) * dim, tuple(mesh.axis_names))
  return P()


def call(fn: Callable, mesh, in_specs, out_specs, *args):
  """``fn(*args)`` on each device's shards of ``args`` (a shard_map over ``mesh``); without a mesh, ``fn(*args)``."""
  if mesh is None:
    return fn(*args)
  return jax.shard_map(fn, mesh=mesh, in_specs=tuple(in_specs), out_specs=out_specs, check_vma=False)(*args)
