"""The Flax aggregator against the official PyTorch outputs, on every aggregator fixture found."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import find, fixture_params, vggt_aggregator_dirs
from flax import nnx

from vggt_occ_jax.models.precision import Policy
from vggt_occ_jax.models.vggt.dinov2 import normalize_images
from vggt_occ_jax.models.vggt.params import load_aggregator

# float32 port vs float32 torch; the reference's own float64-vs-float32 noise floor is 3.4e-6 and the
# smallest real bug it lists (aggregator LN eps 1e-6) moves outputs by 1.75e-5.
ATOL = 2e-5



def _forward(model, images, layers=None):
  return nnx.jit(lambda m, x: m(x, layers))(model, images)


@functools.cache
def _load_case(d):
  """(fixture dir, loaded model, images [B,S,H,W,3], reference npz, outputs of the full forward)."""
  model = load_aggregator(d / 'weights.safetensors', d / 'config.json')
  images = jnp.asarray(np.load(d / 'inputs.npz')['images'].transpose(0, 1, 3, 4, 2))
  outs, psi = _forward(model, images)
  return d, model, images, np.load(d / 'outputs.npz'), ([np.asarray(o) for o in outs], psi)


@pytest.fixture(scope='module', params=fixture_params(vggt_aggregator_dirs()))
def case(request):
  """Every aggregator fixture: the numeric checks."""
  return _load_case(request.param)


@pytest.fixture(scope='module', params=fixture_params(vggt_aggregator_dirs()[:1]))
def first_case(request):
  """One fixture (the first found) for the structural checks (layer picking, bf16, remat + grad)."""
  return _load_case(request.param)


def test_outputs_match_reference(case):
  _, model, _, ref, (outs, psi) = case
  names = sorted(k for k in ref.files if k.startswith('layer_'))
  assert len(outs) == len(names) == model.cfg.depth
  assert psi == int(ref['patch_start_idx']) == 1 + model.cfg.num_register_tokens
  for name, out in zip(names, outs):
    assert out.shape == ref[name].shape
    np.testing.assert_allclose(out, ref[name], rtol=0, atol=ATOL, err_msg=name)


@pytest.mark.parametrize('path', fixture_params(find('vggt/*/debug.npz')))
def test_debug_fixtures_exist(path):
  """The official intermediates (debug.npz) that test_dino_intermediates_match_debug compares against."""
  assert 'rope_pos' in np.load(path).files


def test_dino_intermediates_match_debug(case):
  """Per fixture that has a debug.npz (test_debug_fixtures_exist fails when none has)."""
  d, model, images, _, _ = case
  if not (d / 'debug.npz').exists():
    pytest.skip(f'{d.name} has no debug.npz')
  dbg = np.load(d / 'debug.npz')
  b, s, h, w, _ = images.shape
  vit = model.patch_embed
  tokens, _ = nnx.jit(lambda v, x: v(x))(vit, normalize_images(images).reshape(b * s, h, w, 3))
  r = vit.num_register_tokens
  # intermediate tokens are O(1-10): same float32 tolerance as the outputs.
  np.testing.assert_allclose(np.asarray(tokens[:, 1 + r:]), dbg['dino_x_norm_patchtokens'], rtol=0, atol=ATOL)
  if 'dino_x_norm_clstoken' in dbg.files:
    np.testing.assert_allclose(np.asarray(tokens[:, 0]), dbg['dino_x_norm_clstoken'], rtol=0, atol=ATOL)
    np.testing.assert_allclose(np.asarray(tokens[:, 1:1 + r]), dbg['dino_x_norm_regtokens'], rtol=0, atol=ATOL)


def test_layer_selection_with_remat(first_case):
  d, _, images, _, (outs, _) = first_case
  model = load_aggregator(d / 'weights.safetensors', d / 'config.json', remat=True)
  picked, _ = _forward(model, images, (-1, 0, -1))
  # remat only changes what the backward pass stores; the forward may fuse differently (fp32 ulps).
  for got, want in zip(picked, (outs[-1], outs[0], outs[-1])):
    np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-6)


def test_bfloat16_forward_close(case):
  """Every fixture, also those without an autocast file (test_precision_autocast holds the per-layer bar)."""
  d, _, images, ref, _ = case
  model = load_aggregator(d / 'weights.safetensors', d / 'config.json', policy=Policy.named('bfloat16'))
  outs, _ = _forward(model, images, (-1,))
  assert outs[0].dtype == jnp.float32  # the residual stream stays float32, as under torch autocast
  last = sorted(k for k in ref.files if k.startswith('layer_'))[-1]
  err = np.abs(np.asarray(outs[0]) - ref[last])
  # bf16 keeps 8 mantissa bits: matmul results rounded with relative error <= 2^-9 on O(1) LayerNorm-scaled
  # tokens (|max| ~4); autocast's own max error on the autocast fixture is 0.017.
  assert err.mean() < 0.005 and err.max() < 0.05, (err.mean(), err.max())


def test_remat_gradients_finite_and_truncated(first_case):
  d, _, images, _, _ = first_case
  model = load_aggregator(d / 'weights.safetensors', d / 'config.json', remat=True)
  loss = lambda m: jnp.sum(jnp.sin(m(images, (0,))[0][0]))
  blocks = nnx.Any(nnx.PathContains('frame_blocks'), nnx.PathContains('global_blocks'))
  grads = nnx.jit(nnx.grad(loss, argnums=nnx.DiffState(0, blocks)))(model)  # the scanned, remat'ed chains
  assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
  # layer 0 needs frame/global block 0 only: the later blocks are not run and get exactly zero gradient.
  for chain in (grads.frame_blocks, grads.global_blocks):
    for g in jax.tree.leaves(nnx.state(chain)):
      assert np.abs(np.asarray(g)[0]).max() > 0 and not np.asarray(g)[1:].any()
