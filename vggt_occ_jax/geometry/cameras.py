"""Camera models as pytrees: pinhole and fisheye (OpenCV / Kannala-Brandt).

Frames: points are given in the LiDAR frame (+x right, +y forward, +z up); ``lidar2cam`` maps them into the
OpenCV camera frame (+x right, +y down, +z forward); ``K`` maps distorted normalised coordinates to pixels of
an image of ``image_hw = (H, W)`` pixels. ``project`` returns ``uv = (u / W, v / H)``.

``RigCamera`` holds a rig whose cameras may differ in model: a model id per camera (``CAMERA_MODELS`` index:
0 pinhole, 1 fisheye) and a distortion row of ``DISTORTION_SIZE`` values per camera, which pinhole rows ignore.
It evaluates both projections and selects per camera, so one static-shape, jittable program serves any rig.

Broadcasting rule: a camera's batch shape ``C = K.shape[:-2]`` (e.g. ``[B, N]``) is matched against the
*leading* dims of the points: ``points [*C', *R, 3]`` with ``C'`` numpy-broadcastable against ``C``; ``R``
are extra per-camera point dims. Outputs have shape ``[*broadcast(C, C'), *R]``. Example: cameras ``[B, N]``
and points ``[B, 1, Q, 3]`` give ``uv [B, N, Q, 2]``.
"""

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

# A camera's model id is its index here (the batch's `camera_model`); fisheye distortion is (k1, k2, k3, k4).
CAMERA_MODELS = ('pinhole', 'fisheye')
PINHOLE, FISHEYE = 0, 1
DISTORTION_SIZE = 4

# SurroundOcc's depth threshold: a point is in front of the camera when depth > DEPTH_EPS.
DEPTH_EPS = 1e-5


def _expand(arr: jax.Array, lead: int, extra: int) -> jax.Array:
  """[*C, *tail] -> [*C, 1 x extra, *tail] where ``lead`` = len(tail)."""
  batch = arr.shape[: arr.ndim - lead]
  return arr.reshape(batch + (1,) * extra + arr.shape[arr.ndim - lead:])


class _Camera:
  """Shared projection path; subclasses define ``_distort(a, b)`` on ideal normalised coordinates."""

  K: Any
  lidar2cam: Any
  image_hw: tuple[int, int]

  @property
  def batch_shape(self) -> tuple[int, ...]:
    return self.K.shape[:-2]

  @property
  def lidar2img(self) -> jax.Array:
    """[*C, 4, 4] = K4 @ lidar2cam (pinhole part only; distortion is not linear)."""
    k4 = jnp.zeros(self.K.shape[:-2] + (4, 4), self.K.dtype).at[..., :3, :3].set(self.K).at[..., 3, 3].set(1)
    return k4 @ self.lidar2cam

  def _extra_dims(self, points: jax.Array) -> int:
    extra = points.ndim - 1 - len(self.batch_shape)
    if extra < 0:
      raise ValueError(f'points {points.shape} need at least the camera batch dims {self.batch_shape}')
    return extra

  def to_camera(self, points: jax.Array) -> jax.Array:
    """LiDAR-frame points [*C', *R, 3] -> camera-frame points [*C, *R, 3]."""
    extra = self._extra_dims(points)
    m = _expand(self.lidar2cam, 2, extra)
    # Written out per component: a multiply + reduce over the 3-vector becomes a tiny-matrix batched dot
    # that runs ~10x slower on CPU than these elementwise multiply-adds.
    xyz = [points[..., i] for i in range(3)]
    return jnp.stack([m[..., r, 0] * xyz[0] + m[..., r, 1] * xyz[1] + m[..., r, 2] * xyz[2] + m[..., r, 3]
                      for r in range(3)], axis=-1)

  def project(self, points: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """points [*C', *R, 3] LiDAR frame -> (uv [*C, *R, 2] normalised by (W, H), depth [*C, *R], valid bool).

    valid = depth > DEPTH_EPS and 0 < u < 1 and 0 < v < 1 (strict, as SurroundOcc's point_sampling).
    Points with depth <= DEPTH_EPS are divided by 1 instead of their depth, so uv and every derivative stay
    finite; their uv is meaningless and masked by ``valid``.
    """
    cam = self.to_camera(points)
    depth = cam[..., 2]
    front = depth > DEPTH_EPS
    z = jnp.where(front, depth, jnp.ones_like(depth))
    xd, yd = self._distort(cam[..., 0] / z, cam[..., 1] / z)
    k = _expand(self.K, 2, self._extra_dims(points))
    h, w = self.image_hw
    u = (k[..., 0, 0] * xd + k[..., 0, 1] * yd + k[..., 0, 2]) / w
    v = (k[..., 1, 0] * xd + k[..., 1, 1] * yd + k[..., 1, 2]) / h
    valid = front & (u > 0) & (u < 1) & (v > 0) & (v < 1)
    return jnp.stack([u, v], axis=-1), depth, valid


@flax.struct.dataclass
class PinholeCamera(_Camera):
  """Pinhole camera. K [*C, 3, 3] (pixels of image_hw), lidar2cam [*C, 4, 4]; image_hw static (H, W)."""

  K: jax.Array
  lidar2cam: jax.Array
  image_hw: tuple[int, int] = flax.struct.field(pytree_node=False)

  def _distort(self, a, b):
    return a, b


def _atan_over_r(r2: jax.Array) -> jax.Array:
  """atan(r) / r as a function of r^2, smooth (and with finite derivatives) at r = 0."""
  small = r2 < 1e-6
  r = jnp.sqrt(jnp.where(small, jnp.ones_like(r2), r2))
  return jnp.where(small, 1 - r2 / 3 + r2 * r2 / 5, jnp.arctan(r) / r)


def _fisheye_distort(a: jax.Array, b: jax.Array, dist: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Kannala-Brandt on ideal normalised coordinates a, b [*C, *R]; dist [*C, 1 x len(R), 4] (k1..k4)."""
  r2 = a * a + b * b
  ratio = _atan_over_r(r2)  # theta / r
  t2 = r2 * ratio * ratio  # theta^2
  k = jnp.moveaxis(dist, -1, 0)
  poly = 1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))
  scale = ratio * poly  # theta_d / r
  return scale * a, scale * b


@flax.struct.dataclass
class FisheyeCamera(_Camera):
  """OpenCV fisheye (Kannala-Brandt) camera, as ``cv2.fisheye.projectPoints``.

  With a = x/z, b = y/z, r = |(a, b)|, theta = atan(r):
  theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8), (x', y') = theta_d / r (a, b), then K.
  K [*C, 3, 3] (K[0, 1] = fx * alpha skew), lidar2cam [*C, 4, 4], dist [*C, 4] = (k1, k2, k3, k4).
  """

  K: jax.Array
  lidar2cam: jax.Array
  dist: jax.Array
  image_hw: tuple[int, int] = flax.struct.field(pytree_node=False)

  def _distort(self, a, b):
    return _fisheye_distort(a, b, _expand(self.dist, 1, a.ndim - len(self.batch_shape)))


@flax.struct.dataclass
class RigCamera(_Camera):
  """Cameras of any model each: K [*C, 3, 3], lidar2cam [*C, 4, 4], model [*C] int (``CAMERA_MODELS`` index),
  dist [*C, 4] (fisheye k1..k4; ignored where the model is pinhole); image_hw static (H, W).

  Both projections are computed for every camera and ``jnp.where`` picks the camera's: a pinhole row equals
  ``PinholeCamera`` and a fisheye row ``FisheyeCamera`` exactly, values and derivatives (the other branch is
  finite everywhere, so its zero cotangent stays zero).
  """

  K: jax.Array
  lidar2cam: jax.Array
  model: jax.Array
  dist: jax.Array
  image_hw: tuple[int, int] = flax.struct.field(pytree_node=False)

  def _distort(self, a, b):
    extra = a.ndim - len(self.batch_shape)
    xf, yf = _fisheye_distort(a, b, _expand(self.dist, 1, extra))
    fisheye = _expand(self.model, 0, extra) == FISHEYE
    return jnp.where(fisheye, xf, a), jnp.where(fisheye, yf, b)


def rig_camera(intrinsics, lidar2cam, camera_model, distortion, image_hw) -> RigCamera:
  """A RigCamera from batch arrays (K [*C,3,3], lidar2cam [*C,4,4], camera_model [*C], distortion [*C,4]);
  geometry in float32."""
  return RigCamera(jnp.asarray(intrinsics, jnp.float32), jnp.asarray(lidar2cam, jnp.float32),
                   jnp.asarray(camera_model, jnp.int32), jnp.asarray(distortion, jnp.float32),
                   image_hw=tuple(int(v) for v in image_hw))
