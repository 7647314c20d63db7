"""A camera rig of one's own, as JSON (predict.py --rig): per camera its image, model, intrinsics, distortion and
pose in the occupancy frame (the LiDAR frame of the DESIGN conventions: +x right, +y forward, +z up; the grid
data.pc_range is laid out in it).

  {"lidar2ego": 4x4,                                  (needed only by cameras posed with cam2ego)
   "cameras": [
     {"name": "CAM_FRONT",
      "image": "CAM_FRONT/*__CAM_FRONT__*.jpg",       a file under --images, or a glob pattern matching one file
      "image_size": [900, 1600],                      [H, W] of that file
      "model": "pinhole",                             "pinhole" | "fisheye" (OpenCV Kannala-Brandt)
      "K": 3x3,                                       pixels of image_size
      "distortion": [],                               [] for a pinhole, [k1, k2, k3, k4] for a fisheye
      "lidar2cam": 4x4},                              or "cam2ego": 4x4 with the rig's lidar2ego
     ...]}

Matrices are nested lists acting on column vectors (a2b @ p_a = p_b); camera frames are OpenCV's (+x right,
+y down, +z forward). lidar2cam = inv(cam2ego) @ lidar2ego. Every defect is a `RigError` naming the rig file,
the camera and the field.
"""

import dataclasses
import glob
import json
import os

import numpy as np

from vggt_occ_jax.data import surroundocc
from vggt_occ_jax.errors import UserError
from vggt_occ_jax.geometry.cameras import CAMERA_MODELS

TOP_KEYS = ('cameras', 'lidar2ego', 'notes')
CAMERA_KEYS = ('name', 'image', 'image_size', 'model', 'K', 'distortion', 'lidar2cam', 'cam2ego')


class RigError(UserError, ValueError):
  """A rig file that cannot describe cameras; the message names the file, the camera and the field."""


@dataclasses.dataclass(frozen=True)
class RigCameraSpec:
  """One camera of a rig file: K for image_size (H, W), model id, distortion [4], lidar2cam [4,4] (float64)."""
  name: str
  image: str
  image_size: tuple[int, int]
  model: int
  K: np.ndarray
  distortion: np.ndarray
  lidar2cam: np.ndarray


def _matrix(value, shape, fail, field):
  try:
    m = np.asarray(value, np.float64)
  except (TypeError, ValueError):
    fail(field, f'is not a {shape[0]}x{shape[1]} matrix of numbers')
  if m.shape != shape:
    fail(field, f'has shape {list(m.shape)}, expected {list(shape)}')
  if not np.all(np.isfinite(m)):
    fail(field, 'is not finite')
  return m


def _rigid(m, fail, field):
  """A rigid transform: rotation orthonormal with det +1, last row (0, 0, 0, 1)."""
  r = m[:3, :3]
  if np.any(m[3] != (0, 0, 0, 1)):
    fail(field, f'last row is {m[3].tolist()}, expected [0, 0, 0, 1]')
  if abs(np.linalg.det(r)) < 1e-6:
    fail(field, 'is singular (its rotation has determinant 0)')
  if np.abs(r @ r.T - np.eye(3)).max() > 1e-4 or abs(np.linalg.det(r) - 1) > 1e-4:
    fail(field, 'rotation is not orthonormal with determinant +1 (a scaled, sheared or mirrored pose)')
  return m


def load_rig(path: str) -> list[RigCameraSpec]:
  """The cameras of a rig file, validated (see the module docstring)."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{path}: no such rig file')
  try:
    with open(path, encoding='utf-8') as f:
      rig = json.load(f)
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise RigError(f'{path}: not a JSON file ({e})') from None
  if not isinstance(rig, dict):
    raise RigError(f'{path}: expected a JSON object with "cameras"')
  unknown = sorted(set(rig) - set(TOP_KEYS))
  if unknown:
    raise RigError(f'{path}: unknown key(s) {unknown} (known: {list(TOP_KEYS)})')
  cams = rig.get('cameras')
  if not isinstance(cams, list) or not cams:
    raise RigError(f'{path}: "cameras" must be a non-empty list')

  def top_fail(field, reason):
    raise RigError(f'{path}: {field} {reason}')

  lidar2ego = None
  if 'lidar2ego' in rig:
    lidar2ego = _rigid(_matrix(rig['lidar2ego'], (4, 4), top_fail, 'lidar2ego'), top_fail, 'lidar2ego')
  out = []
  for i, cam in enumerate(cams):
    label = f'camera {i}' + (f' ({cam["name"]})' if isinstance(cam, dict) and isinstance(cam.get('name'), str)
                             else '')

    def fail(field, reason, label=label):
      raise RigError(f'{path}: {label}: {field} {reason}')

    if not isinstance(cam, dict):
      raise RigError(f'{path}: {label}: expected a JSON object')
    unknown = sorted(set(cam) - set(CAMERA_KEYS))
    if unknown:
      fail('key(s)', f'{unknown} unknown (known: {list(CAMERA_KEYS)})')
    for key in ('name', 'image', 'image_size', 'model', 'K'):
      if key not in cam:
        fail(key, 'is missing')
    if not isinstance(cam['name'], str) or not cam['name']:
      fail('name', 'must be a non-empty string')
    if cam['name'] in [c.name for c in out]:
      fail('name', 'is used by an earlier camera')
    if not isinstance(cam['image'], str) or not cam['image']:
      fail('image', 'must be a file name or pattern')
    size = cam['image_size']
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
      fail('image_size', f'{size!r} is not [H, W] in pixels')
    if cam['model'] not in CAMERA_MODELS:
      fail('model', f'{cam["model"]!r} is not one of {list(CAMERA_MODELS)}')
    try:
      model, dist = surroundocc.camera_model(cam['model'], cam.get('distortion'))
    except ValueError as e:
      fail('distortion', str(e).removeprefix('distortion '))
    k = _matrix(cam['K'], (3, 3), fail, 'K')
    if k[0, 0] <= 0 or k[1, 1] <= 0 or k[1, 0] != 0 or np.any(k[2] != (0, 0, 1)):
      fail('K', f'{k.tolist()} is not [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0')
    if ('lidar2cam' in cam) == ('cam2ego' in cam):
      fail('pose', 'needs exactly one of lidar2cam, cam2ego')
    if 'lidar2cam' in cam:
      l2c = _rigid(_matrix(cam['lidar2cam'], (4, 4), fail, 'lidar2cam'), fail, 'lidar2cam')
    else:
      if lidar2ego is None:
        fail('cam2ego', 'needs the rig\'s "lidar2ego"')
      cam2ego = _rigid(_matrix(cam['cam2ego'], (4, 4), fail, 'cam2ego'), fail, 'cam2ego')
      l2c = np.linalg.inv(cam2ego) @ lidar2ego
    out.append(RigCameraSpec(cam['name'], cam['image'], tuple(size), model, k, dist, l2c))
  return out


def find_image(images_dir: str, spec: RigCameraSpec, rig_path: str) -> str:
  """The image file of a camera: `image` under images_dir (or absolute), a glob pattern matching exactly one."""
  where = os.path.join(images_dir, spec.image)
  if glob.has_magic(spec.image):
    found = sorted(glob.glob(where))
    if len(found) != 1:
      raise RigError(f'{rig_path}: camera {spec.name}: image pattern {where!r} matches {len(found)} files, '
                     'expected 1')
    return found[0]
  if not os.path.isfile(where):
    raise RigError(f'{rig_path}: camera {spec.name}: image {where!r}: no such file')
  return where


def read_rig_sample(rig_path: str, images_dir: str, image_size) -> dict:
  """The model input of a rig file's cameras: images uint8 [N,H,W,3] resized to image_size (H, W) with K scaled,
  intrinsics [N,3,3], lidar2cam [N,4,4], camera_model [N], distortion [N,4] (float32), names [N]."""
  specs = load_rig(rig_path)
  images, ks = [], []
  for spec in specs:
    path = find_image(images_dir, spec, rig_path)
    try:
      img = surroundocc.read_image(path)
    except ValueError as e:
      raise RigError(f'{rig_path}: camera {spec.name}: image {path!r}: {e}') from None
    if tuple(img.shape[:2]) != spec.image_size:
      raise RigError(f'{rig_path}: camera {spec.name}: image {path!r} is {img.shape[0]}x{img.shape[1]} (HxW), '
                     f'image_size says {spec.image_size[0]}x{spec.image_size[1]}')
    img, k = surroundocc.resize_to(img, spec.K, image_size)
    images.append(img)
    ks.append(k)
  f32 = lambda xs: np.stack(xs).astype(np.float32)
  return dict(images=np.stack(images), intrinsics=f32(ks), lidar2cam=f32([s.lidar2cam for s in specs]),
              camera_model=np.asarray([s.model for s in specs], np.int32),
              distortion=f32([s.distortion for s in specs]), names=[s.name for s in specs])
