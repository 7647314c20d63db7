"""`Linear`, `Conv`, `ConvTranspose`: the nnx layers under a `precision.Policy`.

Operands (inputs, kernel, bias) in the policy's compute dtype, accumulation and bias add in its float dtype,
the result rounded to the compute dtype: with bf16 compute this is torch autocast's linear / conv. On XLA:CPU
it is also the fast form: a bf16 x bf16 -> f32 dot runs on AMX through YNNPACK (~1.5 TFLOP/s on 2 Xeon cores
against ~0.25 for float32), while a bf16 -> bf16 dot is upcast to a float32 dot. With a float32 (or float64)
policy these are ``nnx.Linear`` / ``nnx.Conv``. On CPUs with AMX-BF16 a bf16 or float32 Linear runs the kernels
of ``ops/cpu_kernels.py`` instead of XLA's dot (the same numerics; their speed in ``ops/backend.py``). Same params
(Linear kernel [in, out], Conv kernel [*window, in, out], bias [out]) in the policy's weight dtype.
"""

import jax
import jax.numpy as jnp
from flax import nnx

from vggt_occ_jax.models.precision import Policy
from vggt_occ_jax.ops import backend, cpu_kernels


def _policy_kwargs(policy: Policy) -> dict:
  if not isinstance(policy, Policy):
    raise TypeError(f'expected a precision.Policy, got {policy!r}')
  return dict(dtype=policy.compute_dtype, param_dtype=policy.weight_dtype, preferred_element_type=policy.float_dtype)


def _xla_dense(x: jax.Array, w: jax.Array, b: jax.Array) -> jax.Array:
  """x [M, K] w [K, N] + b [N] in x's dtype, float32 accumulation and bias add: what ``Linear`` computes in bf16
  or float32."""
  return (jnp.dot(x, w, preferred_element_type=jnp.float32) + b.astype(jnp.float32)).astype(x.dtype)


@jax.custom_vjp
def _cpu_dense(x: jax.Array, w: jax.Array, b: jax.Array) -> jax.Array:
  return cpu_kernels.linear(x, w, b)


def _cpu_dense_fwd(x, w, b):
  return cpu_kernels.linear(x, w, b), (x, w, b)


def _cpu_dense_bwd(res, dy):
  return jax.vjp(_xla_dense, *res)[1](dy)  # the XLA form's VJP: the same function


_cpu_dense.defvjp(_cpu_dense_fwd, _cpu_dense_bwd)


class Linear(nnx.Linear):
  """x [..., in] -> [..., out] in the policy's compute dtype."""

  def __init__(self, in_features: int, out_features: int, *, policy: Policy, **kwargs):
    super().__init__(in_features, out_features, **_policy_kwargs(policy), **kwargs)

  def __call__(self, x: jax.Array, out_sharding=None) -> jax.Array:
    xla = lambda x: super(Linear, self).__call__(x, out_sharding=out_sharding).astype(self.dtype)
    k, n = self.in_features, self.out_features
    if out_sharding is not None or not cpu_kernels.supports_linear(self.dtype, k, n):
      return xla(x)

    def cpu(x):
      w = self.kernel[...].astype(self.dtype)
      b = self.bias[...].astype(self.dtype) if self.bias is not None else jnp.zeros((n,), self.dtype)
      return _cpu_dense(x.astype(self.dtype).reshape(-1, k), w, b).reshape(*x.shape[:-1], n)

    return backend.dispatch(backend.linear_impl, {'cpu': cpu, 'xla': xla}, x)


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
