"""Projection Jacobian in normalised image coordinates and its smaller singular value.

J = d(u/W, v/H) / d(X, Y, Z) of the LiDAR-frame point, [..., 2, 3], for any camera model with ``project``.
"""

import functools

import jax
import jax.numpy as jnp


def projection_jacobian(camera, points: jax.Array, *, with_projection: bool = False):
  """points [*C', *R, 3] (camera broadcasting rule of ``cameras``) -> J [*C, *R, 2, 3] by ``jax.jacfwd``.

  Every output point depends only on its own input point, so the per-point Jacobians are the Jacobian of
  ``delta -> project(points + delta)`` at delta = 0 (one forward pass with 3 tangents). With
  ``with_projection`` also returns the projection ``(uv, depth, valid)`` computed in the same pass.
  """

  def uv_of_shift(delta):
    proj = camera.project(points + delta)
    return proj[0], proj

  jac, proj = jax.jacfwd(uv_of_shift, has_aux=True)(jnp.zeros((3,), points.dtype))
  return (jac, proj) if with_projection else jac


def _safe_sqrt(x: jax.Array) -> jax.Array:
  """sqrt with a zero (not infinite) derivative at 0."""
  pos = x > 0
  return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, jnp.ones_like(x))), jnp.zeros_like(x))


def sigma_min(jac: jax.Array) -> jax.Array:
  """Smaller singular value of [..., 2, 3] matrices in closed form -> [...].

  From the 2x2 Gram matrix G = J J^T = [[a, b], [b, c]]: lambda_max = (a + c)/2 + hypot((a - c)/2, b) (a sum of
  non-negative terms) and det G = |r1 x r2|^2 (Cauchy-Binet, no cancellation), so
  sigma_min = |r1 x r2| / sqrt(lambda_max). J is first divided by s = max|J| against under/overflow
  (sigma_min(J) = s sigma_min(J / s) for any s > 0, so s carries no gradient).
  Returns 0 for J = 0; finite derivatives everywhere.
  """
  # Six component planes, all elementwise (tiny minor dims of 2 and 3 vectorise badly on CPU).
  comps = [jac[..., i, k] for i in range(2) for k in range(3)]
  scale = jax.lax.stop_gradient(functools.reduce(jnp.maximum, [jnp.abs(x) for x in comps]))
  inv = 1 / jnp.where(scale > 0, scale, jnp.ones_like(scale))
  x0, x1, x2, y0, y1, y2 = (x * inv for x in comps)
  a = x0 * x0 + x1 * x1 + x2 * x2
  c = y0 * y0 + y1 * y1 + y2 * y2
  b = x0 * y0 + x1 * y1 + x2 * y2
  half = 0.5 * (a - c)
  lam_max = 0.5 * (a + c) + _safe_sqrt(half * half + b * b)
  det = jnp.square(x1 * y2 - x2 * y1) + jnp.square(x2 * y0 - x0 * y2) + jnp.square(x0 * y1 - x1 * y0)
  pos = lam_max > 0
  ratio = det / jnp.where(pos, lam_max, jnp.ones_like(lam_max))
  return scale * _safe_sqrt(jnp.where(pos, ratio, jnp.zeros_like(ratio)))


def sigma_min_svd(jac: jax.Array) -> jax.Array:
  """Smaller singular value of [..., 2, 3] matrices by ``jnp.linalg.svd`` -> [...]."""
  return jnp.linalg.svd(jac, compute_uv=False)[..., -1]
