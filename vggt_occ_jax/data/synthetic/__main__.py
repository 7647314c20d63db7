"""python -m vggt_occ_jax.data.synthetic --config CONFIG [--root DIR] [--workers N]: writes a config's dataset."""

import argparse
import sys

import configs
from vggt_occ_jax import cli, config
from vggt_occ_jax.data.synthetic.dataset import generate_dataset


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description='Write the synthetic SurroundOcc-layout dataset of a config.')
  parser.add_argument('--config', default=configs.DEFAULT, help='a config file with get_config()')
  parser.add_argument('--root', default=None, help="output folder (default: the config's data.root)")
  parser.add_argument('--workers', type=int, default=None)
  cli.add_verbosity(parser)
  args = parser.parse_args(argv)

  def generate():
    data_cfg = config.parse(config.load_file(args.config)).data
    paths = generate_dataset(data_cfg, args.root or data_cfg.root, workers=args.workers)
    print({k: str(v) for k, v in paths.items()})

  return cli.run(generate, prog='vggt_occ_jax.data.synthetic', verbose=args.verbosity >= 1)


if __name__ == '__main__':
  sys.exit(main())
