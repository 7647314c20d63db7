"""Scaled dot-product attention used by every VGGT / DINOv2 block.

Layout is channel-last: q, k, v are [B, N, heads, hd]; the output has q's shape and dtype.
Scale 1/sqrt(hd), no mask, no dropout (torch's F.scaled_dot_product_attention defaults).

Implementations (``impl``):
- ``"reference"``: one einsum + fp32 softmax + einsum; materialises [B, heads, N, N] logits.
- ``"chunked"``: the same maths over query blocks (``lax.map``), heads-first [B, heads, n, hd]
  matmuls, scale folded into q, exp in fp32 and the softmax normalisation applied to the [n, hd]
  output instead of the [n, N] probabilities. Only one ~8 MB block of logits is live at a time (no
  [N, N] round trips through DRAM, O(n N) memory): on 2 CPU cores ~2.7x faster than ``"reference"`` at
  3486 tokens (global, 6 heads) and ~1.6x at 581 (bench/attention.py); exact up to fp32 rounding.
- ``"cudnn"``: ``jax.nn.dot_product_attention(implementation="cudnn")`` (GPU, fp16/bf16).
- ``"auto"`` (default): cudnn on GPU for half-precision inputs, otherwise chunked.

``with implementation("reference"): ...`` changes the default ``impl`` for calls traced inside it (used by
benchmarks and tests to compare implementations inside whole models).
"""

import contextlib
import contextvars
import math

import jax
from jax import lax
import jax.numpy as jnp

# Bytes of fp32 logits per query block ([B, heads, n, N]): 5-11 MB measured alike on CPU, >= 21 MB slower.
_BLOCK_BYTES = 8 * 2**20


_DEFAULT_IMPL = contextvars.ContextVar("attention_impl", default="auto")


@contextlib.contextmanager
def implementation(impl: str):
  """Sets the implementation used by ``attention(...)`` calls without an explicit ``impl``."""
  token = _DEFAULT_IMPL.set(impl)
  try:
    yield
  finally:
    _DEFAULT_IMPL.reset(token)


def attention_reference(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
  """Plain attention: logits and softmax in float32, matmuls in the input dtype."""
  scale = 1.0 / math.sqrt(q.shape[-1])
  logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) * scale
  probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
  return jnp.einsum("bhqk,bkhd->bqhd", probs, v, preferred_element_type=jnp.float32).astype(q.dtype)


def _softmax_av(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
  """softmax(q k^T) v on heads-first [B, H, n, hd] x [B, H, N, hd] with q pre-scaled -> fp32."""
  s = jnp.einsum("bhqd,bhkd->bhqk", q, k, preferred_element_type=jnp.float32)
  p = jnp.exp(s - jnp.max(s, axis=-1, keepdims=True))
  denom = jnp.sum(p, axis=-1, keepdims=True)
  out = jnp.einsum("bhqk,bhkd->bhqd", p.astype(v.dtype), v, preferred_element_type=jnp.float32)
  return out / denom


def _query_block(batch_heads: int, n: int, block_bytes: int) -> int:
  """Balanced query-block size (multiple of 8, >= 32) whose fp32 logits fit in ``block_bytes`` where possible."""
  target = max(32, block_bytes // (4 * batch_heads * n))
  num_blocks = math.ceil(n / target)
  return min(n, 8 * math.ceil(n / num_blocks / 8))


def attention_chunked(q: jax.Array, k: jax.Array, v: jax.Array, *, block: int | None = None) -> jax.Array:
  """Query-blocked exact attention; ``block`` queries per step (default: from _BLOCK_BYTES)."""
  b, n, h, d = q.shape
  dtype = q.dtype
  qt, kt, vt = (x.transpose(0, 2, 1, 3) for x in (q, k, v))
  qt = (qt.astype(jnp.float32) * (1.0 / math.sqrt(d))).astype(dtype)
  block = block or _query_block(b * h, k.shape[1], _BLOCK_BYTES)
  if block >= n:
    out = _softmax_av(qt, kt, vt)
  else:
    num_blocks = -(-n // block)
    qt = jnp.pad(qt, ((0, 0), (0, 0), (0, num_blocks * block - n), (0, 0)))
    qb = jnp.moveaxis(qt.reshape(b, h, num_blocks, block, d), 2, 0)
    out = lax.map(lambda qi: _softmax_av(qi, kt, vt), qb)
    out = jnp.moveaxis(out, 0, 2).reshape(b, h, num_blocks * block, d)[:, :, :n]
  return out.transpose(0, 2, 1, 3).astype(dtype)


def attention(q: jax.Array, k: jax.Array, v: jax.Array, *, impl: str | None = None) -> jax.Array:
  """Attention on [B, N, heads, hd] inputs (fp32 or bf16); returns [B, N, heads, hd] in q.dtype."""
  impl = impl or _DEFAULT_IMPL.get()
  if impl == "auto":
    half = q.dtype in (jnp.bfloat16, jnp.float16)
    impl = "cudnn" if jax.default_backend() == "gpu" and half else "chunked"
  if impl == "reference":
    return attention_reference(q, k, v)
  if impl == "chunked":
    return attention_chunked(q, k, v)
  if impl == "cudnn":
    return jax.nn.dot_product_attention(q, k, v, implementation="cudnn")
  raise ValueError(f"unknown attention impl {impl!r}")
