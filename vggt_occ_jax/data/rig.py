"""Rigid transforms (numpy, float64) and the real nuScenes six-camera rig used by the synthetic scenes.

Conventions: 4x4 homogeneous matrices act on column vectors, `a2b @ p_a = p_b`; quaternions are scalar-first
(w, x, y, z) as in nuScenes / pyquaternion.
"""

import numpy as np

CAM_NAMES = ('CAM_FRONT', 'CAM_FRONT_RIGHT', 'CAM_FRONT_LEFT', 'CAM_BACK', 'CAM_BACK_LEFT', 'CAM_BACK_RIGHT')

# nuScenes sample ca9a282c9e77460f8360f564131a8af5 (log n015-2018-07-24-11-22-45+0800), SurroundOcc order:
# (f, cx, cy) of cam_intrinsic at 1600x900, sensor2lidar_rotation (column form), sensor2lidar_translation (m).
# From mmdetection3d@fe25f7a demo/data/nuscenes (v1.0-mini); tests/test_data_nuscenes.py checks them against the
# upstream rig fixture.
RIG_IMAGE_HW = (900, 1600)
_RIG = (
  ((1266.417203046554, 816.2670197447984, 491.50706579294757),
   ((0.999970257, 0.006852706, -0.003542212), (0.003407371, 0.019589633, 0.999802291),
    (0.006920742, -0.999784648, 0.019565701)), (-0.01613824, 0.43552527, -0.320671783)),
  ((1260.8474446004698, 807.968244525554, 495.3344268742088),
   ((0.551579893, -0.010314991, 0.834058285), (-0.833698571, 0.025040882, 0.551651716),
    (-0.026575837, -0.999633193, 0.005212454)), (0.493873509, 0.3582404, -0.334374881)),
  ((1272.5979470598488, 826.6154927353808, 479.75165386361925),
   ((0.572994888, 0.002771718, -0.819554269), (0.819259405, 0.02509515, 0.572873652),
    (0.022154681, -0.999681234, 0.012108637)), (-0.495926231, 0.18893439, -0.331762932)),
  ((809.2209905677063, 829.2196003259838, 481.77842384512485),
   ((-0.99993968, 0.009939326, -0.004668204), (0.004745349, 0.007752243, -0.999958694),
    (-0.009902727, -0.999920547, -0.007798941)), (-0.004927546, -1.005308728, -0.286608618)),
  ((1256.7414812095406, 792.1125740759628, 492.7757465151356),
   ((-0.317058235, 0.019898653, -0.948197305), (0.948079765, 0.032873437, -0.316329062),
    (0.024875984, -0.999261439, -0.029288305)), (-0.483281449, 0.09404904, -0.249948622)),
  ((1259.5137405846733, 807.2529053838625, 501.19579884916527),
   ((-0.35698536, -0.005249687, 0.934095204), (-0.933410883, 0.040685266, -0.356495172),
    (-0.036132425, -0.999158204, -0.019424159)), (0.480282312, -0.108950296, -0.279015135)),
)
# LIDAR_TOP -> ego of the same log, levelled (the real one has ~1.4 deg of roll/pitch): Rz(-90 deg), t (m).
LIDAR2EGO_TRANSLATION = (0.9437130093574524, 0.0, 1.8402299880981445)
LIDAR2EGO_ROTATION = (np.sqrt(0.5), 0.0, 0.0, -np.sqrt(0.5))


def quat_to_matrix(q) -> np.ndarray:
  """Unit quaternion (w, x, y, z) -> [3,3] rotation."""
  w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
  return np.array([
    [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_to_quat(r) -> np.ndarray:
  """[3,3] rotation -> unit quaternion (w, x, y, z) with w >= 0."""
  r = np.asarray(r, np.float64)
  m = np.array([
    [r[0, 0] - r[1, 1] - r[2, 2], r[1, 0] + r[0, 1], r[2, 0] + r[0, 2], r[2, 1] - r[1, 2]],
    [r[1, 0] + r[0, 1], r[1, 1] - r[0, 0] - r[2, 2], r[2, 1] + r[1, 2], r[0, 2] - r[2, 0]],
    [r[2, 0] + r[0, 2], r[2, 1] + r[1, 2], r[2, 2] - r[0, 0] - r[1, 1], r[1, 0] - r[0, 1]],
    [r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1], r[0, 0] + r[1, 1] + r[2, 2]]]) / 3.0
  _, vecs = np.linalg.eigh(m)
  x, y, z, w = vecs[:, -1]
  q = np.array([w, x, y, z])
  return q if w >= 0 else -q


def pose(rotation, translation) -> np.ndarray:
  """[4,4] from a quaternion (4,) or a matrix [3,3], and a translation (3,)."""
  rotation = np.asarray(rotation, np.float64)
  out = np.eye(4)
  out[:3, :3] = quat_to_matrix(rotation) if rotation.shape == (4,) else rotation
  out[:3, 3] = translation
  return out


def rig(image_hw=RIG_IMAGE_HW):
  """The six cameras for images of `image_hw` (H, W): K [6,3,3], cam2lidar [6,4,4] (float64)."""
  sy, sx = image_hw[0] / RIG_IMAGE_HW[0], image_hw[1] / RIG_IMAGE_HW[1]
  ks, cam2lidar = [], []
  for (f, cx, cy), rot, t in _RIG:
    ks.append(np.array([[f * sx, 0, cx * sx], [0, f * sy, cy * sy], [0, 0, 1]]))
    u, _, vt = np.linalg.svd(np.array(rot))  # re-orthonormalise the 9-digit matrix
    cam2lidar.append(pose(u @ vt, t))
  return np.stack(ks), np.stack(cam2lidar)


# A surround-view rig of four OpenCV fisheye cameras (the synthetic 'fisheye4' rig): bumper cameras front and
# back, mirror cameras left and right, each with FISHEYE_HFOV_DEG across the image width (the corners lie outside
# the lens, theta > FISHEYE_MAX_THETA_DEG) and FISHEYE_DISTORTION (k1..k4, theta_d increasing up to 90 deg).
FISHEYE_CAM_NAMES = ('CAM_FRONT', 'CAM_RIGHT', 'CAM_BACK', 'CAM_LEFT')
FISHEYE_HFOV_DEG = 170.0
FISHEYE_MAX_THETA_DEG = 89.5
FISHEYE_DISTORTION = (0.03, -0.01, 0.002, -0.0005)
# Per camera: heading in the LiDAR xy plane, pitch below the horizon (deg), position in the LiDAR frame (m; the
# LiDAR is 1.84 m above the ground).
_FISHEYE_MOUNTS = (
  ((0.0, 1.0), 15.0, (0.0, 2.7, -1.15)),
  ((1.0, 0.0), 25.0, (1.05, 1.0, -0.85)),
  ((0.0, -1.0), 15.0, (0.0, -2.0, -1.0)),
  ((-1.0, 0.0), 25.0, (-1.05, 1.0, -0.85)),
)
SYNTHETIC_RIGS = dict(nuscenes=CAM_NAMES, fisheye4=FISHEYE_CAM_NAMES)  # rig name -> its camera names


def fisheye_theta_d(theta, dist) -> np.ndarray:
  """Kannala-Brandt theta_d = theta (1 + k1 theta^2 + ... + k4 theta^8) of incidence angles theta (rad)."""
  t2 = np.square(theta)
  k1, k2, k3, k4 = dist
  return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def fisheye_rig(image_hw):
  """The 'fisheye4' rig for images of (H, W): K [4,3,3], distortion [4,4], cam2lidar [4,4,4] (float64).

  Square pixels, principal point at the image centre, fx = (W / 2) / theta_d(HFOV / 2). Camera frame OpenCV
  (+x right, +y down, +z forward): cam2lidar's rotation columns are (right, down, forward) in the LiDAR frame.
  """
  h, w = image_hw
  dist = np.asarray(FISHEYE_DISTORTION, np.float64)
  f = (w / 2) / fisheye_theta_d(np.deg2rad(FISHEYE_HFOV_DEG / 2), dist)
  k = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
  cam2lidar = []
  for (hx, hy), pitch, t in _FISHEYE_MOUNTS:
    b = np.deg2rad(pitch)
    forward = np.array([np.cos(b) * hx, np.cos(b) * hy, -np.sin(b)])
    right = np.array([hy, -hx, 0.0])
    down = np.cross(forward, right)
    cam2lidar.append(pose(np.stack([right, down, forward], 1), t))
  n = len(_FISHEYE_MOUNTS)
  return np.tile(k, (n, 1, 1)), np.tile(dist, (n, 1)), np.stack(cam2lidar)
