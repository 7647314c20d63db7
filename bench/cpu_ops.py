"""Where the encoder's bf16 time goes on CPU: single ops of one aggregator block, JAX against torch, one core each.

The block of bench/encoder.py's 'bench' config (3486 tokens in global attention, width 384, 6 heads,
MLP 1536) split into its costly ops, each timed alone on one pinned core (torch with 1 thread; XLA:CPU's
thunks run on that core too), bf16 as the two precision paths run them:
- ``fc1``: [3486, 384] x [384, 1536], bf16 operands, float32 accumulation, bf16 result (JAX: dot_general with
  preferred_element_type float32, then a cast; torch: F.linear on bf16 tensors, oneDNN);
- ``gelu``: exact (erf) GELU of the bf16 fc1 output, computed in float32, rounded to bf16 (JAX: the policy's
  models/linear.gelu on the float32 upcast, then a cast; torch: F.gelu on bf16, which computes in float32 inside);
- ``attention``: the bench config's global attention, q, k, v bf16 [1, 3486, 6, 64] (JAX: models/vggt/
  attention.py 'chunked'; torch: F.scaled_dot_product_attention).
Where the CPU kernels run (ops/cpu_kernels.py, AMX), also ``fc1_kernel`` and ``attention_kernel``: the same ops
through them (what the CPU dispatch picks there), against the same torch ops.
Each side runs in its own subprocess pinned to the same core. Prints one JSON object: per op the median of
``--runs`` timed calls after 2 warm-ups, in ms, and torch / JAX time (> 1: JAX faster).

  python bench/cpu_ops.py [--runs 9] [--core 1]
"""

import argparse
import json
import os
import pathlib
import subprocess
import sys

import machine  # bench/machine.py

REPO = pathlib.Path(__file__).resolve().parents[1]
TOKENS, WIDTH, HIDDEN, HEADS = 3486, 384, 1536, 6


def _median_ms(fn, runs: int) -> float:
  return round(1e3 * machine.timed(fn, runs, warmup=2)['median_s'], 3)


def _inputs():
  import numpy as np
  r = np.random.default_rng(0)
  return dict(x=r.normal(size=(TOKENS, WIDTH)).astype(np.float32),
              w=(0.05 * r.normal(size=(WIDTH, HIDDEN))).astype(np.float32),
              h=r.normal(size=(TOKENS, HIDDEN)).astype(np.float32),
              qkv=r.normal(size=(3, 1, TOKENS, HEADS, WIDTH // HEADS)).astype(np.float32))


def jax_ops(runs: int) -> dict:
  os.environ.setdefault('JAX_PLATFORMS', 'cpu')
  import jax
  import jax.numpy as jnp

  from vggt_occ_jax.models import linear
  from vggt_occ_jax.models.vggt import attention as attention_lib
  from vggt_occ_jax.ops import cpu_kernels

  a = {k: jnp.asarray(v, jnp.bfloat16) for k, v in _inputs().items()}
  fc1 = jax.jit(lambda x, w: jax.lax.dot_general(x, w, (((1,), (0,)), ((), ())),
                                                  preferred_element_type=jnp.float32).astype(jnp.bfloat16))
  gelu = jax.jit(lambda h: linear.gelu(h.astype(jnp.float32)).astype(jnp.bfloat16))
  attn = jax.jit(lambda q, k, v: attention_lib.attention(q, k, v, impl='chunked'))
  q, k, v = a['qkv']
  out = dict(fc1=_median_ms(lambda: jax.block_until_ready(fc1(a['x'], a['w'])), runs),
             gelu=_median_ms(lambda: jax.block_until_ready(gelu(a['h'])), runs),
             attention=_median_ms(lambda: jax.block_until_ready(attn(q, k, v)), runs))
  if cpu_kernels.available():  # the kernels the CPU dispatch picks on AMX machines (ops/cpu_kernels.py)
    zero = jnp.zeros((HIDDEN,), jnp.bfloat16)
    fc1_kernel, attn_kernel = jax.jit(cpu_kernels.linear), jax.jit(attention_lib.attention_cpu)
    out['fc1_kernel'] = _median_ms(lambda: jax.block_until_ready(fc1_kernel(a['x'], a['w'], zero)), runs)
    out['attention_kernel'] = _median_ms(lambda: jax.block_until_ready(attn_kernel(q, k, v)), runs)
  return out


def torch_ops(runs: int) -> dict:
  import torch
  import torch.nn.functional as F

  torch.set_num_threads(1)
  t = {k: torch.from_numpy(v).bfloat16() for k, v in _inputs().items()}
  w = t['w'].T.contiguous()
  q, k, v = (x.permute(0, 2, 1, 3).contiguous() for x in t['qkv'])  # [B, heads, N, hd]
  with torch.inference_mode():
    return dict(fc1=_median_ms(lambda: F.linear(t['x'], w), runs), gelu=_median_ms(lambda: F.gelu(t['h']), runs),
                attention=_median_ms(lambda: F.scaled_dot_product_attention(q, k, v), runs))


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument('--runs', type=int, default=9)
  ap.add_argument('--core', type=int, default=1, help='the CPU core both sides are pinned to')
  ap.add_argument('--worker', choices=('jax', 'torch'), help=argparse.SUPPRESS)
  args = ap.parse_args()
  if args.worker:
    sys.path.insert(0, str(REPO))
    os.sched_setaffinity(0, {args.core})
    print(json.dumps((jax_ops if args.worker == 'jax' else torch_ops)(args.runs)))
    return
  load_before = os.getloadavg()
  sides = {}
  for side in ('jax', 'torch'):
    cmd = [sys.executable, __file__, '--runs', str(args.runs), '--core', str(args.core), '--worker', side]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=REPO)
    sides[side] = json.loads(out.stdout.strip().splitlines()[-1])
  print(json.dumps({
    'bench': 'cpu_ops', 'shapes': dict(tokens=TOKENS, width=WIDTH, hidden=HIDDEN, heads=HEADS), 'runs': args.runs,
    'ms': sides,
    'torch_over_jax_time': {op: sides['torch'][op.removesuffix('_kernel')] / ms for op, ms in sides['jax'].items()},
    'loadavg_before': load_before, 'loadavg_after': os.getloadavg(), 'machine': machine.describe(),
  }, indent=1))


if __name__ == '__main__':
  main()
