"""VGGT DPT head vs the official one on every head of every DPT fixture (vggt/*/config.json with "heads")."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import Found, fixture_params, vggt_fixture_dirs
from flax import nnx

from vggt_occ_jax.models.precision import Policy
from vggt_occ_jax.models.vggt import dpt
from vggt_occ_jax.models.vggt.params import load_from_torch

_DPT_DIRS = vggt_fixture_dirs(lambda config: 'heads' in config)
_DPT_DIRS.pattern += ' with heads'


def _dpt_cases() -> Found:
  cases = [(d, name) for d in _DPT_DIRS for name in json.loads((d / 'config.json').read_text())['heads']]
  return Found(cases, _DPT_DIRS.pattern)


CASES = _dpt_cases()


def _build(d, name, policy=Policy()):
  """The head with the fixture's weights (built abstractly: eager random init would compile ~40 kernels)."""
  kw = dict(json.loads((d / 'config.json').read_text())['heads'][name])
  head = nnx.eval_shape(lambda: dpt.DPTHead(kw.pop('dim_in'), **kw, policy=policy, rngs=nnx.Rngs(0)))
  return load_from_torch(head, d / 'weights.safetensors', name + '.')


def _inputs(d):
  z = np.load(d / 'inputs.npz')
  tokens = [jnp.asarray(z[k]) for k in sorted(z) if k.startswith('tokens_')]
  return tokens, tuple(z['images'].shape[-2:]), int(z['patch_start_idx'])


@pytest.mark.parametrize('case', fixture_params(CASES, ids=lambda c: f'{c[0].name}-{c[1]}'))
def test_dpt_head_matches_fixture(case):
  d, name = case
  head = _build(d, name)
  tokens, hw, psi = _inputs(d)
  out = nnx.jit(lambda m, t: m(t, hw, psi))(head, tokens)
  ref = np.load(d / 'outputs.npz')
  key = name.replace('.', '_')
  if head.feature_only:
    got = {'features': np.asarray(out).transpose(0, 1, 4, 2, 3)}  # ours [B,S,H,W,F], torch [B,S,F,H,W]
  else:
    got = {'preds': np.asarray(out[0]), 'conf': np.asarray(out[1])}
  for k, v in got.items():
    want = ref[f'{key}__{k}']
    assert v.shape == want.shape, k
    # issue 2: fp32 port within 2e-5 (the reference's float64 check sits at ~4e-7 relative).
    np.testing.assert_allclose(v, want, atol=2e-5, rtol=1e-5, err_msg=f'{name} {k}')


@pytest.mark.parametrize('d', fixture_params(_DPT_DIRS))
def test_token_indexing_and_pyramid_shapes(d):
  """Full list or {layer: tokens} dict select the same arrays; a short list is an error; pyramid shapes."""
  name = next(n for dd, n in CASES if dd == d)
  head = _build(d, name)
  tokens, hw, psi = _inputs(d)
  only = {i: tokens[i] for i in head.intermediate_layer_idx}
  for i, layer in enumerate(head.intermediate_layer_idx):
    assert head._select(only, i) is tokens[layer] and head._select(tokens, i) is tokens[layer]
  with pytest.raises(IndexError):
    head._select(tokens[:max(head.intermediate_layer_idx)], int(np.argmax(head.intermediate_layer_idx)))
  levels = jax.eval_shape(lambda t: head.pyramid(t, hw, psi), only)
  hp, wp = hw[0] // 14, hw[1] // 14
  want = [(-(-hp // 2), -(-wp // 2)), (hp, wp), (2 * hp, 2 * wp), (4 * hp, 4 * wp)]
  b, s = tokens[0].shape[:2]
  assert [x.shape for x in levels] == [(b, s, h, w, head.scratch.layer1_rn.out_features) for h, w in want]


def test_pyramid_shapes_paper_size():
  """378x672 (27x48 patches): 14x24, 27x48, 54x96, 108x192 at 256 channels (abstract, no compute)."""
  head = nnx.eval_shape(lambda: dpt.DPTHead(64, features=256, intermediate_layer_idx=(0, 1, 2, 3),
                                            rngs=nnx.Rngs(0)))
  tok = jax.ShapeDtypeStruct((1, 6, 5 + 27 * 48, 64), jnp.float32)
  graph, state = nnx.split(head)
  out = jax.eval_shape(lambda st, t: nnx.merge(graph, st).pyramid([t] * 4, (378, 672), 5), state, tok)
  assert [o.shape[2:4] for o in out] == [(14, 24), (27, 48), (54, 96), (108, 192)]
  assert all(o.shape[-1] == 256 for o in out)


@pytest.mark.parametrize('src,dst', [((5, 3), (10, 6)), ((7, 4), (70, 42)), ((3, 5), (3, 9)), ((1, 4), (2, 8))])
def test_bilinear_align_corners_matches_torch(src, dst):
  torch = pytest.importorskip('torch')
  x = np.random.default_rng(0).normal(size=(2, *src, 3)).astype(np.float32)
  want = torch.nn.functional.interpolate(torch.from_numpy(x).permute(0, 3, 1, 2), size=dst, mode='bilinear',
                                         align_corners=True).permute(0, 2, 3, 1).numpy()
  # Same taps and the same (width, then height) order as torch: fp32 rounding only.
  np.testing.assert_allclose(dpt.resize_bilinear_align_corners(jnp.asarray(x), dst), want, atol=1e-6)


@pytest.mark.parametrize('case', fixture_params(CASES[:1], ids=lambda c: f'{c[0].name}-{c[1]}'))
def test_bf16_close_to_fp32(case):
  d, name = case
  tokens, hw, psi = _inputs(d)
  run = nnx.jit(lambda m, t: m.pyramid(t, hw, psi)[-1])
  a = run(_build(d, name), tokens)
  b = run(_build(d, name, Policy.named('bfloat16')), tokens)
  assert b.dtype == jnp.bfloat16
  # bf16 activations through ~12 convs: a few 2^-8 relative steps; compare against the level's scale.
  assert float(jnp.max(jnp.abs(b.astype(jnp.float32) - a))) < 5e-2 * float(jnp.max(jnp.abs(a)))


def test_full_vggt_dpt_keys_map_abstractly():
  """Every point/depth/track DPT key of VGGT-1B maps strictly at full size; param counts equal the reference."""
  from conftest import fixtures_dir

  from vggt_occ_jax.models.vggt import dpt_keys, keymap
  from vggt_occ_jax.models.vggt import params as core

  full = json.loads((fixtures_dir() / 'vggt' / 'full_vggt_keys.json').read_text())
  counts = {'point_head': 32_654_628, 'depth_head': 32_654_562, 'track_head.feature_extractor': 22_834_048}
  for prefix in dpt_keys.VGGT_PREFIXES:
    name = prefix[:-1]
    head = nnx.eval_shape(lambda: dpt.DPTHead(2048, **core.HEADS[name], rngs=nnx.Rngs(0)))
    shapes = core.param_shapes(head)
    keys = {k['key']: k['shape'] for k in full['keys'] if k['key'].startswith(prefix)}
    keymap.apply_rules(keys, dpt_keys.dpt_rules(prefix), shapes, shapes_only=True)
    assert sum(int(np.prod(s)) for s in shapes.values()) == counts[name]
