"""Bird's-eye view of occupancy labels."""

import numpy as np

from vggt_occ_jax.viz import colors


def bev_image(labels, label_space) -> np.ndarray:
  """Labels [X,Y,Z] of `label_space` -> RGB uint8 [Y,X,3]: the top-most class of each column.

  Row 0 is the largest y (SurroundOcc's +y forward points up), column 0 the smallest x. Columns with only
  ignored voxels get `colors.IGNORE_COLOR`, empty ones the free colour.
  """
  labels = np.asarray(labels)
  z = labels.shape[2]
  known = (labels != label_space.free) & (labels < label_space.num_classes)
  top = z - 1 - np.argmax(known[:, :, ::-1], axis=2)  # index of the highest known voxel
  cls = np.where(known.any(2), np.take_along_axis(labels, top[..., None], 2)[..., 0], label_space.free)
  img = colors.class_colors(label_space)[cls]
  img[~known.any(2) & (labels == label_space.ignore).any(2)] = colors.IGNORE_COLOR
  return np.ascontiguousarray(img.transpose(1, 0, 2)[::-1])
