"""Label-space presets for `config.data.label_space` (typed by vggt_occ_jax.config.LabelSpaceConfig).

  data.label_space = label_spaces.surroundocc()   # 0 free, 1..16 the nuScenes-lidarseg classes, 255 noise
  data.label_space = label_spaces.occ3d()         # 0 others, 1..16 the same classes, 17 free

Colours: the paper's class colours (the `\\definecolor` lines of vggt_occ_paper.tex) for the 16 shared classes;
free is black (the BEV background), Occ3D's `others` silver (not in the paper).
"""

import ml_collections

# nuScenes-lidarseg classes 1..16, in SurroundOcc's and Occ3D's label order.
CLASSES = ('barrier', 'bicycle', 'bus', 'car', 'construction_vehicle', 'motorcycle', 'pedestrian', 'traffic_cone',
           'trailer', 'truck', 'driveable_surface', 'other_flat', 'sidewalk', 'terrain', 'manmade', 'vegetation')
COLORS = ('FF8C00', 'FFB6C1', 'FFFF00', '0099FF', '00FFFF', 'B89400', 'FF0000', 'FFF0A0', '8B4513', '9932CC',
          'FF00FF', '808080', '330033', '90EE90', 'E6E6FA', '00A000')
FREE_COLOR = '000000'
OTHERS_COLOR = 'C0C0C0'


def _space(name, class_names, colors, free, ignore=255) -> ml_collections.ConfigDict:
  space = ml_collections.ConfigDict()
  space.name = name
  space.num_classes = len(class_names)
  space.class_names = tuple(class_names)
  space.colors = tuple(colors)
  space.free = free
  space.ignore = ignore
  return space


def surroundocc() -> ml_collections.ConfigDict:
  """SurroundOcc-nuScenes (SurroundOcc@419bf5b): 17 labels, 0 free, 255 noise (ignored)."""
  return _space('surroundocc', ('free', *CLASSES), (FREE_COLOR, *COLORS), free=0)


def occ3d() -> ml_collections.ConfigDict:
  """Occ3D-nuScenes (CVPR2023-3D-Occupancy-Prediction@4781df9): 18 labels, 0 others, 17 free; 255 is what a
  masked-out (or augmentation-unknown) voxel becomes, Occ3D's GT has no ignore label of its own."""
  return _space('occ3d', ('others', *CLASSES, 'free'), (OTHERS_COLOR, *COLORS, FREE_COLOR), free=17)
