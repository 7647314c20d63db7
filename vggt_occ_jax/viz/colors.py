"""Class colours of a label space (`config.LabelSpaceConfig.colors`, 'RRGGBB' per label) as RGB arrays."""

import numpy as np

IGNORE_COLOR = np.array([90, 90, 90], np.uint8)  # a column holding only ignored voxels


def class_colors(label_space) -> np.ndarray:
  """uint8 [C,3] RGB of every label of `label_space`, label order."""
  return np.array([[int(h[i:i + 2], 16) for i in (0, 2, 4)] for h in label_space.colors], np.uint8)
