"""Reader of the SurroundOcc-nuScenes layout: info .pkl, six camera images, sparse occupancy GT .npy.

Follows SurroundOcc@419bf5b (tools/data_converter/nuscenes_converter.py, datasets/nuscenes_occupancy_dataset.py).
A sample is a dict of numpy arrays:
  images     uint8   [S,H,W,3]  RGB at the model input size (H, W); S = T*6, current time's six cameras first
  intrinsics float32 [S,3,3]    K for (H, W)
  lidar2cam  float32 [S,4,4]    the labels' frame (here the current LiDAR frame) -> camera (column vectors)
  camera_model int32 [S]        geometry.cameras.CAMERA_MODELS index (0 pinhole, 1 fisheye)
  distortion float32 [S,4]      fisheye k1..k4 (zeros for a pinhole camera)
  occ        uint8   [X,Y,Z]    0 free, 1..16 classes, label_space.ignore (noise); only with labels on
  index      int32   []         index of the sample in the (timestamp-sorted) info list
A camera entry of the info may carry `camera_model` ('pinhole' | 'fisheye'; absent: pinhole, as SurroundOcc's
infos) and `distortion` (the fisheye's [k1, k2, k3, k4]; absent or empty for a pinhole). The reader takes the
six SurroundOcc cameras by default, or the camera names it is given (a synthetic rig).
Every defect of the input raises `SampleError` naming the sample and the file; with `skip_bad=True` the
source logs it, counts it and returns None instead (the pipeline filters those out).
"""

import logging
import os
import pickle

import cv2
import numpy as np

from vggt_occ_jax.data import rig
from vggt_occ_jax.errors import BadFileError, UserError
from vggt_occ_jax.geometry.cameras import CAMERA_MODELS, DISTORTION_SIZE, PINHOLE

CAM_NAMES = rig.CAM_NAMES

log = logging.getLogger(__name__)


class SampleError(UserError, ValueError):
  """A sample that cannot be read correctly; the message names the sample and the file."""

  def __init__(self, index, token, path, reason):
    super().__init__(f'sample {index} (token {token!r}): {path}: {reason}')
    self.index, self.token, self.path, self.reason = index, token, path, reason


def resolve(root, path) -> str:
  """A path from an info file: absolute as is, else under `root`, else relative to the cwd if it exists there."""
  if os.path.isabs(path):
    return path
  under_root = os.path.join(root, path)
  if os.path.exists(under_root) or not os.path.exists(path):
    return under_root
  return path


def load_infos(path) -> list:
  """The info list of a SurroundOcc .pkl, sorted by timestamp as mmdet3d's NuScenesDataset does."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{path}: no such info .pkl file')
  try:
    with open(path, 'rb') as f:
      data = pickle.load(f)
    infos = data['infos'] if isinstance(data, dict) else data
    return sorted(infos, key=lambda e: e['timestamp'])
  except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, KeyError, TypeError) as e:
    raise BadFileError(f'{path}: not a SurroundOcc info .pkl ({type(e).__name__}: {e})') from e


def sparse_to_dense(sparse, grid_size, num_classes: int, ignore: int) -> np.ndarray:
  """[N,4] (x, y, z, label 0..C-1) -> uint8 [X,Y,Z]: unlisted 0 (free), label 0 (noise) -> `ignore`.

  Raises ValueError (with the reason) on a malformed array: wrong shape, non-integer values, indices outside
  the grid, labels outside 0..C-1 (SurroundOcc: C = 17).
  """
  sparse = np.asarray(sparse)
  if sparse.ndim != 2 or sparse.shape[1] != 4:
    raise ValueError(f'expected an [N,4] array, got shape {sparse.shape}')
  if not (np.issubdtype(sparse.dtype, np.integer) or np.issubdtype(sparse.dtype, np.floating)):
    raise ValueError(f'expected integer values, got dtype {sparse.dtype}')
  if np.issubdtype(sparse.dtype, np.floating) and not (np.all(np.isfinite(sparse)) and
                                                       np.all(sparse == np.round(sparse))):
    raise ValueError('non-integer or non-finite values')
  sparse = sparse.astype(np.int64)
  idx, label = sparse[:, :3], sparse[:, 3]
  bad = np.any((idx < 0) | (idx >= np.asarray(grid_size)), axis=1)
  if bad.any():
    raise ValueError(f'{bad.sum()} voxel indices outside the grid {tuple(grid_size)}, e.g. {idx[bad][0].tolist()}')
  bad = (label < 0) | (label >= num_classes)
  if bad.any():
    raise ValueError(f'{bad.sum()} labels outside 0..{num_classes - 1}, e.g. {int(label[bad][0])}')
  dense = np.zeros(grid_size, np.uint8)
  dense[idx[:, 0], idx[:, 1], idx[:, 2]] = np.where(label == 0, ignore, label).astype(np.uint8)
  return dense


def dense_to_sparse(dense, ignore: int) -> np.ndarray:
  """uint8 [X,Y,Z] -> int64 [N,4] rows in C order of (x, y, z); `ignore` -> label 0 (noise)."""
  idx = np.argwhere(dense > 0)
  label = dense[tuple(idx.T)].astype(np.int64)
  return np.concatenate([idx, np.where(label == ignore, 0, label)[:, None]], axis=1).astype(np.int64)


def lidar2cam_current(cam) -> np.ndarray:
  """[4,4] from the info's sensor2lidar_* exactly as SurroundOcc's get_data_info."""
  r_l2c = np.linalg.inv(np.asarray(cam['sensor2lidar_rotation'], np.float64))
  out = np.eye(4)
  out[:3, :3] = r_l2c
  out[:3, 3] = -r_l2c @ np.asarray(cam['sensor2lidar_translation'], np.float64)
  return out


def lidar2global(info) -> np.ndarray:
  """[4,4] LiDAR -> global with the ego pose at the LiDAR timestamp."""
  return (rig.pose(info['ego2global_rotation'], info['ego2global_translation']) @
          rig.pose(info['lidar2ego_rotation'], info['lidar2ego_translation']))


def lidar2cam_across(info, cam) -> np.ndarray:
  """[4,4] from `info`'s LiDAR frame to camera `cam` of another keyframe, through global with both ego poses."""
  cam2global = (rig.pose(cam['ego2global_rotation'], cam['ego2global_translation']) @
                rig.pose(cam['sensor2ego_rotation'], cam['sensor2ego_translation']))
  return np.linalg.inv(cam2global) @ lidar2global(info)


def check_calibration(k, lidar2cam):
  """The reason a camera's calibration is unusable, or None."""
  if not (np.all(np.isfinite(k)) and np.all(np.isfinite(lidar2cam))):
    return 'non-finite calibration'
  if abs(np.linalg.det(k)) < 1e-6 or k[0, 0] <= 0 or k[1, 1] <= 0 or np.any(k[2] != (0, 0, 1)):
    return f'singular or malformed intrinsics {k.tolist()}'
  r = lidar2cam[:3, :3]
  if np.abs(r @ r.T - np.eye(3)).max() > 1e-4 or abs(np.linalg.det(r) - 1) > 1e-4:
    return 'extrinsic rotation is not orthonormal (singular or scaled sensor2lidar_rotation)'
  if np.any(lidar2cam[3] != (0, 0, 0, 1)):
    return 'malformed extrinsics'
  return None


def camera_model(model, distortion) -> tuple[int, np.ndarray]:
  """(model id, float64 [4] distortion) of a camera's `camera_model` name (None: pinhole) and `distortion`
  (None or [] for a pinhole, which has none; k1..k4, finite, for a fisheye). ValueError names the field."""
  model = 'pinhole' if model is None else model
  if model not in CAMERA_MODELS:
    raise ValueError(f'camera_model {model!r} is not one of {CAMERA_MODELS}')
  ident = CAMERA_MODELS.index(model)
  if distortion is None:
    distortion = []
  try:
    dist = np.asarray(distortion, np.float64)
  except (TypeError, ValueError):
    dist = None
  if dist is None or dist.ndim != 1:
    raise ValueError(f'distortion {distortion!r} is not a list of numbers')
  want = 0 if ident == PINHOLE else DISTORTION_SIZE
  if dist.size != want:
    what = 'none' if ident == PINHOLE else f'{DISTORTION_SIZE} (k1..k4)'
    raise ValueError(f'distortion has {dist.size} value(s) for a {model} camera, expected {what}')
  if not np.all(np.isfinite(dist)):
    raise ValueError(f'distortion {dist.tolist()} is not finite')
  return ident, dist if ident != PINHOLE else np.zeros(DISTORTION_SIZE)


def read_image(path) -> np.ndarray:
  """uint8 [H,W,3] RGB; ValueError if missing, unreadable, truncated or not 3-channel."""
  if not os.path.isfile(path):
    raise ValueError('missing image file')
  buf = np.fromfile(path, np.uint8)
  if buf[:2].tobytes() == b'\xff\xd8' and b'\xff\xd9' not in buf[-64:].tobytes():
    raise ValueError('truncated JPEG (no end-of-image marker)')
  img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
  if img is None:
    raise ValueError('cannot decode image')
  if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
    raise ValueError(f'expected an 8-bit 3-channel image, got shape {img.shape} dtype {img.dtype}')
  return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def resize_to(img, k, image_hw):
  """Image resized to (H, W) and K scaled to match (continuous pixel coords, u' = u * W / W0)."""
  h, w = image_hw
  h0, w0 = img.shape[:2]
  if (h0, w0) != (h, w):
    interp = cv2.INTER_AREA if h * w < h0 * w0 else cv2.INTER_LINEAR
    img = cv2.resize(img, (w, h), interpolation=interp)
  return img, np.diag([w / w0, h / h0, 1.0]) @ k


class SurroundOccSource:
  """grain RandomAccessDataSource over one info .pkl (see the module docstring for the sample format).

  Args:
    root: data root; relative paths in the info are resolved with `resolve`.
    info_path: the info .pkl.
    image_size: (H, W) model input size.
    grid_size: (X, Y, Z) of the GT; an .npy index outside it is an error.
    label_space: the labels (`config.LabelSpaceConfig`): a label outside it is an error, noise becomes its ignore.
    num_frames: T; frame t > 0 is the t-th previous keyframe (`prev` token), the first of a scene repeats itself.
    cam_names: the cameras every info must hold, in this order (default: SurroundOcc's six).
    ignore_distortion: read every camera as a pinhole with its K (distortion and model dropped): a control.
    with_labels: read the occupancy GT.
    occ_root: if set, GT = occ_root/<basename of lidar_path>.npy instead of the info's occ_path.
    skip_bad: log, count and return None for a bad sample instead of raising.
  """

  def __init__(self, root, info_path, image_size, grid_size, label_space, *, num_frames=1, with_labels=True,
               occ_root=None, skip_bad=False, cam_names=CAM_NAMES, ignore_distortion=False):
    self.root, self.info_path, self.label_space = root, info_path, label_space
    self.cam_names, self.ignore_distortion = tuple(cam_names), ignore_distortion
    self.image_size, self.grid_size = tuple(image_size), tuple(grid_size)
    self.num_frames, self.with_labels, self.occ_root, self.skip_bad = num_frames, with_labels, occ_root, skip_bad
    self.infos = load_infos(info_path)
    self._by_token = {info['token']: i for i, info in enumerate(self.infos)}
    self.num_skipped = 0

  def __len__(self):
    return len(self.infos)

  def __repr__(self):
    return f'SurroundOccSource({self.info_path!r}, {len(self)} samples)'

  def __getitem__(self, index):
    try:
      return self.load(int(index))
    except SampleError as e:
      if not self.skip_bad:
        raise
      self.num_skipped += 1
      log.warning('skipping bad sample (%d skipped so far in this process): %s', self.num_skipped, e)
      return None

  def frame_indices(self, index) -> list:
    """Info indices of the T frames of sample `index`, current first."""
    out = [index]
    for _ in range(self.num_frames - 1):
      prev = self.infos[out[-1]].get('prev', '')
      out.append(self._by_token.get(prev, out[-1]) if prev else out[-1])
    return out

  def load(self, index) -> dict:
    info = self.infos[index]
    token = info.get('token', '?')

    def fail(path, reason):
      raise SampleError(index, token, path, reason)

    try:
      occ2lidar = self.occ2lidar(info)
    except (KeyError, ValueError, np.linalg.LinAlgError) as e:
      fail(self.info_path, f'bad lidar2ego: {e!r}')
    images, ks, l2cs, models, dists = [], [], [], [], []
    for t, fi in enumerate(self.frame_indices(index)):
      cams = self.infos[fi].get('cams', {})
      if tuple(cams) != self.cam_names:
        fail(self.info_path, f'expected cameras {list(self.cam_names)}, frame {t} has {list(cams)}')
      for name in self.cam_names:
        cam = cams[name]
        path = resolve(self.root, cam['data_path'])
        try:
          k = np.asarray(cam['cam_intrinsic'], np.float64)
          l2c = lidar2cam_current(cam) if t == 0 else lidar2cam_across(info, cam)
          if occ2lidar is not None:
            l2c = l2c @ occ2lidar
          if k.shape != (3, 3):
            raise ValueError(f'cam_intrinsic has shape {k.shape}')
        except (KeyError, ValueError, np.linalg.LinAlgError) as e:
          fail(self.info_path, f'{name}: bad calibration: {e!r}')
        try:
          model, dist = camera_model(cam.get('camera_model'), cam.get('distortion'))
        except ValueError as e:
          fail(self.info_path, f'{name}: {e}')
        if self.ignore_distortion:
          model, dist = PINHOLE, np.zeros_like(dist)
        reason = check_calibration(k, l2c)
        if reason:
          fail(self.info_path, f'{name}: {reason}')
        try:
          img = read_image(path)
        except ValueError as e:
          fail(path, str(e))
        img, k = resize_to(img, k, self.image_size)
        images.append(img)
        ks.append(k)
        l2cs.append(l2c)
        models.append(model)
        dists.append(dist)
    sample = dict(images=np.stack(images), intrinsics=np.stack(ks).astype(np.float32),
                  lidar2cam=np.stack(l2cs).astype(np.float32), camera_model=np.asarray(models, np.int32),
                  distortion=np.stack(dists).astype(np.float32), index=np.int32(index))
    if self.with_labels:
      sample.update(self.read_labels(index, info, fail))
    return sample

  def occ2lidar(self, info) -> np.ndarray | None:
    """[4,4] from the labels' frame to the current LiDAR frame; None: the labels are in the LiDAR frame."""
    del info
    return None

  def occ_path(self, info) -> str:
    if self.occ_root:
      return os.path.join(self.occ_root, os.path.basename(info['lidar_path']) + '.npy')
    return resolve(self.root, info['occ_path'])

  def read_labels(self, index, info, fail) -> dict:
    """dict(occ=uint8 [X,Y,Z]) of the sample's sparse .npy; `fail(path, reason)` raises the SampleError."""
    path = self.occ_path(info)
    if not os.path.isfile(path):
      fail(path, 'missing occupancy file')
    try:
      sparse = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
      fail(path, f'cannot read .npy: {e}')
    try:
      return dict(occ=sparse_to_dense(sparse, self.grid_size, self.label_space.num_classes, self.label_space.ignore))
    except ValueError as e:
      fail(path, str(e))
