"""The TPU kernels of vggt_occ_jax/ops/backend.py compiled for a TPU topology (deviceless libtpu, tiny shapes).

The default backend stays the CPU (conftest); these compiles check that 'auto' takes the TPU branch when the
program is lowered for TPU devices, and that it compiles there with and without a mesh.
"""

import jax
import jax.numpy as jnp
import pytest
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from vggt_occ_jax.models.vggt import attention as attn


@pytest.fixture(scope='module')
def devices():
  from jax.experimental import topologies
  return list(topologies.get_topology_desc('v5e:2x2', 'tpu').devices)


def _compile(fn, *specs):
  compiled = jax.jit(fn).lower(*specs).compile()
  mem = compiled.memory_analysis()
  assert mem.argument_size_in_bytes > 0 and mem.output_size_in_bytes > 0
  return compiled.as_text()


def _grads(fn):
  return jax.grad(lambda *a: jnp.sum(fn(*a).astype(jnp.float32)), tuple(range(3)))


def test_attention_auto_is_splash_on_one_chip(devices):
  spec = jax.ShapeDtypeStruct((2, 200, 2, 64), jnp.bfloat16, sharding=jax.sharding.SingleDeviceSharding(devices[0]))
  for fn in (attn.attention, _grads(attn.attention)):
    assert 'tpu_custom_call' in _compile(fn, spec, spec, spec)  # the Pallas kernel, not the chunked loop


@pytest.mark.parametrize('batch,spec', [(4, P(('data', 'fsdp'))), (1, P())], ids=['batch_sharded', 'batch_1'])
def test_attention_auto_under_a_mesh(devices, batch, spec):
  # Mosaic kernels are not partitioned automatically: the shard_map over the batch (or the heads) must be there.
  mesh = jax.make_mesh((2, 2), ('data', 'fsdp'), axis_types=(jax.sharding.AxisType.Auto,) * 2, devices=devices)
  x = jax.ShapeDtypeStruct((batch, 200, 4, 64), jnp.bfloat16, sharding=NamedSharding(mesh, spec))
  for fn in (attn.attention, _grads(attn.attention)):
    hlo = _compile(fn, x, x, x)
    assert 'tpu_custom_call' in hlo and 'all-gather' not in hlo


def test_shard_spec():
  mesh = jax.sharding.AbstractMesh((2, 2), ('data', 'fsdp'))
  assert attn._shard_spec(mesh, (8, 16, 256, 64)) == P(('data', 'fsdp'))
  assert attn._shard_spec(mesh, (1, 16, 256, 64)) == P(None, ('data', 'fsdp'))
  assert attn._shard_spec(mesh, (2, 6, 256, 64)) == P()
