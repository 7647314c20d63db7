"""The Lovasz-softmax by two sorts (weights moved back to the original order) against the argsort + gather form.

`reference` is the formulation losses.lovasz_softmax had before (Berman's: argsort by descending error, gather
the errors and labels, dot the sorted errors with lovasz_grad). Both must give the same loss and the same
gradients w.r.t. the logits, also with tied errors (integer logits: many voxels share a probability, so the
stable order of ties decides which one gets which weight), ignored voxels and groups. The loss is the same sum
in another order: float32 rounding, 1e-6 relative; float64: 1e-12. The gradients are the same products, so
they agree to rounding (atol 1e-5 / 1e-12 of the largest gradient in float32 / float64).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vggt_occ_jax import losses


def reference(logits, labels, ignore=255):
  x = logits.reshape(-1, logits.shape[-1])
  y = labels.reshape(-1).astype(jnp.int32)
  c = x.shape[-1]
  p = jax.nn.softmax(x, axis=-1)
  valid = y != ignore
  fg = ((y[None, :] == jnp.arange(c)[:, None]) & valid[None, :]).astype(x.dtype)
  err = jnp.abs(fg - p.T) * valid[None, :]
  key = jnp.where(valid[None, :], jax.lax.stop_gradient(err), -1.0)
  perm = jnp.argsort(-key, axis=-1)
  err_s = jnp.take_along_axis(err, perm, -1)
  fg_s = jnp.take_along_axis(fg, perm, -1)
  loss_c = (err_s * jax.lax.stop_gradient(losses._lovasz_grad(fg_s))).sum(-1)
  present = fg.sum(-1) > 0
  return jnp.where(present, loss_c, 0.0).sum() / jnp.maximum(present.sum(), 1)


def grouped_reference(logits, labels, groups):
  b = logits.shape[0] // groups
  return jnp.mean(jnp.stack([reference(logits[g * b:(g + 1) * b], labels[g * b:(g + 1) * b])
                             for g in range(groups)]))


def inputs(dtype, ties: bool, seed=0):
  rng = np.random.default_rng(seed)
  shape = (4, 6, 5, 4)
  labels = rng.choice([0, 0, 0, 1, 3, 7, 16, 255], size=shape).astype(np.uint8)
  logits = rng.integers(-2, 3, size=(*shape, 17)) if ties else rng.normal(size=(*shape, 17)) * 2
  return jnp.asarray(logits, dtype), jnp.asarray(labels)


@pytest.mark.parametrize('ties', [False, True], ids=['distinct', 'tied'])
@pytest.mark.parametrize('groups', [1, 2])
def test_two_sort_lovasz_equals_argsort_gather_float32(ties, groups):
  logits, labels = inputs(jnp.float32, ties)
  ours = lambda l: losses.lovasz_softmax(l, labels, groups=groups)
  ref = lambda l: grouped_reference(l, labels, groups)
  (v, g), (v_ref, g_ref) = jax.jit(jax.value_and_grad(ours))(logits), jax.jit(jax.value_and_grad(ref))(logits)
  np.testing.assert_allclose(float(v), float(v_ref), rtol=1e-6)
  scale = float(jnp.abs(g_ref).max())
  assert scale > 1e-4  # a gradient that matters (480 voxels: each gets ~1 / 480 of the loss)
  np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=0, atol=1e-5 * scale)


def test_weights_are_lovasz_grad_moved_back_numpy_float64():
  """_lovasz_weights against numpy in float64: stable argsort by descending key, Berman's lovasz_grad, and
  weights[c, perm[c, j]] = grad[c, j]; equal to rounding (tied keys included)."""
  rng = np.random.default_rng(2)
  key = rng.integers(0, 4, size=(3, 50)) / 4.0  # many ties
  key[:, :5] = -1.0  # ignored entries sort last
  fg = (rng.random((3, 50)) < 0.3).astype(np.float64)
  with jax.enable_x64():
    ours = np.asarray(losses._lovasz_weights(jnp.asarray(key), jnp.asarray(fg)))
  perm = np.argsort(-key, axis=-1, kind='stable')
  fg_s = np.take_along_axis(fg, perm, -1)
  gts = fg_s.sum(-1, keepdims=True)
  jac = 1.0 - (gts - np.cumsum(fg_s, -1)) / (gts + np.cumsum(1.0 - fg_s, -1))
  grad = np.concatenate([jac[:, :1], np.diff(jac, axis=-1)], -1)
  want = np.zeros_like(grad)
  np.put_along_axis(want, perm, grad, -1)
  np.testing.assert_allclose(ours, want, rtol=0, atol=1e-15)


def test_lovasz_step_has_no_gather():
  """The loss and its gradient run on sorts and element-wise ops: no gather / scatter in the jaxpr."""
  logits, labels = inputs(jnp.float32, ties=False)
  jaxpr = str(jax.make_jaxpr(jax.value_and_grad(lambda l: losses.lovasz_softmax(l, labels, groups=2)))(logits))
  assert 'sort' in jaxpr and 'gather' not in jaxpr and 'scatter' not in jaxpr
