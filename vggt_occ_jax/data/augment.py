"""Training augmentation (paper: random flip, rotation +-5.4 deg, resize 0-5 %), geometrically consistent.

Two kinds, so that images, cameras and labels always describe the same scene:
* 3D (BEV) augmentation, `bev_matrix` + `apply_bev`: a flip of x and/or y and a rotation about z, both about the
  grid centre, move the *world*: labels are resampled to the new grid and every camera gets
  lidar2cam' = lidar2cam @ inv(A). The images are untouched (the same pixels, seen from the moved cameras);
  a flip makes lidar2cam a reflection (det -1), which every projection handles like any other matrix.
* Image-space augmentation, `zoom_camera`: each image is zoomed by s in [1, 1 + resize_max] and cropped back to
  its size at a random offset o; K' = [[s,0,-ox],[0,s,-oy],[0,0,1]] @ K (continuous pixel coordinates, pixel
  centres at +0.5, as cv2 and grid_sample(align_corners=False)). Labels and lidar2cam are untouched.
"""

import cv2
import numpy as np

MASK_KEYS = ('mask_camera', 'mask_lidar')  # Occ3D's visibility masks, resampled with the labels (0 where unknown)


def bev_matrix(pc_range, flip_x=False, flip_y=False, angle=0.0) -> np.ndarray:
  """[4,4] A with p' = A p: flip(s) then rotation by `angle` (rad, counter-clockwise) about the grid centre."""
  c = np.array([(pc_range[0] + pc_range[3]) / 2, (pc_range[1] + pc_range[4]) / 2, 0.0])
  ca, sa = np.cos(angle), np.sin(angle)
  m = np.diag([-1.0 if flip_x else 1.0, -1.0 if flip_y else 1.0, 1.0])
  m = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]]) @ m
  out = np.eye(4)
  out[:3, :3] = m
  out[:3, 3] = c - m @ c
  return out


def transform_labels(occ, a, pc_range, fill: int = 255) -> np.ndarray:
  """Labels [X,Y,Z] of the world moved by `a` (from `bev_matrix`): nearest neighbour, `fill` where unknown."""
  x, y, z = occ.shape
  lo, hi = np.asarray(pc_range[:3], np.float64), np.asarray(pc_range[3:], np.float64)
  vs = (hi - lo) / occ.shape
  m = a[:2, :2]
  if np.allclose(np.abs(m), np.eye(2)):  # flips only: an exact index reversal
    return occ[::int(np.sign(m[0, 0])), ::int(np.sign(m[1, 1]))].copy()
  ii, jj = np.meshgrid(np.arange(x), np.arange(y), indexing='ij')
  centres = np.stack([lo[0] + (ii + 0.5) * vs[0], lo[1] + (jj + 0.5) * vs[1]], -1)  # [X,Y,2]
  inv = np.linalg.inv(a)
  src = centres @ inv[:2, :2].T + inv[:2, 3]
  si = np.floor((src[..., 0] - lo[0]) / vs[0]).astype(np.int64)
  sj = np.floor((src[..., 1] - lo[1]) / vs[1]).astype(np.int64)
  inside = (si >= 0) & (si < x) & (sj >= 0) & (sj < y)
  out = occ[np.clip(si, 0, x - 1), np.clip(sj, 0, y - 1)]
  out[~inside] = fill
  return out


def apply_bev(sample, a, pc_range, ignore: int = 255) -> dict:
  """The sample with its world moved by `a`: lidar2cam @ inv(a) for all S cameras, labels resampled (`ignore`
  where unknown), and so are the visibility masks (0 where unknown)."""
  out = dict(sample)
  out['lidar2cam'] = (sample['lidar2cam'].astype(np.float64) @ np.linalg.inv(a)).astype(np.float32)
  if 'occ' in sample:
    out['occ'] = transform_labels(sample['occ'], a, pc_range, ignore)
  for k in MASK_KEYS:
    if k in sample:
      out[k] = transform_labels(sample[k], a, pc_range, 0)
  return out


def zoom_camera(image, k, scale, offset):
  """Image [H,W,3] zoomed by `scale` about the origin then shifted by -offset (ox, oy) px; K to match."""
  h, w = image.shape[:2]
  ox, oy = offset
  # cv2 maps integer pixel indices; with centres at +0.5: x_dst = s x_src + 0.5 s - 0.5 - ox.
  m = np.array([[scale, 0, 0.5 * scale - 0.5 - ox], [0, scale, 0.5 * scale - 0.5 - oy]])
  out = cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
  return out, np.array([[scale, 0, -ox], [0, scale, -oy], [0, 0, 1]]) @ k


def random_augment(sample, rng: np.random.Generator, aug_cfg, pc_range, ignore: int = 255) -> dict:
  """Draws and applies the paper's augmentation. `aug_cfg`: flip (bool), rotate_deg, resize_max; `ignore`: the
  label of voxels the rotation brings in from outside the grid.

  The draws happen in a fixed order, so a given rng state always gives the same augmentation.
  """
  flips = rng.random(2) < 0.5 if aug_cfg.flip else (False, False)
  angle = np.deg2rad(rng.uniform(-aug_cfg.rotate_deg, aug_cfg.rotate_deg))
  s = len(sample['images'])
  scales = 1.0 + rng.uniform(0.0, aug_cfg.resize_max, s)
  fractions = rng.random((s, 2))
  out = apply_bev(sample, bev_matrix(pc_range, flips[0], flips[1], angle), pc_range, ignore)
  h, w = sample['images'].shape[1:3]
  images, ks = [], []
  for img, k, sc, fr in zip(sample['images'], sample['intrinsics'], scales, fractions):
    img, k = zoom_camera(img, k.astype(np.float64), sc, fr * (sc - 1.0) * np.array([w, h]))
    images.append(img)
    ks.append(k)
  out['images'] = np.stack(images)
  out['intrinsics'] = np.stack(ks).astype(np.float32)
  return out
