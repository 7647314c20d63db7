"""Scaled dot-product attention used by every VGGT / DINOv2 block.

Layout is channel-last: q, k, v are [B, N, heads, hd]; the output has q's shape and dtype.
Scale 1/sqrt(hd), no mask, no dropout (torch's F.scaled_dot_product_attention defaults).
"""

import jax
import jax.numpy as jnp


def attention_reference(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
  """Plain attention: logits and softmax in float32, matmuls in the input dtype."""
  scale = 1.0 / jnp.sqrt(jnp.float32(q.shape[-1]))
  logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) * scale
  probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
  return jnp.einsum("bhqk,bkhd->bqhd", probs, v, preferred_element_type=jnp.float32).astype(q.dtype)


def attention(q: jax.Array, k: jax.Array, v: jax.Array, *, impl: str = "reference") -> jax.Array:
  """Attention on [B, N, heads, hd] inputs (fp32 or bf16); returns [B, N, heads, hd] in q.dtype."""
  if impl == "reference":
    return attention_reference(q, k, v)
  raise ValueError(f"unknown attention impl {impl!r}")
