"""DINOv2 pos-embed interpolation (`interpolate_pos_encoding` with antialias=True, offset 0).

torch's bicubic with antialias uses Keys' kernel a = -0.5 stretched by the scale when downsampling, with
weights normalised to sum 1 and no border clamping: exactly `jax.image.resize(..., "cubic", antialias=True)`.
The table is returned unchanged only when the patch count equals the native one and the image is square.
"""

import math

import jax
import jax.numpy as jnp


def interpolate_pos_embed(pos_embed: jax.Array, grid_hw: tuple[int, int], image_hw: tuple[int, int]) -> jax.Array:
  """pos_embed [1, 1 + M*M, C] (cls slot first) -> [1, 1 + hp*wp, C] float32 for a (hp, wp) patch grid."""
  n = pos_embed.shape[1] - 1
  hp, wp = grid_hw
  if hp * wp == n and image_hw[0] == image_hw[1]:
    return pos_embed
  m = math.isqrt(n)
  if m * m != n:
    raise ValueError(f'pos_embed has {n} patch entries, not a square grid')
  cls_pos, patch_pos = pos_embed[:, :1], pos_embed[0, 1:].astype(jnp.float32)
  c = patch_pos.shape[-1]
  grid = jax.image.resize(patch_pos.reshape(m, m, c), (hp, wp, c), method='cubic', antialias=True)
  return jnp.concatenate([cls_pos.astype(jnp.float32), grid.reshape(1, hp * wp, c)], axis=1)
