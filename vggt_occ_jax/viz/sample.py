"""One dataset sample as a PNG: the six camera images (as the loader gives them) and the BEV of its labels.

  python -m vggt_occ_jax.viz.sample --root data/synthetic_tiny --index 0 --out sample.png
  python -m vggt_occ_jax.viz.sample --config configs/synthetic_tiny.py --split val --index 3 --out x.png
  python -m vggt_occ_jax.viz.sample --config configs/surroundocc_nuscenes.py --root FIXTURES/nuscenes_demo \
      --split val --no-labels --augment --out demo.png
"""

import argparse
import dataclasses
import sys

import numpy as np

import configs
from vggt_occ_jax import cli, config
from vggt_occ_jax.data import augment, pipeline
from vggt_occ_jax.viz import report


def sample_picture(sample, label_space, width=900, camera_names=None) -> np.ndarray:
  """RGB uint8 picture of a loader sample dict (images [S,H,W,3], optional occ [X,Y,Z]), `width` px wide;
  camera_names as `report.camera_mosaic`'s."""
  rows = [report.camera_mosaic(sample['images'], width, camera_names)]
  if 'occ' in sample:
    rows += [report.bev_tile(sample['occ'], min(width // 2, 400), label_space), report.legend(width, label_space)]
  gap = np.full((report.PAD, width, 3), report.BACKGROUND, np.uint8)
  out = []
  for r in rows:
    r = r[:, :width]
    out += [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=report.BACKGROUND), gap]
  return np.concatenate(out[:-1], 0)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--config', default=configs.DEFAULT, help='sizes (image, grid) come from here')
  parser.add_argument('--root', default=None, help="data root (default: the config's data.root)")
  parser.add_argument('--split', default='train', choices=('train', 'val'))
  parser.add_argument('--index', type=int, default=0)
  parser.add_argument('--augment', action='store_true', help='show the training augmentation (seed 0)')
  parser.add_argument('--no-labels', action='store_true', help='images only (e.g. a root without GT)')
  parser.add_argument('--out', default='sample.png')
  cli.add_verbosity(parser)
  args = parser.parse_args(argv)

  def picture():
    cfg = config.parse(config.load_file(args.config)).data
    cfg = dataclasses.replace(cfg, root=args.root or cfg.root, with_labels=not args.no_labels)
    source = pipeline.make_source(cfg, args.split)
    sample = source.load(args.index)
    if args.augment:
      sample = augment.random_augment(sample, np.random.default_rng(0), cfg.augment, cfg.pc_range)
    report.write_png(args.out, sample_picture(sample, cfg.label_space, camera_names=report.mosaic_names(cfg)))
    print(f'{args.out}: sample {args.index} of {source!r}, cameras {list(cfg.cam_names)}')

  return cli.run(picture, prog='vggt_occ_jax.viz.sample', verbose=args.verbosity >= 1)


if __name__ == '__main__':
  sys.exit(main())
