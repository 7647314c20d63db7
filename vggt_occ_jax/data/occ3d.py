"""Reader of the Occ3D-nuScenes layout (CVPR2023-3D-Occupancy-Prediction@4781df9): the challenge's info .pkl
(`occ_infos_temporal_{train,val}.pkl`, made by its tools/create_data.py), six camera images, and per sample
`gts/<scene>/<token>/labels.npz` with `semantics`, `mask_lidar`, `mask_camera` (uint8 [200,200,16]).

Images, calibration, frames and bad-input rules are SurroundOcc's (`surroundocc.SurroundOccSource`, which this
extends); what differs is the labels and their frame. A sample holds, besides images / intrinsics / index:
  lidar2cam   float32 [S,4,4]  Occ3D's label frame (the ego frame at the LiDAR timestamp: +x forward, +y left,
                               +z up) -> camera: SurroundOcc's LiDAR -> camera times ego -> LiDAR (lidar2ego^-1)
  occ         uint8   [X,Y,Z]  0 others, 1..16 the classes, 17 free (`semantics`)
  mask_camera uint8   [X,Y,Z]  1 where the voxel is observed in the current camera views
  mask_lidar  uint8   [X,Y,Z]  1 where it is observed by the accumulated LiDAR
A labels.npz that is missing, unreadable, lacks one of the three arrays, has another shape than data.grid_size,
a non-integer dtype, a label outside 0..C-1 or a mask value other than 0 / 1 raises `SampleError` naming the
sample and the file.
"""

import os
import zipfile

import numpy as np

from vggt_occ_jax.data import rig
from vggt_occ_jax.data.surroundocc import SurroundOccSource, resolve

ARRAYS = ('semantics', 'mask_camera', 'mask_lidar')


def check_labels(arrays: dict, grid_size, num_classes: int) -> dict:
  """The sample's label arrays of a labels.npz's {name: array}; ValueError (the reason) on a malformed one."""
  missing = [k for k in ARRAYS if k not in arrays]
  if missing:
    raise ValueError(f'no {", ".join(missing)} array (has {sorted(arrays)})')
  out = {}
  for name in ARRAYS:
    a = arrays[name]
    if a.shape != tuple(grid_size):
      raise ValueError(f'{name} has shape {a.shape}, the grid is {tuple(grid_size)}')
    if not (np.issubdtype(a.dtype, np.integer) or a.dtype == bool):
      raise ValueError(f'{name}: expected integer labels, got dtype {a.dtype}')
    a = a.astype(np.int64)
    if name == 'semantics':
      bad = (a < 0) | (a >= num_classes)
      if bad.any():
        raise ValueError(f'{bad.sum()} labels outside 0..{num_classes - 1}, e.g. {int(a[bad][0])}')
      out['occ'] = a.astype(np.uint8)
    else:
      bad = (a != 0) & (a != 1)
      if bad.any():
        raise ValueError(f'{name}: {bad.sum()} values that are not 0 / 1, e.g. {int(a[bad][0])}')
      out[name] = a.astype(np.uint8)
  return out


class Occ3DSource(SurroundOccSource):
  """grain RandomAccessDataSource over one Occ3D info .pkl (sample format: the module docstring).

  Arguments as `SurroundOccSource`; `occ_root`, if set, is the folder the infos' `occ_gt_path`
  (`gts/<scene>/<token>/labels.npz`) is relative to, instead of `root`.
  """

  def __repr__(self):
    return f'Occ3DSource({self.info_path!r}, {len(self)} samples)'

  def occ2lidar(self, info) -> np.ndarray:
    return np.linalg.inv(rig.pose(info['lidar2ego_rotation'], info['lidar2ego_translation']))

  def occ_path(self, info) -> str:
    if self.occ_root:
      return os.path.join(self.occ_root, info['occ_gt_path'])
    return resolve(self.root, info['occ_gt_path'])

  def read_labels(self, index, info, fail) -> dict:
    if 'occ_gt_path' not in info:
      fail(self.info_path, 'no occ_gt_path in the info (a test-split info, or not an Occ3D info file?)')
    path = self.occ_path(info)
    if not os.path.isfile(path):
      fail(path, 'missing occupancy file')
    try:
      with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, KeyError) as e:
      fail(path, f'cannot read labels.npz: {e}')
    try:
      return check_labels(arrays, self.grid_size, self.label_space.num_classes)
    except ValueError as e:
      fail(path, str(e))

