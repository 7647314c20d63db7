r"""The Occ3D path without a download: synthetic scenes written in the Occ3D-nuScenes layout, the tiny model.

`synthetic_tiny.py`'s model and recipe on the Occ3D label space and range: labels in the ego frame over
[-40, -40, -1, 40, 40, 5.4] m on a 32x32x8 grid (2.5 x 2.5 x 0.8 m voxels; decoder grids 8x8x2 / 16x16x4 /
32x32x8), 0 others (absent from the synthetic scenes), 1..16 the classes, 17 free; mask_camera from ray marching
the six cameras, mask_lidar from a LiDAR fan; the loss on the camera-visible voxels, evaluated with the Occ3D
camera-mask mIoU against the per-voxel class prior.

  python train.py --config configs/synthetic_occ3d.py
"""

import ml_collections

from configs import label_spaces, synthetic_tiny


def get_config() -> ml_collections.ConfigDict:
  config = synthetic_tiny.get_config()
  config.workdir = 'runs/synthetic_occ3d'
  data = config.data
  data.root = 'data/synthetic_occ3d'
  data.train_info = 'occ_infos_temporal_train.pkl'
  data.val_info = 'occ_infos_temporal_val.pkl'
  data.pc_range = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
  data.grid_size = (32, 32, 8)
  data.label_space = label_spaces.occ3d()
  config.model.num_classes = data.label_space.get_ref('num_classes')
  config.train.loss_mask = 'camera'
  return config
