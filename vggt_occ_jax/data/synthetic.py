"""Procedural street scenes written in the SurroundOcc-nuScenes layout, so the real loader reads them unchanged.

A scene lives in a world frame equal to the LiDAR frame of its first keyframe (+x right, +y forward, +z up).
The ground is a plane through z = -1.84 m under the ego (the LiDAR height of the nuScenes rig) with a random
slope of up to data.synthetic.max_slope_deg (default 1 deg), so the ground voxel layer varies per scene. It holds a main road at a random angle
(+-35 deg from +y) and lateral offset, sidewalks, an optional cross road, roadside zones (buildings, park,
parking, construction site) in random order, and objects of every class with typical sizes and places: cars,
trucks (some pulling trailers), buses and motorcycles in lanes, bicycles at the kerb, pedestrians on sidewalks,
barrier rows and cone rows at road works, construction vehicles on sites, poles and buildings (manmade), trees,
bushes and hedges (vegetation). Each keyframe moves the ego 3-8 m along the road (following the ground's
height; the LiDAR stays level).

The six cameras of the real nuScenes rig (`rig.py`, intrinsics scaled to data.image_size) are rendered by
ray casting boxes and ellipsoids with a z-buffer (each primitive only tests the pixels inside its projected
bounding box); colour = class appearance (base colour per instance, class texture: windows, wheels, stripes,
foliage noise, lane markings) x Lambert shading (sun) x depth fog, plus sensor noise. Labels voxelise the
scene on data.grid_size over data.pc_range: the ground voxel of every column gets the flat class under the
column centre, then primitives are supersampled at half the voxel size, small classes written last.

  python -m vggt_occ_jax.data.synthetic --config configs/synthetic_tiny.py --root data/synthetic_tiny
"""

import argparse
import dataclasses
import logging
import math
import multiprocessing
import os
import pickle

import cv2
import numpy as np
import tqdm

from vggt_occ_jax.data import rig, surroundocc

log = logging.getLogger(__name__)

(BARRIER, BICYCLE, BUS, CAR, CONSTRUCTION, MOTORCYCLE, PEDESTRIAN, CONE, TRAILER, TRUCK, ROAD, OTHER_FLAT,
 SIDEWALK, TERRAIN, MANMADE, VEGETATION) = range(1, 17)
GROUND_Z = -rig.LIDAR2EGO_TRANSLATION[2]
# Write order of the labels: later classes win a shared voxel (small objects survive big neighbours).
_PRIORITY = (MANMADE, VEGETATION, TRAILER, BUS, TRUCK, CONSTRUCTION, CAR, MOTORCYCLE, BICYCLE, BARRIER, PEDESTRIAN,
             CONE)
# Typical half sizes (m): length/2 along the heading, width/2, height/2.
_HALF = {CAR: (2.3, 0.95, 0.8), TRUCK: (3.6, 1.25, 1.6), BUS: (5.6, 1.45, 1.65), TRAILER: (5.0, 1.3, 1.8),
         CONSTRUCTION: (3.0, 1.4, 1.6), MOTORCYCLE: (1.05, 0.4, 0.7), BICYCLE: (0.85, 0.3, 0.6),
         PEDESTRIAN: (0.35, 0.35, 0.88), BARRIER: (1.0, 0.25, 0.5), CONE: (0.2, 0.2, 0.35)}
# Base appearance per class (RGB in [0,1]); instances jitter it.
_COLOUR = np.array([
  (0.5, 0.5, 0.5), (0.85, 0.12, 0.1), (0.1, 0.6, 0.62), (0.92, 0.76, 0.1), (0.2, 0.35, 0.78), (0.95, 0.55, 0.05),
  (0.45, 0.15, 0.52), (0.8, 0.22, 0.28), (1.0, 0.38, 0.0), (0.55, 0.35, 0.2), (0.62, 0.1, 0.1), (0.26, 0.26, 0.28),
  (0.52, 0.46, 0.4), (0.62, 0.62, 0.6), (0.45, 0.55, 0.22), (0.72, 0.6, 0.5), (0.14, 0.48, 0.14)])
_ZONES = ('buildings', 'park', 'parking', 'construction')
_ZONE_GROUND = {'buildings': SIDEWALK, 'park': TERRAIN, 'parking': OTHER_FLAT, 'construction': TERRAIN}
_SUN = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])


@dataclasses.dataclass
class Road:
  """A straight road: centre line through p0 along unit u; n = u rotated -90 deg (the +t side)."""
  p0: np.ndarray
  u: np.ndarray
  width: float
  sidewalk: tuple  # (width on the -t side, width on the +t side)

  @property
  def n(self):
    return np.array([self.u[1], -self.u[0]])

  @property
  def yaw(self):
    return math.atan2(self.u[1], self.u[0])

  def st(self, xy):
    d = xy - self.p0
    return d @ self.u, d @ self.n

  def point(self, s, t):
    return self.p0 + s * self.u + t * self.n


@dataclasses.dataclass
class Scene:
  """Primitives (P) and ground layout in the world frame (= LiDAR frame of keyframe 0)."""
  centre: np.ndarray  # [P,3]
  half: np.ndarray  # [P,3] half sizes (box) or radii (ellipsoid) in the primitive's frame
  yaw: np.ndarray  # [P] rotation about z
  label: np.ndarray  # [P] int 1..16
  ellipsoid: np.ndarray  # [P] bool
  colour: np.ndarray  # [P,3]
  road: Road
  cross: Road | None
  zone_bounds: tuple  # per side (-t, +t): [Z+1] s boundaries
  zone_kind: tuple  # per side: [Z] indices into _ZONES
  ego_path: np.ndarray  # [F,3] LiDAR origin per keyframe
  slope: np.ndarray  # [2] ground height gradient dz/dx, dz/dy

  def ground_z(self, xy) -> np.ndarray:
    """Ground height [N] under world points xy [N,2]."""
    return GROUND_Z + np.asarray(xy) @ self.slope

  def ground_class(self, xy) -> np.ndarray:
    """Flat class [N] under world points xy [N,2]."""
    s, t = self.road.st(xy)
    side = (t > 0).astype(np.int64)
    cls = np.empty(len(xy), np.int64)
    for k in (0, 1):
      seg = np.clip(np.searchsorted(self.zone_bounds[k], s[side == k]) - 1, 0, len(self.zone_kind[k]) - 1)
      cls[side == k] = np.array([_ZONE_GROUND[_ZONES[z]] for z in self.zone_kind[k]])[seg]
    walk = np.where(t > 0, self.road.sidewalk[1], self.road.sidewalk[0])
    cls[np.abs(t) < self.road.width / 2 + walk] = SIDEWALK
    if self.cross is not None:
      _, tc = self.cross.st(xy)
      cls[np.abs(tc) < self.cross.width / 2 + self.cross.sidewalk[0]] = SIDEWALK
      cls[np.abs(tc) < self.cross.width / 2] = ROAD
    cls[np.abs(t) < self.road.width / 2] = ROAD
    return cls


def _overlap(a, placed, margin):
  """Whether footprint a = (x, y, hx, hy, yaw) overlaps any of placed [M,5] (separating axis test)."""
  if not len(placed):
    return False
  p = np.asarray(placed)
  ua = np.array([[np.cos(a[4]), np.sin(a[4])], [-np.sin(a[4]), np.cos(a[4])]])  # [2,2] a's axes
  cb, sb = np.cos(p[:, 4]), np.sin(p[:, 4])
  ub = np.stack([np.stack([cb, sb], -1), np.stack([-sb, cb], -1)], 1)  # [M,2,2] the others' axes
  axes = np.concatenate([np.broadcast_to(ua, ub.shape), ub], 1)  # [M,4,2] candidate separating axes
  ra = a[2] * np.abs(axes @ ua[0]) + a[3] * np.abs(axes @ ua[1])  # [M,4] half extents projected
  rb = (p[:, 2:3] * np.abs(np.einsum('mkc,mc->mk', axes, ub[:, 0])) +
        p[:, 3:4] * np.abs(np.einsum('mkc,mc->mk', axes, ub[:, 1])))
  dist = np.abs(np.einsum('mkc,mc->mk', axes, p[:, :2] - np.asarray(a[:2])))
  return bool(np.any(~np.any(dist > ra + rb + margin, axis=1)))


class _Builder:
  """Collects primitives, rejecting objects whose footprint overlaps an earlier one."""

  def __init__(self, rng, ego_path, slope):
    self.rng, self.slope, self.prims, self.footprints = rng, slope, [], []
    for x, y, _ in ego_path:  # keep the ego vehicle's own footprint free
      self.footprints.append((x, y, 1.2, 2.8, math.pi / 2))

  def ground(self, xy) -> float:
    return GROUND_Z + float(np.dot(xy, self.slope))

  def add(self, label, xy, half, yaw, *, z0=None, ellipsoid=False, colour=None, solid=True, margin=0.3):
    """Adds a primitive with its bottom at z0 (default: the ground there); False if it collides."""
    z0 = self.ground(xy) if z0 is None else z0
    fp = (xy[0], xy[1], half[0], half[1], yaw)
    if solid and _overlap(fp, self.footprints, margin):
      return False
    if solid:
      self.footprints.append(fp)
    base = _COLOUR[label] if colour is None else np.asarray(colour)
    colour = np.clip(base * self.rng.uniform(0.85, 1.15, 3), 0, 1)
    self.prims.append((xy[0], xy[1], z0 + half[2], *half, yaw, label, ellipsoid, *colour))
    return True

  def scene(self, **kw) -> Scene:
    p = np.array(self.prims, np.float64).reshape(-1, 12)
    return Scene(centre=p[:, 0:3], half=p[:, 3:6], yaw=p[:, 6], label=p[:, 7].astype(np.int64),
                 ellipsoid=p[:, 8] > 0.5, colour=p[:, 9:12], **kw)


def _zones(rng):
  """Roadside zones per side: boundaries in s and kinds; every kind appears within |s| < 45 m."""
  bounds, kinds = [], []
  for _ in range(2):
    b = [-80.0]
    while b[-1] < 80:
      b.append(b[-1] + rng.uniform(14, 30))
    bounds.append(np.array(b))
    kinds.append(list(rng.choice(len(_ZONES), len(b) - 1, p=(0.4, 0.25, 0.2, 0.15))))
  near = [(k, z) for k in (0, 1) for z in range(len(kinds[k])) if abs(bounds[k][z] + bounds[k][z + 1]) / 2 < 45]
  order = rng.permutation(len(near))
  for kind, j in zip(range(len(_ZONES)), order):
    if not any(kinds[k][z] == kind for k, z in near):
      k, z = near[j]
      kinds[k][z] = kind
  return tuple(bounds), tuple(np.array(k) for k in kinds)


def make_scene(rng: np.random.Generator, num_frames: int = 1, max_slope_deg: float = 1.0) -> Scene:
  """A random street scene with `num_frames` ego positions (see the module docstring)."""
  psi = np.deg2rad(rng.uniform(-35, 35))
  u = np.array([-np.sin(psi), np.cos(psi)])
  width = rng.uniform(7.0, 14.0)
  ego_t = rng.uniform(-(width / 2 - 1.8), width / 2 - 1.8)
  road = Road(p0=-ego_t * np.array([u[1], -u[0]]), u=u, width=width, sidewalk=tuple(rng.uniform(2.0, 4.5, 2)))
  tilt, tilt_dir = np.deg2rad(rng.uniform(0, max_slope_deg)), rng.uniform(0, 2 * np.pi)
  slope = np.tan(tilt) * np.array([np.cos(tilt_dir), np.sin(tilt_dir)])
  steps = np.concatenate([[0.0], np.cumsum(rng.uniform(3.0, 8.0, num_frames - 1))])
  ego_xy = steps[:, None] * u
  ego_path = np.concatenate([ego_xy, (ego_xy @ slope)[:, None]], 1)
  b = _Builder(rng, ego_path, slope)
  cross = None
  if rng.random() < 0.5:
    a = psi + np.pi / 2 + np.deg2rad(rng.uniform(-20, 20))
    uc = np.array([-np.sin(a), np.cos(a)])
    cross = Road(p0=road.point(rng.uniform(-35, 35), 0.0), u=uc, width=rng.uniform(6, 10),
                 sidewalk=(rng.uniform(2, 3),) * 2)
  bounds, kinds = _zones(rng)

  def off_cross(xy, r):
    return cross is None or abs(cross.st(np.asarray(xy)[None])[1][0]) > cross.width / 2 + cross.sidewalk[0] + r

  half_w = width / 2
  lanes = (-3 * width / 8, -width / 8, width / 8, 3 * width / 8) if width > 11 else (-width / 4, width / 4)

  def lane_vehicle(label, n, s_range=(-48, 48)):
    for _ in range(n):
      for _ in range(20):
        t = rng.choice(lanes) + rng.uniform(-0.3, 0.3)
        yaw = road.yaw + (0.0 if t > 0 else np.pi) + rng.normal(0, 0.03)
        s = rng.uniform(*s_range)
        if b.add(label, road.point(s, t), _jitter(rng, _HALF[label]), yaw):
          if label == TRUCK and rng.random() < 0.6:  # a hitched trailer behind it
            h = _jitter(rng, _HALF[TRAILER])
            back = -np.array([np.cos(yaw), np.sin(yaw)]) * (_HALF[TRUCK][0] + h[0] + 0.6)
            b.add(TRAILER, road.point(s, t) + back, h, yaw)
          break

  lane_vehicle(CAR, rng.integers(4, 11))
  lane_vehicle(TRUCK, rng.integers(1, 3))
  lane_vehicle(BUS, rng.integers(1, 3))
  lane_vehicle(MOTORCYCLE, rng.integers(1, 4))
  if cross is not None:
    for _ in range(rng.integers(1, 4)):
      t = rng.choice((-1, 1)) * cross.width / 4
      s = rng.uniform(8, 40) * rng.choice((-1, 1))
      b.add(CAR, cross.point(s, t), _jitter(rng, _HALF[CAR]), cross.yaw + (0 if t > 0 else np.pi))

  # Kerb side: bicycles, poles, trees in pits; sidewalks: pedestrians.
  for side in (-1, 1):
    walk = road.sidewalk[(side + 1) // 2]
    for _ in range(rng.integers(1, 3)):
      s, t = rng.uniform(-45, 45), side * (half_w - 0.5)
      b.add(BICYCLE, road.point(s, t), _jitter(rng, _HALF[BICYCLE]), road.yaw + rng.normal(0, 0.1))
    for s in np.arange(-60, 60, rng.uniform(12, 25)) + rng.uniform(0, 10):
      xy = road.point(s, side * (half_w + walk - 0.3))
      if off_cross(xy, 0.5):
        if rng.random() < 0.5:
          b.add(MANMADE, xy, (0.15, 0.15, rng.uniform(2.5, 4.5)), 0.0, colour=(0.55, 0.55, 0.57))
        else:
          _tree(b, rng, xy, small=True)
    for _ in range(rng.integers(1, 6)):
      xy = road.point(rng.uniform(-45, 45), side * (half_w + rng.uniform(0.5, walk - 0.5)))
      b.add(PEDESTRIAN, xy, _jitter(rng, _HALF[PEDESTRIAN], 0.1), rng.uniform(0, 2 * np.pi),
            colour=_COLOUR[PEDESTRIAN] * rng.uniform(0.6, 1.2, 3))
  for _ in range(rng.integers(0, 3)):  # someone crossing
    xy = road.point(rng.uniform(-30, 30), rng.uniform(-half_w, half_w))
    b.add(PEDESTRIAN, xy, _jitter(rng, _HALF[PEDESTRIAN], 0.1), road.yaw + np.pi / 2)

  # Road works on a lane edge: a cone row and a barrier row.
  s0, side = rng.uniform(-40, 30), rng.choice((-1, 1))
  for i in range(rng.integers(3, 8)):
    b.add(CONE, road.point(s0 + 2.5 * i, side * (half_w - 1.0)), _HALF[CONE], 0.0, margin=0.1)
  s0, side = rng.uniform(-40, 30), rng.choice((-1, 1))
  for i in range(rng.integers(2, 6)):
    b.add(BARRIER, road.point(s0 + 2.1 * i, side * (half_w - 0.4)), _HALF[BARRIER], road.yaw, margin=0.05)

  for k, side in enumerate((-1, 1)):
    inner = half_w + road.sidewalk[k]
    for z, kind in enumerate(kinds[k]):
      lo, hi = bounds[k][z], bounds[k][z + 1]
      if min(abs(lo), abs(hi)) > 65:
        continue
      _fill_zone(b, rng, road, _ZONES[kind], lo, hi, side, inner, off_cross)
  return b.scene(road=road, cross=cross, zone_bounds=bounds, zone_kind=kinds, ego_path=ego_path, slope=slope)


def _jitter(rng, half, rel=0.08):
  return tuple(np.asarray(half) * rng.uniform(1 - rel, 1 + rel, 3))


def _tree(b, rng, xy, small=False):
  h = rng.uniform(2.0, 3.5) if small else rng.uniform(2.5, 5.0)
  r = rng.uniform(1.0, 1.8) if small else rng.uniform(1.5, 3.2)
  if b.add(VEGETATION, xy, (0.2, 0.2, h / 2), 0.0, colour=(0.4, 0.28, 0.15)):
    b.add(VEGETATION, xy, (r, r, r * rng.uniform(0.7, 1.0)), 0.0, z0=b.ground(xy) + h - 0.4 * r, ellipsoid=True,
          solid=False)


def _fill_zone(b, rng, road, kind, lo, hi, side, inner, off_cross):
  """Objects of one roadside zone between s in [lo, hi) beyond the sidewalk (t = side * (inner + ...))."""
  along = road.yaw

  def point(s, d):
    return road.point(s, side * (inner + d))

  if kind == 'buildings':
    s = lo + rng.uniform(0, 3)
    while s < hi - 6:
      length = min(rng.uniform(8, 25), hi - s)
      depth, height = rng.uniform(8, 20), rng.uniform(5, 22)
      setback = rng.uniform(0.5, 5.0)
      xy = point(s + length / 2, setback + depth / 2)
      if off_cross(xy, max(length, depth) / 2):
        b.add(MANMADE, xy, (length / 2, depth / 2, height / 2), along,
              colour=_COLOUR[MANMADE] * rng.uniform(0.7, 1.25, 3))
      s += length + rng.uniform(2, 8)
  elif kind == 'park':
    if rng.random() < 0.6:
      for s in np.arange(lo + 1, hi - 1, 3.0):
        xy = point(s + 1.4, 0.6)
        if off_cross(xy, 2):
          b.add(VEGETATION, xy, (1.4, 0.4, 0.45), along, margin=0.05)
    for _ in range(rng.integers(2, 7)):
      xy = point(rng.uniform(lo, hi), rng.uniform(3, 25))
      if off_cross(xy, 3):
        if rng.random() < 0.7:
          _tree(b, rng, xy)
        else:
          r = rng.uniform(0.6, 1.5)
          b.add(VEGETATION, xy, (r, r, r * 0.6), 0.0, ellipsoid=True, z0=b.ground(xy) - 0.2 * r)
  elif kind == 'parking':
    for s in np.arange(lo + 2, hi - 2, 2.8):
      if rng.random() < 0.6:
        for row in (4.0, 11.0):
          xy = point(s, row)
          label = CAR if rng.random() < 0.85 else TRUCK
          if off_cross(xy, 3) and rng.random() < 0.8:
            b.add(label, xy, _jitter(rng, _HALF[label]), along + np.pi / 2 + rng.normal(0, 0.05), margin=0.1)
    xy = point(rng.uniform(lo, hi), rng.uniform(15, 22))
    if off_cross(xy, 6):
      b.add(TRAILER, xy, _jitter(rng, _HALF[TRAILER]), along)
  else:  # construction site: barrier line along the front, machines, cones
    for s in np.arange(lo + 1, hi - 1, 2.2):
      xy = point(s + 1.0, 0.6)
      if off_cross(xy, 1.5):
        b.add(BARRIER, xy, _HALF[BARRIER], along, margin=0.05)
    for _ in range(rng.integers(1, 3)):
      xy = point(rng.uniform(lo + 3, hi - 3), rng.uniform(5, 15))
      if off_cross(xy, 4):
        b.add(CONSTRUCTION, xy, _jitter(rng, _HALF[CONSTRUCTION]), rng.uniform(0, 2 * np.pi))
    for _ in range(rng.integers(2, 6)):
      xy = point(rng.uniform(lo, hi), rng.uniform(2, 12))
      if off_cross(xy, 1):
        b.add(CONE, xy, _HALF[CONE], 0.0, margin=0.1)
    if rng.random() < 0.5:
      xy = point((lo + hi) / 2, rng.uniform(18, 26))
      if off_cross(xy, 6):
        b.add(MANMADE, xy, (rng.uniform(3, 6), rng.uniform(2, 4), rng.uniform(1.5, 3)), along,
              colour=(0.7, 0.72, 0.75))


# ------------------------------------------------------------------------------------------------ labels


def voxelize(scene: Scene, grid_size, pc_range, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
  """uint8 [X,Y,Z] labels of the scene in the (level) LiDAR frame at world position `origin` [3]."""
  gs = np.asarray(grid_size)
  lo, hi = np.asarray(pc_range[:3], np.float64), np.asarray(pc_range[3:], np.float64)
  vs = (hi - lo) / gs
  origin = np.asarray(origin, np.float64)
  out = np.zeros(grid_size, np.uint8)
  ii, jj = np.meshgrid(np.arange(gs[0]), np.arange(gs[1]), indexing='ij')
  xy = np.stack([lo[0] + (ii + 0.5) * vs[0], lo[1] + (jj + 0.5) * vs[1]], -1).reshape(-1, 2) + origin[:2]
  kg = np.floor((scene.ground_z(xy) - origin[2] - lo[2]) / vs[2]).astype(np.int64)  # ground layer per column
  ok = (kg >= 0) & (kg < gs[2])
  out[ii.ravel()[ok], jj.ravel()[ok], kg[ok]] = scene.ground_class(xy[ok])
  rank = {c: i for i, c in enumerate(_PRIORITY)}
  for p in sorted(range(len(scene.label)), key=lambda p: rank[scene.label[p]]):
    c = scene.centre[p] - origin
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
    cy, sy = np.cos(scene.yaw[p]), np.sin(scene.yaw[p])
    world = np.stack([cy * pts[:, 0] - sy * pts[:, 1], sy * pts[:, 0] + cy * pts[:, 1], pts[:, 2]], -1) + c
    idx = np.floor((world - lo) / vs).astype(np.int64)
    idx = idx[np.all((idx >= 0) & (idx < gs), axis=1)]
    out[idx[:, 0], idx[:, 1], idx[:, 2]] = scene.label[p]
  return out


# ------------------------------------------------------------------------------------------------ rendering


def _rays(k, cam2world, hw):
  """Ray origin [3] and directions [H*W,3] (world) with unit z in the camera: the hit t is the depth."""
  h, w = hw
  v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing='ij')
  pix = np.stack([u.ravel(), v.ravel(), np.ones(h * w)], -1)
  d_cam = pix @ np.linalg.inv(k).T
  return cam2world[:3, 3], d_cam @ cam2world[:3, :3].T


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


def cast(scene, k, cam2world, hw):
  """Z-buffered ray cast: depth [H,W] (inf = sky), primitive [H,W] (-1 sky, -2 ground), normal [H,W,3]."""
  h, w = hw
  o, d = _rays(k, cam2world, hw)
  depth = np.full(h * w, np.inf)
  prim = np.full(h * w, -1, np.int64)
  normal = np.zeros((h * w, 3))
  sx, sy = scene.slope
  denom = d[:, 2] - sx * d[:, 0] - sy * d[:, 1]  # the plane z = ground_z(x, y)
  with np.errstate(divide='ignore', invalid='ignore'):
    tg = (scene.ground_z(o[None, :2])[0] - o[2]) / denom
  ground = (denom < 0) & (tg > 0)
  depth[ground], prim[ground] = tg[ground], -2
  normal[ground] = np.array([-sx, -sy, 1.0]) / np.sqrt(1 + sx * sx + sy * sy)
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


def _hash(x, y):
  return np.modf(np.abs(np.sin(x * 12.9898 + y * 78.233) * 43758.5453))[0]


def render(scene, k, cam2world, hw, rng=None, flat=False):
  """One camera: RGB uint8 [H,W,3], class [H,W] (0 sky, else the surface's label) and depth [H,W] (inf sky).

  flat: every surface in the plain colour `_COLOUR[class]` (no texture, shading, fog or noise), for tests.
  """
  depth, prim, normal, o, d = cast(scene, k, cam2world, hw)
  hit = np.isfinite(depth)
  x = o + d * np.where(hit, depth, 0)[..., None]
  label = np.where(prim >= 0, scene.label[np.maximum(prim, 0)], 0)
  gmask = prim == -2
  label[gmask] = scene.ground_class(x[gmask][:, :2])
  if flat:
    return (np.round(_COLOUR[label] * 255)).astype(np.uint8), label, depth
  pc = np.maximum(prim, 0)
  colour = np.where((prim >= 0)[..., None], scene.colour[pc], _COLOUR[label])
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


# ------------------------------------------------------------------------------------------------ writing


def _cameras(image_hw):
  k, cam2lidar = rig.rig(image_hw)
  lidar2ego = rig.pose(rig.LIDAR2EGO_ROTATION, rig.LIDAR2EGO_TRANSLATION)
  return k, cam2lidar, lidar2ego


def scene_rng(seed, split, scene_id) -> np.random.Generator:
  """The rng of one scene: its first draws are `make_scene`'s, so tests can rebuild the generator's scene."""
  return np.random.default_rng([seed, 0 if split == 'train' else 1, scene_id])


def _scene_samples(args):
  """Generates, renders and writes one scene; returns its info dicts. args = (data_cfg dict, split, scene id)."""
  cfg, split, scene_id, root = args
  syn = cfg['synthetic']
  rng = scene_rng(syn['seed'], split, scene_id)
  frames = syn['frames_per_scene']
  scene = make_scene(rng, frames, syn['max_slope_deg'])
  hw = tuple(cfg['image_size'])
  k, cam2lidar, lidar2ego = _cameras(hw)
  yaw0 = rng.uniform(-np.pi, np.pi)
  world2global = rig.pose(rig.matrix_to_quat(_rz(yaw0)), (*rng.uniform(-1000, 1000, 2), 0.0))
  tokens = [f'{split}-{scene_id:05d}-{f:02d}' for f in range(frames)]
  infos = []
  for f in range(frames):
    origin = scene.ego_path[f]
    lidar2world = rig.pose(np.eye(3), origin)
    ego2global = world2global @ lidar2world @ np.linalg.inv(lidar2ego)
    name = f'synthetic-{tokens[f]}'
    occ_rel = f'nuscenes_occ/samples/{name}__LIDAR_TOP.pcd.bin.npy'
    labels = voxelize(scene, cfg['grid_size'], cfg['pc_range'], origin)
    _write(os.path.join(root, occ_rel), lambda p: np.save(p, surroundocc.dense_to_sparse(labels)))
    cams = {}
    for c, cam in enumerate(rig.CAM_NAMES):
      img, _, _ = render(scene, k[c], lidar2world @ cam2lidar[c], hw, rng)
      rel = f'samples/{cam}/{name}__{cam}.jpg'
      _write(os.path.join(root, rel), lambda p, img=img: cv2.imwrite(
        p, cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, syn['jpeg_quality']]))
      cam2ego = lidar2ego @ cam2lidar[c]
      cams[cam] = dict(
        data_path=rel, type=cam, sample_data_token=f'{tokens[f]}-{cam}',
        sensor2ego_translation=cam2ego[:3, 3].tolist(), sensor2ego_rotation=rig.matrix_to_quat(cam2ego[:3, :3]).tolist(),
        ego2global_translation=ego2global[:3, 3].tolist(),
        ego2global_rotation=rig.matrix_to_quat(ego2global[:3, :3]).tolist(),
        timestamp=0, sensor2lidar_rotation=cam2lidar[c][:3, :3].copy(),
        sensor2lidar_translation=cam2lidar[c][:3, 3].copy(), cam_intrinsic=k[c].copy())
    stamp = (scene_id * 100 + f) * 500_000 + 1_500_000_000_000_000
    for cam in cams.values():
      cam['timestamp'] = stamp
    infos.append(dict(
      lidar_path=f'samples/LIDAR_TOP/{name}__LIDAR_TOP.pcd.bin', occ_path=occ_rel, token=tokens[f],
      prev=tokens[f - 1] if f else '', next=tokens[f + 1] if f + 1 < frames else '', can_bus=np.zeros(18),
      frame_idx=f, sweeps=[], scene_token=f'{split}-{scene_id:05d}', timestamp=stamp, lidar_token=f'{tokens[f]}-L',
      lidar2ego_translation=list(rig.LIDAR2EGO_TRANSLATION), lidar2ego_rotation=list(rig.LIDAR2EGO_ROTATION),
      ego2global_translation=ego2global[:3, 3].tolist(),
      ego2global_rotation=rig.matrix_to_quat(ego2global[:3, :3]).tolist(), cams=cams))
  return infos


def _rz(a):
  return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def _write(path, fn):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  fn(path)


def _plain(data_cfg) -> dict:
  """The generation-relevant part of data_cfg as plain python (picklable, comparable)."""
  syn = data_cfg.synthetic
  return dict(image_size=tuple(data_cfg.image_size), grid_size=tuple(data_cfg.grid_size),
              pc_range=tuple(float(v) for v in data_cfg.pc_range),
              synthetic=dict(num_train=int(syn.num_train), num_val=int(syn.num_val), seed=int(syn.seed),
                             frames_per_scene=int(syn.get('frames_per_scene', 2)),
                             max_slope_deg=float(syn.get('max_slope_deg', 1.0)),
                             jpeg_quality=int(syn.get('jpeg_quality', 95))))


def _info_files(data_cfg, root):
  return {split: os.path.join(root, os.path.basename(data_cfg.train_info if split == 'train' else data_cfg.val_info))
          for split in ('train', 'val')}


def generate_dataset(data_cfg, root, progress=True, workers=None) -> dict:
  """Writes the synthetic dataset of data_cfg into root; returns {split: info path}.

  Deterministic by data.synthetic.seed: scene i of a split uses rng([seed, split, i]) whatever the worker count.
  The info .pkl files are written last (atomically), so their presence marks a complete dataset.
  """
  cfg = _plain(data_cfg)
  syn = cfg['synthetic']
  frames = syn['frames_per_scene']
  jobs = []
  for split, n in (('train', syn['num_train']), ('val', syn['num_val'])):
    jobs += [(cfg, split, i, root) for i in range(-(-n // frames))]
  workers = workers or min(os.cpu_count() or 1, data_cfg.synthetic.get('workers', 8))
  bar = tqdm.tqdm(total=len(jobs), desc=f'synthetic scenes -> {root}', unit='scene', disable=not progress)
  results = {}
  if workers > 1 and len(jobs) > 1:
    with multiprocessing.get_context('spawn').Pool(workers) as pool:
      for job, infos in zip(jobs, pool.imap(_scene_samples, jobs)):
        results[job[1:3]] = infos
        bar.update()
  else:
    for job in jobs:
      results[job[1:3]] = _scene_samples(job)
      bar.update()
  bar.close()
  paths = _info_files(data_cfg, root)
  for split, n in (('train', syn['num_train']), ('val', syn['num_val'])):
    infos = [i for (s, _), v in sorted(results.items()) if s == split for i in v][:n]
    tmp = paths[split] + '.tmp'
    with open(tmp, 'wb') as f:
      pickle.dump(dict(infos=infos, metadata=dict(version='synthetic', config=cfg)), f, protocol=4)
    os.replace(tmp, paths[split])
  return paths


def ensure_dataset(data_cfg, progress=True) -> dict:
  """Generates the synthetic dataset at data.root unless an identical one (same config) is already there."""
  paths = _info_files(data_cfg, data_cfg.root)
  want = _plain(data_cfg)
  try:
    ok = all(_metadata(p).get('config') == want for p in paths.values())
  except (OSError, EOFError, pickle.UnpicklingError, KeyError):
    ok = False
  if not ok:
    log.info('generating the synthetic dataset in %s', data_cfg.root)
    generate_dataset(data_cfg, data_cfg.root, progress=progress)
  return paths


def _metadata(path):
  with open(path, 'rb') as f:
    return pickle.load(f)['metadata']


def main(argv=None):
  parser = argparse.ArgumentParser(description='Write the synthetic SurroundOcc-layout dataset of a config.')
  import configs  # pylint: disable=import-outside-toplevel
  parser.add_argument('--config', default=configs.DEFAULT)
  parser.add_argument('--root', default=None, help='output folder (default: the config\'s data.root)')
  parser.add_argument('--workers', type=int, default=None)
  args = parser.parse_args(argv)
  import importlib.util  # pylint: disable=g-import-not-at-top
  spec = importlib.util.spec_from_file_location('config', args.config)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  data_cfg = mod.get_config().data
  paths = generate_dataset(data_cfg, args.root or data_cfg.root, workers=args.workers)
  print({k: str(v) for k, v in paths.items()})


if __name__ == '__main__':
  main()
