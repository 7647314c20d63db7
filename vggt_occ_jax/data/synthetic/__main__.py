"""python -m vggt_occ_jax.data.synthetic --config CONFIG [--root DIR] [--workers N]: writes a config's dataset."""

import argparse

from vggt_occ_jax.data.synthetic.dataset import generate_dataset


def main(argv=None):
  parser = argparse.ArgumentParser(description='Write the synthetic SurroundOcc-layout dataset of a config.')
  import configs  # pylint: disable=import-outside-toplevel
  parser.add_argument('--config', default=configs.DEFAULT)
  parser.add_argument('--root', default=None, help='output folder (default: the config\'s data.root)')
  parser.add_argument('--workers', type=int, default=None)
  args = parser.parse_args(argv)
  import importlib.util  # pylint: disable=g-import-not-at-top
  spec = importlib.util.spec_from_file_location('config', args.config)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  data_cfg = mod.get_config().data
  paths = generate_dataset(data_cfg, args.root or data_cfg.root, workers=args.workers)
  print({k: str(v) for k, v in paths.items()})


if __name__ == '__main__':
  main()
