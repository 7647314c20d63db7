"""CLI: python -m weights_convert.convert --checkpoint IN --output DIR [--config CONFIG.json] [--heads ...]

Converts an official VGGT checkpoint (.safetensors, .pt plain or {"model": ...}) into the orbax layout that
`vggt_occ_jax.models.vggt.params.load_aggregator` / `load_weights` read. Strict: one error lists every unmatched key.
"""

import argparse
import json
import sys

from vggt_occ_jax import cli
from vggt_occ_jax.models.vggt import params


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('--checkpoint', required=True, help='.safetensors or .pt with `aggregator.*` keys')
  ap.add_argument('--output', required=True, help='output directory')
  ap.add_argument('--config', default=None, help='AggregatorConfig / fixture config.json (default: from shapes)')
  ap.add_argument('--heads', nargs='*', default=[], choices=sorted(params.HEADS), help='DPT heads to convert too')
  ap.add_argument('--overwrite', action='store_true')
  cli.add_verbosity(ap)
  args = ap.parse_args(argv)

  def convert():
    out = params.convert_checkpoint(args.checkpoint, args.output, config=args.config, heads=args.heads,
                                    overwrite=args.overwrite)
    print(json.dumps({'output': str(out), 'components': ['aggregator', *args.heads]}))

  return cli.run(convert, prog='weights_convert.convert', verbose=args.verbosity >= 1)


if __name__ == '__main__':
  sys.exit(main())
