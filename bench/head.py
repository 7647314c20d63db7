"""Paper-scale VGGT-Occ head (DPT neck + PA-DA decoder) on CPU: forward and forward+backward time, peak RSS.

Batch 1, 6 cameras at 378x672 (27x48 patches), random encoder tokens for the 4 consumed layers
[1,6,5+27*48,2048] (the frozen encoder is not run), a nuScenes-like ring of 6 pinhole cameras, paper grids
50x50x4 / 100x100x8 / 200x200x16. Parameters are random (values do not change the cost). Each (dtype, mode)
runs in a fresh subprocess so its peak RSS is its own; median of --runs timed runs after one warm-up.

  python bench/head.py [--runs 3] [--query-chunk N] [--mlp-chunk N] [--configs float32:fwd,float32:fwdbwd,...]

The memory switches (head.pada.query_chunk, head.mlp_chunk, head.remat) default to the paper config's. The
loss is the mean squared logit: a loss linear in the logits would give a constant cotangent, and XLA would then
compute the heads' backward from the parameters alone at the start of the program (and keep it live).
Before running, each config is compiled and its XLA temp-buffer size checked against --max-temp-gb (the
machine is shared: 24 GB); the compiled FLOP count is reported too.
"""

import argparse
import json
import resource
import subprocess
import sys
import time

import machine  # bench/machine.py

PATCH_HW = (27, 48)


def child(dtype_name: str, mode: str, runs: int, query_chunk: int | None, mlp_chunk: int | None, max_temp_gb: float,
          remat: bool):
  import jax
  import jax.numpy as jnp
  import numpy as np
  from flax import nnx

  from configs import surroundocc_nuscenes
  from vggt_occ_jax import config
  from vggt_occ_jax.models.occ.model import build_decoder, build_neck, run_head
  from vggt_occ_jax.models.precision import Policy

  full = surroundocc_nuscenes.get_config()
  cfg = full.model
  cfg.dtype = dtype_name
  if query_chunk is not None:
    cfg.head.pada.query_chunk = query_chunk or None
  if mlp_chunk is not None:
    cfg.head.mlp_chunk = mlp_chunk or None
  cfg.head.remat = cfg.head.remat or remat
  cfg = config.parse(full).model
  dtype = jnp.dtype(dtype_name)
  h, w = 14 * PATCH_HW[0], 14 * PATCH_HW[1]
  dim_in = 2 * cfg.encoder.aggregator.embed_dim

  def build():
    policy = Policy.named(dtype_name)
    return build_neck(cfg, dim_in, policy=policy, rngs=nnx.Rngs(0)), build_decoder(cfg, policy=policy, rngs=nnx.Rngs(1))

  graphdef, abstract = nnx.split(nnx.eval_shape(build))
  rng = np.random.default_rng(0)
  state = jax.tree.map(lambda s: jnp.asarray(0.02 * rng.standard_normal(s.shape, np.float32), s.dtype), abstract)
  p = 5 + PATCH_HW[0] * PATCH_HW[1]
  tokens = {l: jnp.asarray(rng.standard_normal((1, 6, p, dim_in), np.float32), dtype) for l in cfg.encoder.layers}
  k = np.tile(np.array([[0.42 * 1266, 0, w / 2], [0, 0.42 * 1266, h / 2], [0, 0, 1]], np.float32), (1, 6, 1, 1))
  yaw = np.deg2rad([0, -55, 55, 180, 110, -110])
  l2c = np.zeros((1, 6, 4, 4), np.float32)
  for i, a in enumerate(yaw):  # camera looks along (-sin a, cos a) in the LiDAR frame, 1.8 m up
    c, s = np.cos(a), np.sin(a)
    l2c[0, i, :3, :3] = [[c, s, 0], [0, 0, -1], [-s, c, 0]]
    l2c[0, i, :3, 3] = l2c[0, i, :3, :3] @ np.array([0, 0, -1.8])
    l2c[0, i, 3, 3] = 1
  k, l2c = jnp.asarray(k), jnp.asarray(l2c)

  def loss(st, tokens, k, l2c):
    neck, dec = nnx.merge(graphdef, st)
    out = run_head(neck, dec, tokens, 5, (h, w), k, l2c)
    return sum(jnp.mean(jnp.square(l)) for l in out['logits'])

  t0 = time.perf_counter()
  fn = jax.jit(loss if mode == 'fwd' else jax.grad(loss)).lower(state, tokens, k, l2c).compile()
  compile_s = time.perf_counter() - t0
  mem = fn.memory_analysis()
  temp_gb = getattr(mem, 'temp_size_in_bytes', 0) / 2 ** 30
  cost = fn.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  info = dict(dtype=dtype_name, mode=mode, remat=cfg.head.remat, query_chunk=cfg.head.pada.query_chunk,
              mlp_chunk=cfg.head.mlp_chunk, compile_s=compile_s, xla_temp_gb=temp_gb,
              xla_gflops=float(cost.get('flops', 0)) / 1e9)
  if temp_gb > max_temp_gb:
    print(json.dumps(dict(info, skipped=f'XLA temp buffers {temp_gb:.1f} GB > --max-temp-gb {max_temp_gb}')))
    return
  t0 = time.perf_counter()
  jax.block_until_ready(fn(state, tokens, k, l2c))
  first = time.perf_counter() - t0
  times = machine.timed(lambda: jax.block_until_ready(fn(state, tokens, k, l2c)), runs, warmup=0)
  print(json.dumps(dict(info, **times, first_run_s=first,
                        peak_rss_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20)))


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument('--runs', type=int, default=3)
  ap.add_argument('--query-chunk', type=int, default=None, help="PA-DA queries per chunk (0: all; default: config's)")
  ap.add_argument('--mlp-chunk', type=int, default=None, help="voxels per per-voxel slab (0: all; default: config's)")
  ap.add_argument('--configs', default='float32:fwd,float32:fwdbwd,bfloat16:fwd,bfloat16:fwdbwd')
  ap.add_argument('--timeout', type=int, default=900)
  ap.add_argument('--max-temp-gb', type=float, default=16.0, help='skip running a config whose XLA buffers exceed this')
  ap.add_argument('--remat', action='store_true', help='rematerialise every decoder block (model.head.remat)')
  ap.add_argument('--child', default=None)
  a = ap.parse_args()
  if a.child:
    dtype, mode = a.child.split(':')
    child(dtype, mode, a.runs, a.query_chunk, a.mlp_chunk, a.max_temp_gb, a.remat)
    return
  results = []
  for conf in a.configs.split(','):
    chunks = [f'--{k}={v}' for k, v in (('query-chunk', a.query_chunk), ('mlp-chunk', a.mlp_chunk)) if v is not None]
    cmd = [sys.executable, __file__, '--child', conf, '--runs', str(a.runs), '--max-temp-gb', str(a.max_temp_gb),
           *chunks] + (['--remat'] if a.remat else [])
    try:
      r = subprocess.run(cmd, capture_output=True, text=True, timeout=a.timeout, check=False)
      lines = [l for l in r.stdout.splitlines() if l.startswith('{')]
      errors = [l for l in r.stderr.splitlines() if 'Error' in l or 'error' in l][-5:] or r.stderr[-1500:]
      results.append(json.loads(lines[-1]) if lines else dict(config=conf, error=errors))
    except subprocess.TimeoutExpired:
      results.append(dict(config=conf, error=f'timeout {a.timeout}s'))
  print(json.dumps(dict(
      bench='head', what='DPT neck + PA-DA decoder, paper config, batch 1, 6 cameras 378x672, random encoder tokens',
      results=results,
      machine=machine.describe(),
  ), indent=1))


if __name__ == '__main__':
  main()
