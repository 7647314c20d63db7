"""`Linear`, `Conv`, `ConvTranspose`: the nnx layers under a `precision.Policy`.

Operands (inputs, kernel, bias) in the policy's compute dtype, accumulation and bias add in its float dtype,
the result rounded to the compute dtype: with bf16 compute this is torch autocast's linear / conv. On XLA:CPU
it is also the fast form: a bf16 x bf16 -> f32 dot runs on AMX through YNNPACK (~1.5 TFLOP/s on 2 Xeon cores
against ~0.25 for float32), while a bf16 -> bf16 dot is upcast to a float32 dot. With a float32 (or float64)
policy these are ``nnx.Linear`` / ``nnx.Conv``. Same params (Linear kernel [in, out], Conv kernel
[*window, in, out], bias [out]) in the policy's weight dtype.
"""

import jax
from flax import nnx

from vggt_occ_jax.models.precision import Policy


def _policy_kwargs(policy: Policy) -> dict:
  if not isinstance(policy, Policy):
    raise TypeError(f'expected a precision.Policy, got {policy!r}')
  return dict(dtype=policy.compute_dtype, param_dtype=policy.weight_dtype, preferred_element_type=policy.float_dtype)


class Linear(nnx.Linear):
  """x [..., in] -> [..., out] in the policy's compute dtype."""

  def __init__(self, in_features: int, out_features: int, *, policy: Policy, **kwargs):
    super().__init__(in_features, out_features, **_policy_kwargs(policy), **kwargs)

  def __call__(self, x: jax.Array, out_sharding=None) -> jax.Array:
    return super().__call__(x, out_sharding=out_sharding).astype(self.dtype)


class Conv(nnx.Conv):
  """Channel-last convolution [N, *spatial, in] -> [N, *spatial', out] in the policy's compute dtype."""

  def __init__(self, in_features: int, out_features: int, kernel_size, strides=1, *, policy: Policy, **kwargs):
    super().__init__(in_features, out_features, kernel_size, strides, **_policy_kwargs(policy), **kwargs)

  def __call__(self, x: jax.Array, out_sharding=None) -> jax.Array:
    return super().__call__(x, out_sharding=out_sharding).astype(self.dtype)


class ConvTranspose(nnx.ConvTranspose):
  """Channel-last transposed convolution in the policy's compute dtype."""

  def __init__(self, in_features: int, out_features: int, kernel_size, strides=None, *, policy: Policy, **kwargs):
    super().__init__(in_features, out_features, kernel_size, strides, **_policy_kwargs(policy), **kwargs)

  def __call__(self, x: jax.Array) -> jax.Array:
    return super().__call__(x).astype(self.dtype)
