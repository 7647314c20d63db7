"""Occ3D-style visibility masks of a voxel grid by ray marching: a voxel is observed when some ray from the sensor
reaches it before it has hit an occupied voxel (the first occupied voxel on the ray is observed too).

Rays march from the sensor origin (inside the grid) in steps of a quarter of the smallest voxel side, through the
labels' grid (frame = the grid's, as `voxelize`'s): cameras cast one ray per pixel centre (`raycast.rays`), the
LiDAR a spherical fan from its origin. Voxels a ray crosses between two steps can be missed at grazing angles; a
quarter voxel keeps that to corners.
"""

import numpy as np

from vggt_occ_jax.data.synthetic.raycast import rays


def march(occupied, pc_range, origin, directions, segment: int = 16) -> np.ndarray:
  """bool [X,Y,Z] observed voxels of rays from `origin` [3] (inside the grid) along `directions` [N,3] (grid frame).

  occupied: bool [X,Y,Z]; a ray stops at (and includes) its first occupied voxel, or where it leaves the grid
  (a box: a ray from inside never comes back). Rays advance `segment` steps at a time and the finished ones
  are dropped, so the cost follows the rays' free length.
  """
  gs = np.asarray(occupied.shape)
  lo, hi = np.asarray(pc_range[:3], np.float64), np.asarray(pc_range[3:], np.float64)
  vs = (hi - lo) / gs
  origin = np.asarray(origin, np.float64)
  if np.any(origin < lo) or np.any(origin >= hi):
    raise ValueError(f'ray origin {origin.tolist()} is outside the grid {pc_range}')
  step = vs.min() / 4
  d = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
  seen = np.zeros(occupied.shape, bool)
  k = np.arange(segment)
  s0 = 0
  while len(d):
    pts = origin + d[:, None, :] * ((s0 + k) * step)[None, :, None]  # [R,segment,3]
    idx = np.floor((pts - lo) / vs).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < gs), -1)
    safe = np.where(inside[..., None], idx, 0)
    hit = inside & occupied[safe[..., 0], safe[..., 1], safe[..., 2]]
    stopped = hit.any(1)
    first = np.where(stopped, np.argmax(hit, 1), segment)  # the first occupied sample of the segment
    keep = inside & (k[None] <= first[:, None])
    seen[safe[keep][:, 0], safe[keep][:, 1], safe[keep][:, 2]] = True
    d = d[~(stopped | ~inside[:, -1])]
    s0 += segment
  return seen


def camera_mask(occupied, pc_range, ks, cam2grid, image_hw, stride: int = 1) -> np.ndarray:
  """uint8 [X,Y,Z]: 1 where a pixel ray of one of the cameras (K [N,3,3] for `image_hw`, cam2grid [N,4,4])
  observes the voxel; `stride` > 1 casts the rays of every stride-th pixel in each direction only."""
  seen = np.zeros(occupied.shape, bool)
  hw = (image_hw[0] // stride, image_hw[1] // stride)
  for k, c2g in zip(ks, cam2grid):
    o, d = rays(np.diag([1 / stride, 1 / stride, 1.0]) @ k, c2g, hw)
    seen |= march(occupied, pc_range, o, d)
  return seen.astype(np.uint8)


def lidar_mask(occupied, pc_range, origin, elevation_deg=(-30.67, 10.67), step_deg: float = 1.0) -> np.ndarray:
  """uint8 [X,Y,Z]: 1 where a ray of a 360 deg LiDAR at `origin` [3] (grid frame, level) observes the voxel;
  beams every `step_deg` in azimuth and over `elevation_deg` (default: the nuScenes HDL-32E's vertical range)."""
  el = np.deg2rad(np.arange(elevation_deg[0], elevation_deg[1] + 1e-9, step_deg))
  az = np.deg2rad(np.arange(0.0, 360.0, step_deg))
  el, az = np.meshgrid(el, az, indexing='ij')
  d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
  return march(occupied, pc_range, np.asarray(origin, np.float64), d).astype(np.uint8)
