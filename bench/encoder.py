"""Aggregator forward on the reference's CPU benchmark config (vggt_reference.md section 10), fp32 and bf16.

Config: embed 384, depth 8, heads 6, dinov2_vits14_reg (12 DINO blocks), B=1, S=6, 252x448 (581 tokens per
frame, 3486 in global attention), random weights, all 8 layers returned (as the official forward). Official
PyTorch on these machines: 2.30 s median, 828 MB peak RSS (2 threads).

Each (precision, attention impl) runs in a fresh subprocess so its peak RSS is its own. Prints one JSON object:
per run the jitted forward's median / min / all wall times (2 warm-ups, --runs timed), the process CPU seconds
per forward (robust to other jobs on a shared machine), peak RSS (ru_maxrss), the RSS after import / building
the params / compiling (before the compiler's freed memory is trimmed), the peak by the end of compiling, XLA's
temp and output sizes; plus load average and the machine. glibc keeps freed XLA buffers in its heap, so the
peak RSS creeps up over the runs (forcing them back with MALLOC_MMAP_THRESHOLD_ makes every run 2.7x slower).

  python bench/encoder.py [--runs 5] [--dtypes float32,bfloat16] [--impls auto]
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import machine  # bench/machine.py

TORCH_BASELINE = {'median_s': 2.30, 'peak_rss_mb': 828.0, 'source': 'vggt_reference.md section 10'}


def _rss_mb() -> float:
  """Peak RSS so far (MB)."""
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _current_rss_mb() -> float:
  with open('/proc/self/statm') as f:
    return int(f.read().split()[1]) * os.sysconf('SC_PAGE_SIZE') / 2**20


def worker(dtype_name: str, impl: str, runs: int) -> dict:
  import jax
  import jax.numpy as jnp
  import numpy as np
  from flax import nnx

  from vggt_occ_jax.models.precision import Policy
  from vggt_occ_jax.models.vggt import attention
  from vggt_occ_jax.models.vggt.aggregator import Aggregator
  from vggt_occ_jax.models.vggt.config import AggregatorConfig

  cfg = AggregatorConfig(embed_dim=384, depth=8, num_heads=6, patch_embed='dinov2_vits14_reg')
  rss_import = _rss_mb()
  # Abstract build + NumPy random params: no init kernels to compile, no init-time temporaries in the RSS.
  policy = Policy.named(dtype_name)
  graphdef, abstract = nnx.split(nnx.eval_shape(lambda: Aggregator(cfg, policy=policy, rngs=nnx.Rngs(0))))
  rng = np.random.default_rng(4000)
  state = jax.tree.map(lambda a: jnp.asarray(0.02 * rng.standard_normal(a.shape, np.float32)), abstract)
  images = jax.random.uniform(jax.random.key(4002), (1, 6, 252, 448, 3), jnp.float32)
  ctypes.CDLL('libc.so.6').malloc_trim(0)  # hand the NumPy temporaries back, so RSS counts the params only

  @jax.jit
  def forward(state, images):
    with attention.implementation(impl):
      return nnx.merge(graphdef, state)(images)[0]

  jax.block_until_ready(images)
  rss_built = _current_rss_mb()
  t0 = time.perf_counter()
  compiled = forward.lower(state, images).compile()
  compile_s = time.perf_counter() - t0
  rss_compiled, peak_compiled = _current_rss_mb(), _rss_mb()
  ctypes.CDLL('libc.so.6').malloc_trim(0)  # and the compiler's (~135 MB that glibc would keep in its heap)
  mem = compiled.memory_analysis()
  for _ in range(2):
    jax.block_until_ready(compiled(state, images))
  times, cpu = [], []
  for _ in range(runs):
    c0, t0 = time.process_time(), time.perf_counter()
    jax.block_until_ready(compiled(state, images))
    times.append(time.perf_counter() - t0)
    cpu.append(time.process_time() - c0)
  return {
    'dtype': dtype_name, 'attention_impl': impl, 'median_s': statistics.median(times), 'min_s': min(times),
    'times_s': [round(t, 4) for t in times], 'cpu_s_per_forward': statistics.median(cpu),
    'compile_s': compile_s, 'peak_rss_mb': _rss_mb(), 'rss_after_import_mb': rss_import,
    'rss_after_build_mb': rss_built, 'rss_after_compile_mb': rss_compiled,
    'peak_rss_by_compile_mb': peak_compiled,
    'xla_temp_mb': mem.temp_size_in_bytes / 2**20, 'xla_output_mb': mem.output_size_in_bytes / 2**20,
    'params': int(sum(x.size for x in jax.tree.leaves(state))),
    'speedup_vs_torch': TORCH_BASELINE['median_s'] / statistics.median(times),
  }


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument('--runs', type=int, default=5)
  ap.add_argument('--dtypes', default='float32,bfloat16')
  ap.add_argument('--impls', default='auto', help='attention impls, comma separated (see attention.py)')
  ap.add_argument('--worker', nargs=2, metavar=('DTYPE', 'IMPL'), help=argparse.SUPPRESS)
  args = ap.parse_args()
  if args.worker:
    print(json.dumps(worker(*args.worker, args.runs)))
    return
  load_before = os.getloadavg()
  results = []
  for dtype in args.dtypes.split(','):
    for impl in args.impls.split(','):
      cmd = [sys.executable, __file__, '--runs', str(args.runs), '--worker', dtype, impl]
      proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
      if proc.returncode:
        results.append({'dtype': dtype, 'attention_impl': impl, 'error': proc.stderr[-2000:]})
      else:
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
  ok = [r for r in results if 'median_s' in r]
  print(json.dumps({
    'bench': 'encoder', 'config': 'embed 384, depth 8, heads 6, dinov2_vits14_reg, B=1 S=6 252x448',
    'results': results, 'best_median_s': min((r['median_s'] for r in ok), default=None),
    'torch_baseline': TORCH_BASELINE, 'loadavg_before': load_before, 'loadavg_after': os.getloadavg(),
    'machine': machine.describe(),
    'xla_flags': os.environ.get('XLA_FLAGS', ''),
  }, indent=1))


if __name__ == '__main__':
  main()
