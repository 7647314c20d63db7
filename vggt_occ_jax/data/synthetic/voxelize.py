"""Scene -> occupancy labels: the ground layer of every column, then primitives supersampled at half the voxel
size, written in WRITE_ORDER (small classes last)."""

import numpy as np

from vggt_occ_jax.data.synthetic.scene import WRITE_ORDER, Scene


def voxelize(scene: Scene, grid_size, pc_range, origin=(0.0, 0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
  """uint8 [X,Y,Z] labels (0 free, 1..16) of the scene in a level frame at world position `origin` [3], turned
  by `yaw` (rad) about z: grid point p is the world point Rz(yaw) p + origin (yaw 0: the LiDAR frame's axes)."""
  gs = np.asarray(grid_size)
  lo, hi = np.asarray(pc_range[:3], np.float64), np.asarray(pc_range[3:], np.float64)
  vs = (hi - lo) / gs
  origin = np.asarray(origin, np.float64)
  cw, sw = np.cos(yaw), np.sin(yaw)
  out = np.zeros(grid_size, np.uint8)
  ii, jj = np.meshgrid(np.arange(gs[0]), np.arange(gs[1]), indexing='ij')
  xy = np.stack([lo[0] + (ii + 0.5) * vs[0], lo[1] + (jj + 0.5) * vs[1]], -1).reshape(-1, 2)
  if yaw:
    xy = np.stack([cw * xy[:, 0] - sw * xy[:, 1], sw * xy[:, 0] + cw * xy[:, 1]], -1)
  xy = xy + origin[:2]
  kg = np.floor((scene.ground_z(xy) - origin[2] - lo[2]) / vs[2]).astype(np.int64)  # ground layer per column
  ok = (kg >= 0) & (kg < gs[2])
  out[ii.ravel()[ok], jj.ravel()[ok], kg[ok]] = scene.ground_class(xy[ok])
  rank = {c: i for i, c in enumerate(WRITE_ORDER)}
  for p in sorted(range(len(scene.label)), key=lambda p: rank[scene.label[p]]):
    c = scene.centre[p] - origin
    if yaw:
      c = np.array([cw * c[0] + sw * c[1], -sw * c[0] + cw * c[1], c[2]])
    h = scene.half[p]
    zlo, zhi = max(c[2] - h[2], lo[2]), min(c[2] + h[2], hi[2])
    r = np.hypot(h[0], h[1])
    if zlo >= zhi or np.any(np.abs(c[:2] - (lo[:2] + hi[:2]) / 2) > (hi[:2] - lo[:2]) / 2 + r):
      continue
    axes = []
    for a, (a0, a1) in enumerate(((-h[0], h[0]), (-h[1], h[1]), (zlo - c[2], zhi - c[2]))):
      n = max(2, int(np.ceil((a1 - a0) / (vs[a] / 2))) + 1)
      axes.append(np.linspace(a0, a1, n))
    pts = np.stack(np.meshgrid(*axes, indexing='ij'), -1).reshape(-1, 3)
    if scene.ellipsoid[p]:  # inside samples plus a surface shell (a Fibonacci sphere, same spacing)
      n = int(np.ceil(4 * np.pi * h.max() ** 2 / (vs.min() / 2) ** 2))
      i = np.arange(n) + 0.5
      zs, phi = 1 - 2 * i / n, np.pi * (1 + 5 ** 0.5) * i
      shell = np.stack([np.sqrt(1 - zs ** 2) * np.cos(phi), np.sqrt(1 - zs ** 2) * np.sin(phi), zs], -1) * h
      pts = np.concatenate([pts[np.sum((pts / h) ** 2, -1) <= 1.0], shell])
      pts = pts[(pts[:, 2] >= zlo - c[2]) & (pts[:, 2] <= zhi - c[2])]
    cy, sy = np.cos(scene.yaw[p] - yaw), np.sin(scene.yaw[p] - yaw)
    world = np.stack([cy * pts[:, 0] - sy * pts[:, 1], sy * pts[:, 0] + cy * pts[:, 1], pts[:, 2]], -1) + c
    idx = np.floor((world - lo) / vs).astype(np.int64)
    idx = idx[np.all((idx >= 0) & (idx < gs), axis=1)]
    out[idx[:, 0], idx[:, 1], idx[:, 2]] = scene.label[p]
  return out
