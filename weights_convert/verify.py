"""CLI: python -m weights_convert.verify --checkpoint W --config CONFIG.json --inputs INPUTS.npz
       --reference OUTPUTS.npz [--atol A] [--dtype float32|bfloat16]

Runs the Flax aggregator on `images` [B,S,3,H,W] (torch layout, as the fixtures) and compares every
`layer_XX` of the reference. Prints max abs / relative (to max |ref|) error per layer, then
`max_abs_err=<value>`; exits 0 only when that is <= atol and patch_start_idx matches, 1 when not, and 2 on
unreadable input (one line on stderr naming the file).
"""

import argparse
import os
import sys
import zipfile

import jax.numpy as jnp
import numpy as np
from flax import nnx

from vggt_occ_jax import cli
from vggt_occ_jax.errors import BadFileError
from vggt_occ_jax.models.precision import Policy
from vggt_occ_jax.models.vggt import params


def _npz(path: str, what: str):
  """An .npz file, or a BadFileError naming it."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{path}: no such {what} file')
  try:
    return np.load(path)
  except (OSError, ValueError, zipfile.BadZipFile) as e:
    raise BadFileError(f'{path}: not a readable .npz {what} file ({e})') from e


def verify(args) -> int:
  model = params.load_aggregator(args.checkpoint, args.config, policy=Policy.named(args.dtype))
  inputs, ref = _npz(args.inputs, 'inputs'), _npz(args.reference, 'reference')
  if 'images' not in inputs.files:
    raise BadFileError(f"{args.inputs}: no 'images' array (has {inputs.files})")
  images = inputs['images'].transpose(0, 1, 3, 4, 2)  # [B,S,3,H,W] -> [B,S,H,W,3]
  names = sorted(k for k in ref.files if k.startswith('layer_'))
  if not names:
    raise BadFileError(f'{args.reference}: no layer_XX arrays (has {ref.files})')
  layers = [int(n.split('_')[1]) for n in names]
  outs, patch_start_idx = nnx.jit(lambda m, x: m(x, layers))(model, jnp.asarray(images, jnp.float32))
  worst = 0.0
  for name, out in zip(names, outs):
    diff = np.abs(np.asarray(out, np.float32) - ref[name])
    scale = max(float(np.abs(ref[name]).max()), 1e-12)
    worst = max(worst, float(diff.max()))
    print(f'{name} shape={tuple(out.shape)} max_abs={diff.max():.3e} max_rel={diff.max() / scale:.3e}')
  ok = worst <= args.atol
  if 'patch_start_idx' in ref.files and int(ref['patch_start_idx']) != patch_start_idx:
    print(f"patch_start_idx {patch_start_idx} != reference {int(ref['patch_start_idx'])}")
    ok = False
  print(f'max_abs_err={worst:.6e}')
  return 0 if ok else 1


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('--checkpoint', required=True, help='converted DIR, .safetensors or .pt')
  ap.add_argument('--config', default=None, help="config.json (default: the DIR's, or from shapes)")
  ap.add_argument('--inputs', required=True)
  ap.add_argument('--reference', required=True)
  ap.add_argument('--atol', type=float, default=2e-5, help='default 2e-5: float32 port vs float32 torch')
  ap.add_argument('--dtype', default='float32', choices=['float32', 'bfloat16'])
  cli.add_verbosity(ap)
  args = ap.parse_args(argv)
  return cli.run(lambda: verify(args), prog='weights_convert.verify', verbose=args.verbosity >= 1)


if __name__ == '__main__':
  sys.exit(main())
