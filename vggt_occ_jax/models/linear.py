"""`Linear`: ``nnx.Linear`` whose matmul accumulates in float32 and returns the compute dtype.

With bf16 compute this is torch autocast's linear: bf16 inputs and weights, float32 accumulation (and bias
add), bf16 output. On XLA:CPU it is also the fast form: a bf16 x bf16 -> f32 dot runs on AMX through
YNNPACK (~1.5 TFLOP/s on 2 Xeon cores against ~0.25 for float32), while a bf16 -> bf16 dot is upcast to a
float32 dot. With float32 (or float64) compute it is ``nnx.Linear``. Same params (kernel [in, out],
bias [out]).
"""

import jax
import jax.numpy as jnp
from flax import nnx


class Linear(nnx.Linear):
  """x [..., in] -> [..., out] in ``dtype`` (required: the compute dtype)."""

  def __init__(self, in_features: int, out_features: int, *, dtype, **kwargs):
    if dtype is None:
      raise ValueError('Linear needs an explicit compute dtype (float32, bfloat16, ...), got None')
    super().__init__(in_features, out_features, dtype=dtype,
                     preferred_element_type=jnp.promote_types(dtype, jnp.float32), **kwargs)

  def __call__(self, x: jax.Array, out_sharding=None) -> jax.Array:
    return super().__call__(x, out_sharding=out_sharding).astype(self.dtype)
