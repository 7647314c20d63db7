"""Bilinear gather sampling with ``grid_sample`` semantics and mmcv-layout multi-scale deformable sampling.

Semantics (= ``F.grid_sample(mode='bilinear', padding_mode='zeros', align_corners=False)`` on grid = 2 loc - 1,
= mmcv's MSDA kernel): a location (x, y) in [0, 1] (normalised by the map's W, H) sits at pixel
(x W - 0.5, y H - 0.5), pixel centres at integer + 0.5 of the [0, 1] range; each of the 4 neighbouring taps
contributes its bilinear weight if it lies inside the map, else zero.

Implementation: every sample becomes 4 (row index, weight) taps into the flattened value; a scan over samples
gathers their rows and accumulates the weighted sum. No one-hot matrices, no [samples, channels] tensor: memory
is linear in the number of samples (indices and weights) plus the output. Derivatives with
respect to value (a scatter-add), locations (through the bilinear weights) and weights come from autodiff.
The gathers are vmapped over the batch (rows index one sample's map), so a batch-sharded value and its
samples stay on their device under SPMD (a gather from a flattened [B * rows] table would be computed
against the whole batch and all-reduced).
"""

from collections.abc import Sequence

import jax
import jax.numpy as jnp


def _bilinear_taps(locations: jax.Array, height, width) -> tuple[jax.Array, jax.Array]:
  """locations [..., 2] (x, y) in [0, 1]; height, width broadcastable to [...].

  Returns (index [..., 4] int32 into the row-major (h, w) map, weight [..., 4]); outside taps get weight 0
  and a clamped (in-range) index.
  """
  x = locations[..., 0] * width - 0.5
  y = locations[..., 1] * height - 0.5
  # Far outside the map every tap is zero either way; clamping keeps the int32 casts in range.
  x = jnp.clip(x, -2.0, width + 1.0)
  y = jnp.clip(y, -2.0, height + 1.0)
  x0, y0 = jnp.floor(x), jnp.floor(y)
  fx, fy = x - x0, y - y0
  x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
  indices, weights = [], []
  for dy in (0, 1):
    for dx in (0, 1):
      xi, yi = x0 + dx, y0 + dy
      inside = (xi >= 0) & (xi < width) & (yi >= 0) & (yi < height)
      w = (fx if dx else 1 - fx) * (fy if dy else 1 - fy)
      weights.append(jnp.where(inside, w, jnp.zeros_like(w)))
      indices.append(jnp.clip(yi, 0, height - 1) * width + jnp.clip(xi, 0, width - 1))
  return jnp.stack(indices, -1), jnp.stack(weights, -1)


def _gather_weighted(table: jax.Array, rows: jax.Array, weights: jax.Array, taps_per_step: int = 4) -> jax.Array:
  """sum_k weights[..., k] * table[rows[..., k]]: table [R, C], rows/weights [..., K] -> [..., C].

  A ``lax.scan`` over groups of ``taps_per_step`` taps (one bilinear sample) accumulates the sum, and each
  group's gather is rematerialised in the backward pass, so no [..., K, C] tensor ever exists: memory is
  O(K) per output row for indices and weights plus O(C) for the output. Products and the sum are float32 (or
  wider) whatever the table's dtype; the result has the table's dtype.
  """
  acc = jnp.promote_types(jnp.promote_types(table.dtype, weights.dtype), jnp.float32)
  lead, k = rows.shape[:-1], rows.shape[-1]
  step = taps_per_step if k % taps_per_step == 0 else k
  rows = jnp.moveaxis(rows.reshape(*lead, k // step, step), -2, 0)
  weights = jnp.moveaxis(weights.astype(acc).reshape(*lead, k // step, step), -2, 0)

  @jax.checkpoint
  def contribution(r, w):
    gathered = table.at[r].get(mode='promise_in_bounds')  # rows are in range by construction
    return jnp.sum(w[..., None] * gathered.astype(acc), axis=-2)

  def body(total, xs):
    return total + contribution(*xs), None

  out, _ = jax.lax.scan(body, jnp.zeros((*lead, table.shape[-1]), acc), (rows, weights))
  return out.astype(table.dtype)


def bilinear_sample(image: jax.Array, locations: jax.Array) -> jax.Array:
  """image [B, H, W, C], locations [B, ..., 2] (x, y) in [0, 1] -> [B, ..., C] (grid_sample semantics)."""
  b, h, w, c = image.shape
  index, weight = _bilinear_taps(locations, h, w)
  return jax.vmap(_gather_weighted)(image.reshape(b, h * w, c), index, weight)


def ms_deform_sample(value: jax.Array, spatial_shapes: Sequence[tuple[int, int]], locations: jax.Array,
                     weights: jax.Array) -> jax.Array:
  """Multi-scale deformable sampling in mmcv's layout (``multi_scale_deformable_attn_pytorch``).

  value [B, sum_l H_l W_l, heads, dh] (levels concatenated, each row-major (h, w)); spatial_shapes static
  ((H_l, W_l), ...); locations [B, Q, heads, L, P, 2] (x, y) in [0, 1]; weights [B, Q, heads, L, P].
  Returns [B, Q, heads * dh] (head-major channels).
  """
  b, s, heads, dh = value.shape
  shapes = tuple((int(h), int(w)) for h, w in spatial_shapes)
  num_levels = len(shapes)
  if locations.shape[3] != num_levels or sum(h * w for h, w in shapes) != s:
    raise ValueError(f'spatial_shapes {shapes} do not match value {value.shape} / locations {locations.shape}')
  starts, offset = [], 0
  for h, w in shapes:
    starts.append(offset)
    offset += h * w
  level = (1, 1, 1, num_levels, 1)  # broadcast per-level constants against locations[..., 0]
  height = jnp.asarray([h for h, _ in shapes], jnp.int32).reshape(level)
  width = jnp.asarray([w for _, w in shapes], jnp.int32).reshape(level)
  index, tap_weight = _bilinear_taps(locations, height, width)  # [B, Q, heads, L, P, 4]
  index = index + jnp.asarray(starts, jnp.int32).reshape(level + (1,))
  tap_weight = tap_weight * weights[..., None].astype(tap_weight.dtype)
  q = locations.shape[1]
  head = jnp.arange(heads, dtype=jnp.int32).reshape(1, 1, heads, 1)
  rows = index.reshape(b, q, heads, -1) * heads + head  # into one sample's [S * heads, dh]
  out = jax.vmap(_gather_weighted)(value.reshape(b, s * heads, dh), rows, tap_weight.reshape(b, q, heads, -1))
  return out.reshape(b, q, heads * dh)
