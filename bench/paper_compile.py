"""Lowers and compiles the paper config's train step for an 8-device mesh from abstract shapes (no weights).

  python bench/paper_compile.py [--devices 8] [--fsdp 1] [--per_device 3] [--accum 4] [--remat] [--lovasz_groups 8]

The mesh is simulated on CPU (--xla_force_host_platform_device_count); the step is the real one (frozen bf16
VGGT-1B encoder outside the gradient, fp32 head params + AdamW + EMA, accumulation over `accum` micro-batches
of `per_device` samples per device). Prints one JSON object with XLA's per-device memory analysis (bytes and
GiB), the parameter counts and the lowering / compile times. CPU XLA's buffer assignment is not the GPU/TPU
one, so the temp figure is indicative; arguments/outputs (state, frozen weights, batch) are exact.
"""

import argparse
import json
import os
import resource
import sys
import time

import machine  # bench/machine.py

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def parse():
  p = argparse.ArgumentParser()
  p.add_argument('--devices', type=int, default=8)
  p.add_argument('--fsdp', type=int, default=1, help="size of the mesh's fsdp axis (params/opt state sharded)")
  p.add_argument('--per_device', type=int, default=3, help='micro-batch samples per device (paper: 3 per GPU)')
  p.add_argument('--accum', type=int, default=4, help='accumulation steps (paper: 4)')
  p.add_argument('--remat', action='store_true', help='remat every encoder block')
  p.add_argument('--head_remat', action='store_true', help='remat the decoder blocks (model.head.remat)')
  p.add_argument('--lovasz_groups', type=int, default=1, help='train.lovasz_groups (8: one Lovasz per data shard)')
  return p.parse_args()


def main():
  args = parse()
  os.environ['JAX_PLATFORMS'] = 'cpu'
  os.environ['XLA_FLAGS'] = f'--xla_force_host_platform_device_count={args.devices}'
  sys.path.insert(0, ROOT)
  import jax
  import numpy as np

  from configs import surroundocc_nuscenes
  from vggt_occ_jax import config
  from vggt_occ_jax.train import loop

  cfg = surroundocc_nuscenes.get_config()
  cfg.mesh.fsdp = args.fsdp
  cfg.train.accum_steps = args.accum
  cfg.data.batch_size = args.per_device * args.devices * args.accum
  cfg.model.encoder.remat = args.remat
  cfg.model.head.remat = args.head_remat
  cfg.train.lovasz_groups = args.lovasz_groups
  cfg = config.parse(cfg)
  t0 = time.perf_counter()
  run = loop.setup(cfg, loop.occupancy_task(), abstract=True)
  h, w = cfg.data.image_size
  b, s = cfg.data.batch_size, 6 * cfg.data.num_frames
  spec = lambda shape, dtype: jax.ShapeDtypeStruct(shape, dtype, sharding=run.batch_sharding)
  batch = dict(images=spec((b, s, h, w, 3), np.uint8), intrinsics=spec((b, s, 3, 3), np.float32),
               lidar2cam=spec((b, s, 4, 4), np.float32), occ=spec((b, *cfg.data.grid_size), np.uint8))
  lowered = run.train_step.lower(run.state, run.frozen, batch)
  t_lower = time.perf_counter() - t0
  t0 = time.perf_counter()
  compiled = lowered.compile()
  t_compile = time.perf_counter() - t0
  mem = compiled.memory_analysis()
  fields = ('argument_size_in_bytes', 'output_size_in_bytes', 'alias_size_in_bytes', 'temp_size_in_bytes',
            'generated_code_size_in_bytes')
  per_device = {f: int(getattr(mem, f)) for f in fields if hasattr(mem, f)}
  live = per_device['argument_size_in_bytes'] + per_device['output_size_in_bytes'] - per_device.get(
      'alias_size_in_bytes', 0) + per_device['temp_size_in_bytes']
  count = lambda tree: int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))
  nbytes = lambda tree: int(sum(np.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(tree)))
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  print(json.dumps(dict(
      bench='paper_compile', config='configs/surroundocc_nuscenes.py', devices=args.devices,
      mesh=dict(run.mesh.shape), global_batch=b, micro_batch=b // args.accum, accum_steps=args.accum,
      per_device_micro_batch=args.per_device, image_size=[h, w], grid_size=list(cfg.data.grid_size),
      dtype=cfg.model.dtype, encoder_remat=args.remat, head_remat=args.head_remat,
      lovasz_groups=args.lovasz_groups,
      trainable_params=count(run.state.params), frozen_params=count(run.frozen),
      train_state_bytes_total=nbytes(run.state), frozen_bytes_total=nbytes(run.frozen),
      per_device_memory=per_device, per_device_memory_gib={k: v / 2**30 for k, v in per_device.items()},
      per_device_peak_estimate_gib=live / 2**30,
      flops_per_step_per_device=float(cost.get('flops', float('nan'))) if cost else None,
      lower_s=t_lower, compile_s=t_compile, host_peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
      machine=machine.describe())))


if __name__ == '__main__':
  main()
