r"""VGGT-Occ on Occ3D-nuScenes: the paper's model and recipe (`surroundocc_nuscenes.py`) on the Occ3D grid.

Occ3D-nuScenes (CVPR2023-3D-Occupancy-Prediction@4781df9): labels in the ego frame over
[-40, -40, -1, 40, 40, 5.4] m, 0.4 m voxels, 200x200x16 (decoder grids 50x50x4 / 100x100x8 / 200x200x16, as the
paper's); 18 labels (0 others, 1..16 the nuScenes-lidarseg classes, 17 free); the loss on the camera-visible
voxels only (the usual recipe since BEVFormer-Occ), evaluated with the official camera-mask mIoU. The info files
are the challenge's (`tools/create_data.py occ`), the GT `gts/<scene>/<token>/labels.npz` relative to data.root.

  python train.py --config configs/occ3d_nuscenes.py \
    --config.model.encoder.checkpoint=weights/vggt_1b --config.model.neck.checkpoint=weights/vggt_1b \
    --config.data.root=data/occ3d-nus
"""

import ml_collections

from configs import label_spaces, surroundocc_nuscenes

# Occ3D-nuScenes trains on the same 28130 nuScenes keyframes as SurroundOcc.
TRAIN_SAMPLES = 28130


def get_config() -> ml_collections.ConfigDict:
  config = surroundocc_nuscenes.get_config()
  config.workdir = 'runs/occ3d_nuscenes'
  data = config.data
  data.kind = 'occ3d'
  data.root = 'data/occ3d-nus'
  data.train_info = 'data/occ3d-nus/occ_infos_temporal_train.pkl'
  data.val_info = 'data/occ3d-nus/occ_infos_temporal_val.pkl'
  data.pc_range = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
  data.grid_size = (200, 200, 16)
  data.label_space = label_spaces.occ3d()
  config.model.num_classes = data.label_space.get_ref('num_classes')
  config.train.loss_mask = 'camera'
  return config
