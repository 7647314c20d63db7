"""Bird's-eye view of occupancy labels."""

import numpy as np

from vggt_occ_jax.viz import colors


def bev_image(labels) -> np.ndarray:
  """Labels [X,Y,Z] (0 free, 1..16, 255 ignore) -> RGB uint8 [Y,X,3]: the top-most class of each column.

  Row 0 is the largest y (+y forward points up), column 0 the smallest x (+x right). Columns with only ignore
  voxels get `colors.IGNORE_COLOR`, empty ones the free colour.
  """
  labels = np.asarray(labels)
  z = labels.shape[2]
  known = (labels > 0) & (labels <= 16)
  top = z - 1 - np.argmax(known[:, :, ::-1], axis=2)  # index of the highest known voxel
  cls = np.where(known.any(2), np.take_along_axis(labels, top[..., None], 2)[..., 0], 0)
  img = colors.CLASS_COLORS[cls]
  img[~known.any(2) & (labels == 255).any(2)] = colors.IGNORE_COLOR
  return np.ascontiguousarray(img.transpose(1, 0, 2)[::-1])
