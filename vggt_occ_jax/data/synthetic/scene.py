"""Procedural street scenes: roads, sidewalks, roadside zones and objects of every class, in a world frame
equal to the LiDAR frame of the first keyframe (+x right, +y forward, +z up)."""

import dataclasses
import math

import numpy as np

from vggt_occ_jax.data import rig

(BARRIER, BICYCLE, BUS, CAR, CONSTRUCTION, MOTORCYCLE, PEDESTRIAN, CONE, TRAILER, TRUCK, ROAD, OTHER_FLAT,
 SIDEWALK, TERRAIN, MANMADE, VEGETATION) = range(1, 17)
GROUND_Z = -rig.LIDAR2EGO_TRANSLATION[2]
# Write order of the labels: later classes win a shared voxel (small objects survive big neighbours).
WRITE_ORDER = (MANMADE, VEGETATION, TRAILER, BUS, TRUCK, CONSTRUCTION, CAR, MOTORCYCLE, BICYCLE, BARRIER, PEDESTRIAN,
             CONE)
# Typical half sizes (m): length/2 along the heading, width/2, height/2.
HALF_SIZE = {CAR: (2.3, 0.95, 0.8), TRUCK: (3.6, 1.25, 1.6), BUS: (5.6, 1.45, 1.65), TRAILER: (5.0, 1.3, 1.8),
         CONSTRUCTION: (3.0, 1.4, 1.6), MOTORCYCLE: (1.05, 0.4, 0.7), BICYCLE: (0.85, 0.3, 0.6),
         PEDESTRIAN: (0.35, 0.35, 0.88), BARRIER: (1.0, 0.25, 0.5), CONE: (0.2, 0.2, 0.35)}
# Base appearance per class (RGB in [0,1]); instances jitter it.
BASE_COLOUR = np.array([
  (0.5, 0.5, 0.5), (0.85, 0.12, 0.1), (0.1, 0.6, 0.62), (0.92, 0.76, 0.1), (0.2, 0.35, 0.78), (0.95, 0.55, 0.05),
  (0.45, 0.15, 0.52), (0.8, 0.22, 0.28), (1.0, 0.38, 0.0), (0.55, 0.35, 0.2), (0.62, 0.1, 0.1), (0.26, 0.26, 0.28),
  (0.52, 0.46, 0.4), (0.62, 0.62, 0.6), (0.45, 0.55, 0.22), (0.72, 0.6, 0.5), (0.14, 0.48, 0.14)])
_ZONES = ('buildings', 'park', 'parking', 'construction')
_ZONE_GROUND = {'buildings': SIDEWALK, 'park': TERRAIN, 'parking': OTHER_FLAT, 'construction': TERRAIN}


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
    base = BASE_COLOUR[label] if colour is None else np.asarray(colour)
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
        if b.add(label, road.point(s, t), _jitter(rng, HALF_SIZE[label]), yaw):
          if label == TRUCK and rng.random() < 0.6:  # a hitched trailer behind it
            h = _jitter(rng, HALF_SIZE[TRAILER])
            back = -np.array([np.cos(yaw), np.sin(yaw)]) * (HALF_SIZE[TRUCK][0] + h[0] + 0.6)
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
      b.add(CAR, cross.point(s, t), _jitter(rng, HALF_SIZE[CAR]), cross.yaw + (0 if t > 0 else np.pi))

  # Kerb side: bicycles, poles, trees in pits; sidewalks: pedestrians.
  for side in (-1, 1):
    walk = road.sidewalk[(side + 1) // 2]
    for _ in range(rng.integers(1, 3)):
      s, t = rng.uniform(-45, 45), side * (half_w - 0.5)
      b.add(BICYCLE, road.point(s, t), _jitter(rng, HALF_SIZE[BICYCLE]), road.yaw + rng.normal(0, 0.1))
    for s in np.arange(-60, 60, rng.uniform(12, 25)) + rng.uniform(0, 10):
      xy = road.point(s, side * (half_w + walk - 0.3))
      if off_cross(xy, 0.5):
        if rng.random() < 0.5:
          b.add(MANMADE, xy, (0.15, 0.15, rng.uniform(2.5, 4.5)), 0.0, colour=(0.55, 0.55, 0.57))
        else:
          _tree(b, rng, xy, small=True)
    for _ in range(rng.integers(1, 6)):
      xy = road.point(rng.uniform(-45, 45), side * (half_w + rng.uniform(0.5, walk - 0.5)))
      b.add(PEDESTRIAN, xy, _jitter(rng, HALF_SIZE[PEDESTRIAN], 0.1), rng.uniform(0, 2 * np.pi),
            colour=BASE_COLOUR[PEDESTRIAN] * rng.uniform(0.6, 1.2, 3))
  for _ in range(rng.integers(0, 3)):  # someone crossing
    xy = road.point(rng.uniform(-30, 30), rng.uniform(-half_w, half_w))
    b.add(PEDESTRIAN, xy, _jitter(rng, HALF_SIZE[PEDESTRIAN], 0.1), road.yaw + np.pi / 2)

  # Road works on a lane edge: a cone row and a barrier row.
  s0, side = rng.uniform(-40, 30), rng.choice((-1, 1))
  for i in range(rng.integers(3, 8)):
    b.add(CONE, road.point(s0 + 2.5 * i, side * (half_w - 1.0)), HALF_SIZE[CONE], 0.0, margin=0.1)
  s0, side = rng.uniform(-40, 30), rng.choice((-1, 1))
  for i in range(rng.integers(2, 6)):
    b.add(BARRIER, road.point(s0 + 2.1 * i, side * (half_w - 0.4)), HALF_SIZE[BARRIER], road.yaw, margin=0.05)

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
              colour=BASE_COLOUR[MANMADE] * rng.uniform(0.7, 1.25, 3))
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
            b.add(label, xy, _jitter(rng, HALF_SIZE[label]), along + np.pi / 2 + rng.normal(0, 0.05), margin=0.1)
    xy = point(rng.uniform(lo, hi), rng.uniform(15, 22))
    if off_cross(xy, 6):
      b.add(TRAILER, xy, _jitter(rng, HALF_SIZE[TRAILER]), along)
  else:  # construction site: barrier line along the front, machines, cones
    for s in np.arange(lo + 1, hi - 1, 2.2):
      xy = point(s + 1.0, 0.6)
      if off_cross(xy, 1.5):
        b.add(BARRIER, xy, HALF_SIZE[BARRIER], along, margin=0.05)
    for _ in range(rng.integers(1, 3)):
      xy = point(rng.uniform(lo + 3, hi - 3), rng.uniform(5, 15))
      if off_cross(xy, 4):
        b.add(CONSTRUCTION, xy, _jitter(rng, HALF_SIZE[CONSTRUCTION]), rng.uniform(0, 2 * np.pi))
    for _ in range(rng.integers(2, 6)):
      xy = point(rng.uniform(lo, hi), rng.uniform(2, 12))
      if off_cross(xy, 1):
        b.add(CONE, xy, HALF_SIZE[CONE], 0.0, margin=0.1)
    if rng.random() < 0.5:
      xy = point((lo + hi) / 2, rng.uniform(18, 26))
      if off_cross(xy, 6):
        b.add(MANMADE, xy, (rng.uniform(3, 6), rng.uniform(2, 4), rng.uniform(1.5, 3)), along,
              colour=(0.7, 0.72, 0.75))
