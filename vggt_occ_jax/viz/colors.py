"""SurroundOcc class names and the paper's class colours (`\\definecolor` lines of vggt_occ_paper.tex)."""

import numpy as np

# Label k (1..16) is CLASS_NAMES[k - 1]; 0 is free.
CLASS_NAMES = ('barrier', 'bicycle', 'bus', 'car', 'construction_vehicle', 'motorcycle', 'pedestrian',
               'traffic_cone', 'trailer', 'truck', 'driveable_surface', 'other_flat', 'sidewalk', 'terrain',
               'manmade', 'vegetation')
_HEX = ('000000',  # free (not in the paper: black background)
        'FF8C00', 'FFB6C1', 'FFFF00', '0099FF', '00FFFF', 'B89400', 'FF0000', 'FFF0A0', '8B4513', '9932CC',
        'FF00FF', '808080', '330033', '90EE90', 'E6E6FA', '00A000')
CLASS_COLORS = np.array([[int(h[i:i + 2], 16) for i in (0, 2, 4)] for h in _HEX], np.uint8)  # [17,3] RGB
IGNORE_COLOR = np.array([90, 90, 90], np.uint8)  # a column holding only ignore (255) voxels
