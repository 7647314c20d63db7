"""Z-buffered ray casting of a scene's boxes, ellipsoids and sloped ground plane through a pinhole or an OpenCV
fisheye camera. Through a pinhole each primitive only tests the pixels inside its projected bounding box; through
a fisheye (where straight edges bend) the rays that pass within its bounding sphere."""

import numpy as np

from vggt_occ_jax.data import rig


def fisheye_unproject(xd, yd, dist, max_theta):
  """Distorted normalised coordinates [N] -> ideal (a, b) = (x/z, y/z) [N] and in_lens [N] (theta < max_theta).

  Inverts theta_d = theta (1 + k1 theta^2 + ... + k4 theta^8) by Newton's method (theta_d increasing on
  [0, max_theta], as `rig.FISHEYE_DISTORTION`); (a, b) = tan(theta) / theta_d (xd, yd). Outside the lens (a, b) = 0.
  """
  theta_d = np.hypot(xd, yd)
  in_lens = theta_d < rig.fisheye_theta_d(max_theta, dist)
  theta = np.where(in_lens, theta_d, 0.0)
  k1, k2, k3, k4 = dist
  for _ in range(20):
    t2 = theta * theta
    slope = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
    theta = theta - (rig.fisheye_theta_d(theta, dist) - np.where(in_lens, theta_d, 0.0)) / slope
  scale = np.where(in_lens & (theta_d > 1e-12), np.tan(theta) / np.maximum(theta_d, 1e-12), 1.0)
  scale = np.where(in_lens, scale, 0.0)
  return scale * xd, scale * yd, in_lens


def rays(k, cam2world, hw):
  """Pinhole rays: origin [3] and directions [H*W,3] (world) with unit z in the camera (the hit t is the depth)
  through the pixel centres."""
  h, w = hw
  v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing='ij')
  pix = np.stack([u.ravel(), v.ravel(), np.ones(h * w)], -1)
  d_cam = pix @ np.linalg.inv(k).T
  return cam2world[:3, 3], d_cam @ cam2world[:3, :3].T


def fisheye_rays(k, dist, cam2world, hw):
  """Fisheye rays (k1..k4 = dist): origin [3], directions [H*W,3] (world, unit z in the camera) through the pixel
  centres, and in_lens [H*W] (theta < rig.FISHEYE_MAX_THETA_DEG; the other directions are the optical axis)."""
  o, d = rays(k, np.eye(4), hw)
  a, b, in_lens = fisheye_unproject(d[:, 0], d[:, 1], dist, np.deg2rad(rig.FISHEYE_MAX_THETA_DEG))
  d_cam = np.stack([a, b, np.ones_like(a)], -1)
  return cam2world[:3, 3], d_cam @ cam2world[:3, :3].T, in_lens


def _to_local(scene, p, x):
  """World points x [N,3] into primitive p's frame (unrotated)."""
  cy, sy = np.cos(scene.yaw[p]), np.sin(scene.yaw[p])
  d = x - scene.centre[p]
  return np.stack([cy * d[..., 0] + sy * d[..., 1], -sy * d[..., 0] + cy * d[..., 1], d[..., 2]], -1)


def _intersect(scene, p, o, d):
  """Ray hits of primitive p: depth t [N] (inf for misses) and world normal [N,3]."""
  ol, dl = _to_local(scene, p, o[None])[0], _to_local(scene, p, d + scene.centre[p])
  h = scene.half[p]
  with np.errstate(divide='ignore', invalid='ignore'):
    if scene.ellipsoid[p]:
      os_, ds = ol / h, dl / h
      a, bb, cc = np.sum(ds * ds, -1), 2 * ds @ os_, os_ @ os_ - 1
      disc = bb * bb - 4 * a * cc
      t = (-bb - np.sqrt(np.maximum(disc, 0))) / (2 * a)
      t = np.where((disc >= 0) & (t > 0.05), t, np.inf)
      nl = (ol + np.where(np.isfinite(t), t, 0)[:, None] * dl) / h ** 2
    else:
      inv = 1.0 / dl
      t1, t2 = (-h - ol) * inv, (h - ol) * inv
      tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
      tn = np.where(np.isnan(tn), -np.inf, tn)
      tf = np.where(np.isnan(tf), np.inf, tf)
      near, far = tn.max(-1), tf.min(-1)
      t = np.where((far >= near) & (near > 0.05), near, np.inf)
      axis = tn.argmax(-1)
      nl = np.zeros_like(dl)
      nl[np.arange(len(dl)), axis] = -np.sign(dl[np.arange(len(dl)), axis])
  cy, sy = np.cos(scene.yaw[p]), np.sin(scene.yaw[p])
  nw = np.stack([cy * nl[:, 0] - sy * nl[:, 1], sy * nl[:, 0] + cy * nl[:, 1], nl[:, 2]], -1)
  return t, nw / np.maximum(np.linalg.norm(nw, axis=-1, keepdims=True), 1e-9)


_CORNERS = np.array(np.meshgrid((-1, 1), (-1, 1), (-1, 1), indexing='ij')).reshape(3, -1).T  # [8,3]
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if np.sum(_CORNERS[a] != _CORNERS[b]) == 1])


def _pixel_boxes(scene, k, world2cam, hw, near=0.05):
  """Pixel rectangles [P,4] (y0, y1, x0, x1) covering each primitive's part in front of the camera (empty if none).

  The bounds come from the corners in front of the near plane plus the points where box edges cross it.
  """
  h, w = hw
  loc = _CORNERS[None] * scene.half[:, None]  # [P,8,3]
  cy, sy = np.cos(scene.yaw)[:, None], np.sin(scene.yaw)[:, None]
  world = np.stack([cy * loc[..., 0] - sy * loc[..., 1], sy * loc[..., 0] + cy * loc[..., 1], loc[..., 2]], -1)
  cam = (world + scene.centre[:, None]) @ world2cam[:3, :3].T + world2cam[:3, 3]
  a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]  # [P,12,3]
  with np.errstate(divide='ignore', invalid='ignore'):
    f = (near - a[..., 2:]) / (b[..., 2:] - a[..., 2:])
  crossing = ((a[..., 2] - near) * (b[..., 2] - near) < 0)
  pts = np.concatenate([cam, np.where(crossing[..., None], a + f * (b - a), np.nan)], 1)  # [P,20,3]
  pts[pts[..., 2] < near - 1e-6] = np.nan
  with np.errstate(divide='ignore', invalid='ignore'):
    uv = (pts @ k.T)[..., :2] / pts[..., 2:]
  lo = np.nan_to_num(np.floor(np.nanmin(np.where(np.isnan(uv), np.inf, uv), 1)), posinf=w + h, neginf=0)
  hi = np.nan_to_num(np.ceil(np.nanmax(np.where(np.isnan(uv), -np.inf, uv), 1)) + 1, neginf=-1, posinf=w + h)
  x0, y0 = np.clip(lo[:, 0], 0, w), np.clip(lo[:, 1], 0, h)
  x1, y1 = np.clip(hi[:, 0], 0, w), np.clip(hi[:, 1], 0, h)
  return np.stack([y0, y1, x0, x1], -1).astype(np.int64)


def _sphere_rays(scene, o, d, in_lens):
  """Per primitive, the indices of the rays (directions d [N,3] from o, in the lens) that pass within its
  bounding sphere (centre, radius |half|): a superset of the rays that hit it, for any camera model."""
  unit = d / np.linalg.norm(d, axis=-1, keepdims=True)
  centre = scene.centre - o  # [P,3]
  radius2 = np.sum(np.square(scene.half), -1)
  along = unit @ centre.T  # [N,P]
  dist2 = np.sum(np.square(centre), -1)
  near = (dist2 - np.square(np.maximum(along, 0)) <= radius2) & ((along > 0) | (dist2 <= radius2))
  return [np.flatnonzero(near[:, p] & in_lens) for p in range(len(centre))]


def cast(scene, k, cam2world, hw, dist=None):
  """Z-buffered ray cast through a pinhole (dist None) or a fisheye (dist = k1..k4): depth [H,W] (inf = sky),
  primitive [H,W] (-1 sky, -2 ground, -3 outside the fisheye's lens), normal [H,W,3], ray origin [3] and
  directions [H,W,3] (unit z in the camera)."""
  h, w = hw
  if dist is None:
    o, d = rays(k, cam2world, hw)
    in_lens = np.ones(h * w, bool)
  else:
    o, d, in_lens = fisheye_rays(k, dist, cam2world, hw)
  depth = np.full(h * w, np.inf)
  prim = np.full(h * w, -1, np.int64)
  normal = np.zeros((h * w, 3))
  sx, sy = scene.slope
  denom = d[:, 2] - sx * d[:, 0] - sy * d[:, 1]  # the plane z = ground_z(x, y)
  with np.errstate(divide='ignore', invalid='ignore'):
    tg = (scene.ground_z(o[None, :2])[0] - o[2]) / denom
  ground = (denom < 0) & (tg > 0) & in_lens
  depth[ground], prim[ground] = tg[ground], -2
  normal[ground] = np.array([-sx, -sy, 1.0]) / np.sqrt(1 + sx * sx + sy * sy)
  prim[~in_lens] = -3
  if dist is not None:
    for p, near in enumerate(_sphere_rays(scene, o, d, in_lens)):
      if len(near):
        t, nw = _intersect(scene, p, o, d[near])
        closer = t < depth[near]
        depth[near[closer]], prim[near[closer]], normal[near[closer]] = t[closer], p, nw[closer]
    return depth.reshape(h, w), prim.reshape(h, w), normal.reshape(h, w, 3), o, d.reshape(h, w, 3)
  world2cam = np.linalg.inv(cam2world)
  depth, prim, normal = depth.reshape(h, w), prim.reshape(h, w), normal.reshape(h, w, 3)
  d = d.reshape(h, w, 3)
  for p, (y0, y1, x0, x1) in enumerate(_pixel_boxes(scene, k, world2cam, hw)):
    if y0 >= y1 or x0 >= x1:
      continue
    t, nw = _intersect(scene, p, o, d[y0:y1, x0:x1].reshape(-1, 3))
    t, nw = t.reshape(y1 - y0, x1 - x0), nw.reshape(y1 - y0, x1 - x0, 3)
    closer = t < depth[y0:y1, x0:x1]
    depth[y0:y1, x0:x1][closer] = t[closer]
    prim[y0:y1, x0:x1][closer] = p
    normal[y0:y1, x0:x1][closer] = nw[closer]
  return depth, prim, normal, o, d
