"""The encoder's Linear layers: the CPU kernel, XLA's dot and torch's F.linear, same run, bf16 and float32.

Shapes: the bench config's qkv / fc1 / fc2 / proj ([3486, 384] tokens x width 384, MLP 1536) and VGGT-1B's qkv /
fc1 / fc2 at 6 x 378x672 ([7806, 1024], MLP 4096). bf16: bf16 operands, float32 accumulation, the bias added in
float32, a bf16 result (autocast's Linear); float32: all float32. Sides: ``ops/cpu_kernels.linear`` (AMX for
bf16, AVX-512 for float32), ``models/linear._xla_dense`` (XLA's dot, YNNPACK on XLA:CPU) and torch's
``F.linear`` (oneDNN for bf16, MKL for float32; 2 threads). The three run interleaved, ``--rounds`` rounds of
``--runs`` calls each, so load changes hit all of them. Prints one JSON object: per dtype, shape and side the
median and min ms and the median's GFLOP/s; the kernels need a CPU with AMX-BF16 (bench/machine.py reports
amx_bf16).

  python bench/linear.py [--runs 10] [--rounds 3] [--dtype bfloat16 float32]
"""

import argparse
import json
import os

import machine  # bench/machine.py

SHAPES = {'qkv': (3486, 384, 1152), 'fc1': (3486, 384, 1536), 'fc2': (3486, 1536, 384), 'proj': (3486, 384, 384),
          'vggt_1b_qkv': (7806, 1024, 3072), 'vggt_1b_fc1': (7806, 1024, 4096), 'vggt_1b_fc2': (7806, 4096, 1024)}


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument('--runs', type=int, default=10)
  ap.add_argument('--rounds', type=int, default=3)
  ap.add_argument('--dtype', nargs='+', choices=('bfloat16', 'float32'), default=['bfloat16', 'float32'])
  args = ap.parse_args()
  os.environ.setdefault('JAX_PLATFORMS', 'cpu')
  import jax
  import jax.numpy as jnp
  import numpy as np
  import torch
  import torch.nn.functional as F

  from vggt_occ_jax.models import linear
  from vggt_occ_jax.ops import cpu_kernels

  cpu_kernels.require()
  torch.set_num_threads(2)
  kernel, xla = jax.jit(cpu_kernels.linear), jax.jit(linear._xla_dense)
  rng = np.random.default_rng(0)
  out = {}
  for dtype in args.dtype:
    out[dtype] = {}
    for name, (m, k, n) in SHAPES.items():
      x, w, b = (rng.standard_normal(s).astype(np.float32) for s in ((m, k), (k, n), (n,)))
      jx, jw, jb = (jnp.asarray(a, dtype) for a in (x, w / np.sqrt(k), b))
      tx, tw, tb = (torch.from_numpy(a).to(getattr(torch, dtype)) for a in (x, (w / np.sqrt(k)).T.copy(), b))
      sides = {'kernel': lambda: jax.block_until_ready(kernel(jx, jw, jb)),
               'xla': lambda: jax.block_until_ready(xla(jx, jw, jb))}
      with torch.inference_mode():
        sides['torch'] = lambda: F.linear(tx, tw, tb)
        times = {side: [] for side in sides}
        for _ in range(args.rounds):
          for side, fn in sides.items():
            times[side] += machine.timed(fn, args.runs, warmup=1)['times_s']
      out[dtype][name] = {'shape_mkn': [m, k, n], **{
          side: dict(median_ms=round(1e3 * float(np.median(t)), 3), min_ms=round(1e3 * min(t), 3),
                     gflops=round(2 * m * k * n / float(np.median(t)) / 1e9, 1)) for side, t in times.items()}}
  print(json.dumps({'bench': 'linear', 'runs': args.runs, 'rounds': args.rounds, 'results': out,
                    'machine': machine.describe()}, indent=1))


if __name__ == '__main__':
  main()
