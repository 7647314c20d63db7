"""Camera images of a scene: colour = class appearance (base colour per instance, class texture: windows,
wheels, stripes, foliage noise, lane markings) x Lambert shading (sun) x depth fog, plus sensor noise."""

import numpy as np

from vggt_occ_jax.data.synthetic.raycast import cast
from vggt_occ_jax.data.synthetic.scene import (
  BARRIER,
  BASE_COLOUR,
  BICYCLE,
  BUS,
  CAR,
  CONE,
  CONSTRUCTION,
  MANMADE,
  MOTORCYCLE,
  OTHER_FLAT,
  PEDESTRIAN,
  ROAD,
  SIDEWALK,
  TERRAIN,
  TRAILER,
  TRUCK,
  VEGETATION,
)

_SUN = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])


def _hash(x, y):
  return np.modf(np.abs(np.sin(x * 12.9898 + y * 78.233) * 43758.5453))[0]


def render(scene, k, cam2world, hw, rng=None, flat=False, dist=None):
  """One camera: RGB uint8 [H,W,3], class [H,W] (0 sky, else the surface's label) and depth [H,W] (inf sky).

  dist: None for a pinhole, the fisheye's k1..k4 otherwise (pixels outside its lens are black, class 0).
  flat: every surface in the plain colour `BASE_COLOUR[class]` (no texture, shading, fog or noise), for tests.
  """
  depth, prim, normal, o, d = cast(scene, k, cam2world, hw, dist)
  hit = np.isfinite(depth)
  x = o + d * np.where(hit, depth, 0)[..., None]
  label = np.where(prim >= 0, scene.label[np.maximum(prim, 0)], 0)
  gmask = prim == -2
  label[gmask] = scene.ground_class(x[gmask][:, :2])
  if flat:
    return (np.round(BASE_COLOUR[label] * 255)).astype(np.uint8), label, depth
  pc = np.maximum(prim, 0)
  colour = np.where((prim >= 0)[..., None], scene.colour[pc], BASE_COLOUR[label])
  loc = _local_unit(scene, prim, x)
  colour = colour * _texture(prim, label, x, loc)[..., None]
  colour = _decals(scene, prim, label, x, loc, colour)
  shade = 0.42 + 0.58 * np.clip(normal @ _SUN, 0, 1)
  fog = np.exp(-np.where(hit, depth, 0) / 140.0)[..., None]
  colour = colour * shade[..., None] * fog + np.array([0.7, 0.74, 0.8]) * (1 - fog)
  elev = d[..., 2] / np.linalg.norm(d, axis=-1)
  sky = np.array([0.78, 0.82, 0.86]) * (1 - elev[..., None]) + np.array([0.42, 0.58, 0.86]) * elev[..., None]
  colour = np.where(hit[..., None], colour, sky)
  if rng is not None:
    colour = colour + rng.normal(0, 0.015, colour.shape)
  colour[prim == -3] = 0.0
  return np.clip(np.round(colour * 255), 0, 255).astype(np.uint8), label, depth


def _local_unit(scene, prim, x):
  """Hit points in their primitive's frame, divided by its half size: [H,W,3] in [-1,1] (0 on ground/sky)."""
  pc = np.maximum(prim, 0)
  cy, sy = np.cos(scene.yaw[pc]), np.sin(scene.yaw[pc])
  dd = x - scene.centre[pc]
  loc = np.stack([cy * dd[..., 0] + sy * dd[..., 1], -sy * dd[..., 0] + cy * dd[..., 1], dd[..., 2]], -1)
  return np.where((prim >= 0)[..., None], loc / scene.half[pc], 0.0)


def _texture(prim, label, x, loc):
  """Multiplicative brightness pattern [H,W] per class (stripes, ribs, foliage and ground noise)."""
  lx = loc[..., 0]
  f = np.ones(label.shape)
  noise = _hash(np.floor(x[..., 0] * 3), np.floor(x[..., 1] * 3 + x[..., 2] * 5))
  veg = label == VEGETATION
  f[veg] = 0.7 + 0.6 * noise[veg]
  ter = (label == TERRAIN) & (prim == -2)
  f[ter] = 0.8 + 0.35 * noise[ter]
  trailer = label == TRAILER
  f[trailer] = np.where(np.sin(lx[trailer] * 25) > 0, 1.0, 0.8)
  walk = (label == SIDEWALK) & (prim == -2)
  tile = (np.modf(np.abs(x[..., 0]) / 1.5)[0] < 0.07) | (np.modf(np.abs(x[..., 1]) / 1.5)[0] < 0.07)
  f[walk & tile] = 0.75
  return f


def _decals(scene, prim, label, x, loc, colour):
  """Class-specific colour patterns: windows, wheels, stripes, skin, lane markings."""
  lx, ly, lz = loc[..., 0], loc[..., 1], loc[..., 2]
  obj = prim >= 0
  glass, dark, white = np.array([0.12, 0.15, 0.2]), np.array([0.06, 0.06, 0.06]), np.array([0.95, 0.95, 0.95])
  vehicle = obj & np.isin(label, (CAR, TRUCK, BUS, CONSTRUCTION, MOTORCYCLE))
  colour[vehicle & (lz < -0.55)] = dark  # tyres / underbody
  colour[obj & (label == CAR) & (lz > 0.2) & (np.abs(lx) < 0.6)] = glass
  colour[obj & (label == BUS) & (lz > 0.1) & (lz < 0.7) & (np.abs(lx) < 0.92)] = glass
  colour[obj & (label == TRUCK) & (lz > 0.25) & (lx > 0.62)] = glass  # cab at the front
  colour[obj & (label == CONSTRUCTION) & (lz > 0.3) & (lx < -0.2) & (np.abs(ly) < 0.95)] = glass
  colour[obj & (label == PEDESTRIAN) & (lz > 0.72)] = (0.85, 0.65, 0.5)  # head
  colour[obj & (label == PEDESTRIAN) & (lz < -0.05)] = (0.15, 0.15, 0.25)  # trousers
  colour[obj & (label == BARRIER) & (np.floor((lx + 1) * 2.5) % 2 == 1)] = white
  colour[obj & (label == CONE) & (lz > 0.0) & (lz < 0.4)] = white
  colour[obj & (label == BICYCLE) & (lz < -0.2) & (np.abs(ly) < 0.6)] = dark
  building = obj & (label == MANMADE) & (scene.half[np.maximum(prim, 0)][..., 2] > 2.0)
  along = np.where(np.abs(lx) > 0.999, ly * scene.half[np.maximum(prim, 0)][..., 1],
                   lx * scene.half[np.maximum(prim, 0)][..., 0])
  zz = x[..., 2] - scene.ground_z(x[..., :2].reshape(-1, 2)).reshape(label.shape)
  win = (np.modf(np.abs(along) / 3.2)[0] > 0.25) & (np.modf(zz / 3.0)[0] > 0.35) & (zz > 1.0)
  colour[building & win & (lz < 0.999)] = glass + 0.1
  ground = prim == -2
  s, t = scene.road.st(x[..., :2].reshape(-1, 2))
  s, t = s.reshape(label.shape), t.reshape(label.shape)
  on_road = ground & (label == ROAD)
  centre_line = on_road & (np.abs(t) < 0.1)
  dash = (np.modf(np.abs(s) / 6.0)[0] < 0.5)
  lanes = (np.abs(np.abs(t) - scene.road.width / 4) < 0.08) & dash & (scene.road.width <= 11)
  lanes |= (np.abs(np.abs(t) - scene.road.width / 4) < 0.08) & (scene.road.width > 11)
  edge = np.abs(np.abs(t) - (scene.road.width / 2 - 0.3)) < 0.08
  colour[on_road & (lanes | edge)] = white * 0.9
  colour[centre_line] = (0.9, 0.75, 0.1)
  park = ground & (label == OTHER_FLAT) & (np.modf(np.abs(s) / 2.8)[0] < 0.04)
  colour[park] = white * 0.85
  return colour
