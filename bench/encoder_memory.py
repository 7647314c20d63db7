"""XLA memory analysis of the VGGT-1B aggregator forward, compiled for CPU and never run.

Abstract params (nnx.eval_shape: no 3.6 GB allocation), jax.jit(...).lower(abstract inputs).compile(), then
`compiled.memory_analysis()`. Default: bf16 compute, float32 params, B=1, 378x672, S in (6, 12) (T = 1, 2),
returning the DPT layers (4, 11, 17, 23). Prints one JSON object (sizes in MiB).

  python bench/encoder_memory.py [--frames 6 12] [--layers 4 11 17 23] [--dtype bfloat16] [--param-dtype float32]
"""

import argparse
import json
import resource
import time

import jax
import jax.numpy as jnp
import machine  # bench/machine.py
from flax import nnx

from vggt_occ_jax.models.precision import Policy
from vggt_occ_jax.models.vggt.aggregator import Aggregator, AggregatorConfig

MIB = 2**20


def analyse(cfg, *, frames, hw, layers, dtype, param_dtype, remat):
  policy = Policy(dtype, param_dtype)
  graphdef, state = nnx.split(nnx.eval_shape(lambda: Aggregator(cfg, policy=policy, remat=remat, rngs=nnx.Rngs(0))))

  def forward(state, images):
    return nnx.merge(graphdef, state)(images, layers)[0]

  images = jax.ShapeDtypeStruct((1, frames, *hw, 3), jnp.float32)
  t0 = time.perf_counter()
  compiled = jax.jit(forward).lower(state, images).compile()
  ma = compiled.memory_analysis()
  mib = lambda v: round(v / MIB, 1)
  peak = ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes - ma.alias_size_in_bytes
  return dict(frames=frames, tokens_global=frames * (1 + cfg.num_register_tokens + (hw[0] // 14) * (hw[1] // 14)),
              argument_mib=mib(ma.argument_size_in_bytes), output_mib=mib(ma.output_size_in_bytes),
              temp_mib=mib(ma.temp_size_in_bytes), alias_mib=mib(ma.alias_size_in_bytes),
              generated_code_mib=mib(ma.generated_code_size_in_bytes), peak_estimate_mib=mib(peak),
              compile_s=round(time.perf_counter() - t0, 1))


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument('--frames', type=int, nargs='+', default=[6, 12])
  ap.add_argument('--hw', type=int, nargs=2, default=[378, 672])
  ap.add_argument('--layers', type=int, nargs='+', default=[4, 11, 17, 23])
  ap.add_argument('--dtype', default='bfloat16')
  ap.add_argument('--param-dtype', default='float32')
  ap.add_argument('--remat', action='store_true')
  args = ap.parse_args()
  cfg = AggregatorConfig.vggt_1b()
  runs = [analyse(cfg, frames=s, hw=tuple(args.hw), layers=tuple(args.layers), dtype=jnp.dtype(args.dtype),
                  param_dtype=jnp.dtype(args.param_dtype), remat=args.remat) for s in args.frames]
  print(json.dumps(dict(
    bench='encoder_memory', model='VGGT-1B aggregator', compiled_for=jax.devices()[0].platform, executed=False,
    image_hw=args.hw, layers=args.layers, dtype=args.dtype, param_dtype=args.param_dtype, remat=args.remat,
    attention="attention.attention(impl='auto') as compiled for this backend", runs=runs,
    machine=machine.describe(),
    peak_rss_mib=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1))))


if __name__ == '__main__':
  main()
