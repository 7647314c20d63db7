r"""The default: a tiny VGGT-Occ trained from scratch on synthetic scenes, on CPU, in minutes.

Same schema and recipe as the paper config (`surroundocc_nuscenes.py`) with small sizes:
112x196 images (8x14 patches), grids 8x8x2 / 16x16x4 / 32x32x8, a 64-dim encoder that is trained.

  python train.py                                   # this config
  python train.py --config configs/synthetic_tiny.py --config.train.steps=100
"""

import ml_collections

from configs import surroundocc_nuscenes


def get_config() -> ml_collections.ConfigDict:
  config = surroundocc_nuscenes.get_config()
  config.workdir = 'runs/synthetic_tiny'

  data = config.data
  data.kind = 'synthetic'
  data.root = 'data/synthetic_tiny'
  data.train_info = 'infos_train.pkl'  # a bare name lives in data.root
  data.val_info = 'infos_val.pkl'
  data.image_size = (112, 196)
  data.grid_size = (32, 32, 8)
  data.batch_size = 2  # at a fixed CPU budget, more updates of batch 2 learn faster than batch 4 (README)
  data.num_workers = 0
  data.skip_bad_samples = False
  data.synthetic.num_train = 256
  data.synthetic.num_val = 32
  data.synthetic.seed = 1

  model = config.model
  model.dtype = 'float32'
  enc = model.encoder
  agg = enc.aggregator
  agg.img_size = 196
  agg.embed_dim = 64
  agg.depth = 4
  agg.num_heads = 4
  agg.dino_embed_dim = 64
  agg.dino_depth = 2
  agg.dino_num_heads = 4
  enc.layers = (0, 1, 2, 3)
  enc.frozen = False
  model.neck.features = 32
  model.neck.out_channels = (16, 32, 64, 64)
  model.head.dims = (32, 64, 32)  # S1 wider than S2: each S1 voxel carries its 8 S2 children through PatchSplit
  model.head.pada.num_points = 2

  train = config.train
  train.steps = 600  # ~9 min on 2 CPU cores; the whole main job well under 15 (README)
  train.lr = 1e-3
  train.warmup_steps = 30
  train.end_lr = 1e-5
  train.accum_steps = 1
  train.ema_decay = 0.99
  train.ema_warmup = True
  train.log_every = 5
  train.eval_every = 600  # once, at the end (validation costs about as much as 15 train steps)
  train.ckpt_every = 100
  return config
