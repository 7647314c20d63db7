"""Device mesh with axes ('data', 'fsdp') and the shardings of batches and train state.

The batch's leading dim is split over both axes (every device holds different samples). Parameters,
optimizer state and EMA are replicated, or with fsdp > 1 sharded ZeRO-3 style along 'fsdp': each array
big enough is split on its largest dim divisible by the fsdp size (rule by shape, as big_vision's `fsdp`).
"""

from collections.abc import Mapping

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from vggt_occ_jax.config import MeshConfig

AXES = ('data', 'fsdp')
BATCH_AXES = ('data', 'fsdp')
# Arrays smaller than this stay replicated under fsdp: sharding them costs more in collectives than it saves.
FSDP_MIN_SIZE = 2**14


def make_mesh(mesh_cfg: MeshConfig, devices=None) -> jax.sharding.Mesh:
  """A (data, fsdp) mesh over all (or the given) devices; a size of -1 takes the remaining devices."""
  devices = jax.devices() if devices is None else list(devices)
  n = len(devices)
  data, fsdp = mesh_cfg.data, mesh_cfg.fsdp
  if data == -1 and fsdp == -1:
    raise ValueError('at most one of mesh.data and mesh.fsdp may be -1')
  if data == -1:
    data = n // fsdp
  if fsdp == -1:
    fsdp = n // data
  if data * fsdp != n:
    raise ValueError(f'mesh {data}x{fsdp} does not cover the {n} devices')
  # Auto axes: the jit's in/out shardings drive propagation; model code needs no sharding annotations.
  return jax.make_mesh((data, fsdp), AXES, axis_types=(jax.sharding.AxisType.Auto,) * 2, devices=devices)


def replicated(mesh: jax.sharding.Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def batch_sharding(mesh: jax.sharding.Mesh) -> NamedSharding:
  """Leading (batch) dim over every device; the rest replicated."""
  return NamedSharding(mesh, P(BATCH_AXES))


def fsdp_spec(shape: tuple[int, ...], fsdp_size: int, min_size: int = FSDP_MIN_SIZE) -> P:
  """PartitionSpec that splits the largest dim divisible by `fsdp_size` over 'fsdp' (else replicated)."""
  if fsdp_size <= 1 or int(np.prod(shape, dtype=np.int64)) < min_size:
    return P()
  for dim in sorted(range(len(shape)), key=lambda d: -shape[d]):
    if shape[dim] % fsdp_size == 0:
      return P(*(None,) * dim, 'fsdp')
  return P()


def state_shardings(mesh: jax.sharding.Mesh, tree, fsdp: bool | None = None):
  """NamedShardings for a (possibly abstract) pytree: FSDP by shape when the mesh's fsdp axis is > 1."""
  size = mesh.shape['fsdp']
  fsdp = size > 1 if fsdp is None else fsdp
  return jax.tree.map(lambda x: NamedSharding(mesh, fsdp_spec(tuple(x.shape), size if fsdp else 1)), tree)


def shard_batch(batch: Mapping[str, np.ndarray], sharding: NamedSharding) -> dict[str, jax.Array]:
  """Process-local numpy batch -> global jax.Arrays (leading dim concatenated over processes)."""
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in batch.items()}


def to_global(tree, shardings):
  """Host values identical on every process (e.g. a freshly initialised model) -> global jax.Arrays."""
  def put(x, sharding):
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])
  return jax.tree.map(put, tree, shardings)


def abstract(tree, shardings):
  """jax.ShapeDtypeStruct leaves with shardings (restore / compile targets)."""
  return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)
