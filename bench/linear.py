"""The bf16 Linear layers of the encoder: the AMX CPU kernel, XLA's dot and torch's F.linear (autocast), same run.

Shapes: the bench config's qkv / fc1 / fc2 / proj ([3486, 384] tokens x width 384, MLP 1536) and VGGT-1B's fc1 /
fc2 at 6 x 378x672 ([7806, 1024], MLP 4096). bf16 operands, float32 accumulation, the bias added in float32,
a bf16 result: ``ops/cpu_kernels.linear_bf16``, ``models/linear._xla_dense`` (XLA's dot, YNNPACK on XLA:CPU) and
torch's ``F.linear`` on bf16 tensors (oneDNN; 2 threads). The three run interleaved, ``--rounds`` rounds of
``--runs`` calls each, so load changes hit all of them. Prints one JSON object: per shape and side the median and
min ms; the kernel needs a CPU with AMX-BF16 (bench/machine.py reports amx_bf16).

  python bench/linear.py [--runs 10] [--rounds 3]
"""

import argparse
import json
import os

import machine  # bench/machine.py

SHAPES = {'qkv': (3486, 384, 1152), 'fc1': (3486, 384, 1536), 'fc2': (3486, 1536, 384), 'proj': (3486, 384, 384),
          'vggt_1b_fc1': (7806, 1024, 4096), 'vggt_1b_fc2': (7806, 4096, 1024)}


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument('--runs', type=int, default=10)
  ap.add_argument('--rounds', type=int, default=3)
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
  kernel, xla = jax.jit(cpu_kernels.linear_bf16), jax.jit(linear._xla_dense)
  rng = np.random.default_rng(0)
  out = {}
  for name, (m, k, n) in SHAPES.items():
    x, w, b = (rng.standard_normal(s).astype(np.float32) for s in ((m, k), (k, n), (n,)))
    jx, jw, jb = (jnp.asarray(a, jnp.bfloat16) for a in (x, w / np.sqrt(k), b))
    tx, tw, tb = (torch.from_numpy(a).bfloat16() for a in (x, (w / np.sqrt(k)).T.copy(), b))
    sides = {'kernel': lambda: jax.block_until_ready(kernel(jx, jw, jb)),
             'xla': lambda: jax.block_until_ready(xla(jx, jw, jb))}
    with torch.inference_mode():
      sides['torch'] = lambda: F.linear(tx, tw, tb)
      times = {side: [] for side in sides}
      for _ in range(args.rounds):
        for side, fn in sides.items():
          times[side] += machine.timed(fn, args.runs, warmup=1)['times_s']
    out[name] = {'shape_mkn': [m, k, n], **{side: dict(median_ms=round(1e3 * float(np.median(t)), 3),
                                                      min_ms=round(1e3 * min(t), 3)) for side, t in times.items()}}
  print(json.dumps({'bench': 'linear', 'runs': args.runs, 'rounds': args.rounds, 'results': out,
                    'machine': machine.describe()}, indent=1))


if __name__ == '__main__':
  main()
