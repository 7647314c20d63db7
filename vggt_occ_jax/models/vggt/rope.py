"""2D rotary position embedding of VGGT (`RotaryPositionEmbedding2D`).

The head dim splits in halves: the first half rotates by the token's row y, the second by its column x.
Within a half of size d, frequencies are 1 / base^(arange(0, d, 2) / d) and channels (i, i + d/2) are rotated
together (NeoX "half" pairing). Positions are (y, x) in patch units starting at 1; special tokens sit at
(0, 0), i.e. are not rotated.
"""

import jax
import jax.numpy as jnp
import numpy as np


def token_positions(grid_hw: tuple[int, int], num_special: int) -> np.ndarray:
  """(y, x) positions [num_special + hp*wp, 2] int32: specials (0, 0), patches row-major from (1, 1)."""
  hp, wp = grid_hw
  yy, xx = np.meshgrid(np.arange(hp), np.arange(wp), indexing='ij')
  patches = np.stack([yy.ravel(), xx.ravel()], -1) + 1
  return np.concatenate([np.zeros((num_special, 2), np.int64), patches]).astype(np.int32)


def rope_tables(positions: jax.Array, head_dim: int, base: float) -> tuple[jax.Array, jax.Array]:
  """cos, sin tables [..., N, head_dim] float32 for positions [..., N, 2] (y, x)."""
  d = head_dim // 2
  inv_freq = 1.0 / (base ** (jnp.arange(0, d, 2, dtype=jnp.float32) / d))  # [d/2]
  pos = jnp.asarray(positions, inv_freq.dtype)
  ang_y = pos[..., 0:1] * inv_freq
  ang_x = pos[..., 1:2] * inv_freq
  angles = jnp.concatenate([ang_y, ang_y, ang_x, ang_x], axis=-1)  # [..., N, head_dim]
  return jnp.cos(angles), jnp.sin(angles)


def _rotate_half(t: jax.Array) -> jax.Array:
  a, b = jnp.split(t, 2, axis=-1)
  return jnp.concatenate([-b, a], axis=-1)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
  """Rotates x [B, N, heads, hd] with tables [N, hd] (or [B, N, hd]); math in >= float32, x's dtype out."""
  t = x.astype(jnp.promote_types(x.dtype, jnp.float32))
  cos, sin = cos[..., None, :].astype(t.dtype), sin[..., None, :].astype(t.dtype)
  y, xx = jnp.split(t, 2, axis=-1)
  rot = jnp.concatenate([_rotate_half(y), _rotate_half(xx)], axis=-1)
  return (t * cos + rot * sin).astype(x.dtype)
