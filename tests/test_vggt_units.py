"""Unit tests of the VGGT building blocks: pos-embed interpolation, RoPE, LN eps, GELU, config, grads."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import Found, find, fixture_params, fixtures_dir, vggt_aggregator_dirs
from flax import nnx
from jax.test_util import check_grads

from vggt_occ_jax.models.precision import Policy
from vggt_occ_jax.models.vggt import layers, rope
from vggt_occ_jax.models.vggt.aggregator import Aggregator, AggregatorConfig
from vggt_occ_jax.models.vggt.pos_embed import interpolate_pos_embed

UNIT = fixtures_dir() / 'vggt' / 'unit'



TINY = AggregatorConfig(img_size=42, embed_dim=32, depth=2, num_heads=4, num_register_tokens=2,
                        patch_embed='custom', dino_depth=1, dino_num_heads=2)


def _interp_cases():
  path = UNIT / 'pos_embed_interp.npz'
  if not path.exists():
    return fixture_params(Found([], str(path)))
  cases = json.loads(bytes(np.load(path)['cases_json']).decode())
  return [pytest.param(c, id=f"case{c['case']:02d}_{c['out_grid'][0]}x{c['out_grid'][1]}") for c in cases]


@pytest.mark.parametrize('case', _interp_cases())
def test_pos_embed_interpolation_matches_torch(case):
  data = np.load(UNIT / 'pos_embed_interp.npz')
  i = case['case']
  out = interpolate_pos_embed(jnp.asarray(data[f'case_{i:02d}_pos_embed']), tuple(case['out_grid']),
                              (case['H'], case['W']))
  want = data[f'case_{i:02d}_out']
  assert out.shape == want.shape
  # fp32 resampling of O(1) values: torch and XLA sum the 4-16 taps in different orders (reference: <= 2.2e-6).
  np.testing.assert_allclose(np.asarray(out), want, rtol=0, atol=5e-6)
  if case['identity_shortcut']:
    np.testing.assert_array_equal(np.asarray(out), data[f'case_{i:02d}_pos_embed'])


def _rope_cases():
  path = UNIT / 'rope.npz'
  if not path.exists():
    return fixture_params(Found([], str(path)))
  n = len([k for k in np.load(path).files if k.endswith('_out')])
  return [pytest.param(i, id=f'rope{i}') for i in range(n)]


@pytest.mark.parametrize('i', _rope_cases())
def test_rope_matches_torch(i):
  data = np.load(UNIT / 'rope.npz')
  x = data[f'case_{i}_x'].transpose(0, 2, 1, 3)  # torch [B, heads, N, hd] -> [B, N, heads, hd]
  cos, sin = rope.rope_tables(data[f'case_{i}_pos'], x.shape[-1], 100.0)
  out = np.asarray(rope.apply_rope(jnp.asarray(x), cos, sin)).transpose(0, 2, 1, 3)
  # fp32 cos/sin of angles up to ~50 rad: ulp-level differences between libm and XLA.
  np.testing.assert_allclose(out, data[f'case_{i}_out'], rtol=0, atol=1e-5)


@pytest.mark.parametrize('fixture', fixture_params(find('vggt/*/debug.npz', lambda p: 'rope_pos' in np.load(p).files)))
def test_rope_positions_match_fixture(fixture):
  """Every aggregator fixture whose debug.npz holds the official rope positions."""
  fixture = fixture.parent
  cfg = AggregatorConfig.from_json(fixture / 'config.json')
  want = np.load(fixture / 'debug.npz')['rope_pos']
  images_shape = np.load(fixture / 'inputs.npz')['images'].shape
  grid = (images_shape[-2] // cfg.patch_size, images_shape[-1] // cfg.patch_size)
  pos = rope.token_positions(grid, cfg.patch_start_idx)
  np.testing.assert_array_equal(np.broadcast_to(pos, want.shape), want)


def test_rope_specials_unrotated_and_half_pairing():
  x = jax.random.normal(jax.random.key(0), (1, 3, 2, 8))
  pos = np.array([[0, 0], [1, 1], [2, 3]])
  out = np.asarray(rope.apply_rope(x, *rope.rope_tables(pos, 8, 100.0)))
  np.testing.assert_allclose(out[0, 0], np.asarray(x)[0, 0], atol=0)  # (0, 0): identity
  # y-half channel 0 pairs with channel 2 (NeoX half pairing within the first half), angle y * 1.
  a, b = np.asarray(x)[0, 2, :, 0], np.asarray(x)[0, 2, :, 2]
  np.testing.assert_allclose(out[0, 2, :, 0], a * np.cos(2) - b * np.sin(2), atol=1e-6)


def test_layernorm_eps():
  tiny_model = nnx.eval_shape(lambda: Aggregator(TINY, rngs=nnx.Rngs(0)))  # eps are static attributes
  dino = tiny_model.patch_embed
  assert dino.norm.epsilon == 1e-6
  assert dino.blocks.norm1.epsilon == 1e-6 and dino.blocks.norm2.epsilon == 1e-6
  for chain in (tiny_model.frame_blocks, tiny_model.global_blocks):
    assert chain.norm1.epsilon == 1e-5 and chain.norm2.epsilon == 1e-5
    assert chain.attn.q_norm.epsilon == 1e-5 and chain.attn.k_norm.epsilon == 1e-5
  assert dino.blocks.attn.q_norm is None


def test_mlp_gelu_is_exact_erf():
  mlp = layers.Mlp(4, 4, bias=False, kernel_init=nnx.initializers.zeros, policy=Policy(), rngs=nnx.Rngs(0))
  mlp.fc1.kernel[...] = jnp.eye(4)
  mlp.fc2.kernel[...] = jnp.eye(4)
  x = jnp.linspace(-3, 3, 8).reshape(2, 4)
  exact = jax.scipy.special.erf(x / np.sqrt(2)) * x / 2 + x / 2
  np.testing.assert_allclose(np.asarray(mlp(x)), np.asarray(exact), atol=1e-6)
  assert np.abs(np.asarray(jax.nn.gelu(x, approximate=True) - exact)).max() > 1e-4  # the two do differ here


def test_bf16_stack_rows_copy_no_stack():
  """A scan over a frozen bf16 weight stack compiles on CPU without a float32 or uint16 copy of the whole stack
  (layers.row; XLA:CPU upcasts a bf16 dynamic-slice and would hoist the stack's conversion out of the loop)."""
  stack = jnp.ones((4, 256, 256), jnp.bfloat16)

  def f(w, x):
    def body(h, i):
      return jnp.dot(h.astype(jnp.bfloat16), layers.row(w, i), preferred_element_type=jnp.float32), None
    return jax.lax.scan(body, x, jnp.arange(4))[0]

  compiled = jax.jit(f).lower(stack, jnp.ones((8, 256), jnp.float32)).compile()
  temp = compiled.memory_analysis().temp_size_in_bytes
  assert temp < stack.nbytes / 2, (temp, stack.nbytes)
  np.testing.assert_array_equal(np.asarray(compiled(stack, jnp.ones((8, 256)))), 256.0**4)


def test_config_presets_and_validation():
  full = json.loads((fixtures_dir() / 'vggt' / 'full_vggt_keys.json').read_text())
  shapes = {k['key']: k['shape'] for k in full['keys']}
  assert AggregatorConfig.from_shapes(shapes) == AggregatorConfig.vggt_1b()
  cfg = AggregatorConfig(embed_dim=384, depth=8, num_heads=6, patch_embed='dinov2_vits14_reg')
  assert (cfg.dino_depth, cfg.dino_num_heads, cfg.patch_start_idx) == (12, 6, 5)
  assert AggregatorConfig.from_dict(cfg.to_dict()) == cfg
  with pytest.raises(ValueError, match='aa_block_size'):
    AggregatorConfig(depth=24, aa_block_size=5)
  with pytest.raises(ValueError, match='dino_depth'):
    AggregatorConfig(patch_embed='conv')


@pytest.mark.parametrize('fixture', fixture_params(vggt_aggregator_dirs()))
def test_config_from_fixture_json(fixture):
  meta = json.loads((fixture / 'config.json').read_text())
  cfg = AggregatorConfig.from_json(fixture / 'config.json')
  kw = meta['aggregator_kwargs']
  assert (cfg.embed_dim, cfg.depth, cfg.num_heads, cfg.aa_block_size) == (
    kw['embed_dim'], kw['depth'], kw['num_heads'], kw['aa_block_size'])
  assert cfg.dino_depth == meta['patch_embed_kwargs']['depth']


def test_block_gradients_float64():
  """check_grads (reverse mode, order 1) through one aggregator Block with qk-norm and RoPE, in float64."""
  with jax.enable_x64(True):
    block = layers.Block(16, 2, mlp_ratio=2.0, qkv_bias=True, proj_bias=True, ffn_bias=True, qk_norm=True,
                         init_values=0.5, norm_eps=1e-5, kernel_init=layers.TORCH_LINEAR_INIT,
                         policy=Policy.named('float64'), rngs=nnx.Rngs(0))
    graphdef, params = nnx.split(block)
    assert all(a.dtype == jnp.float64 for a in jax.tree.leaves(params))
    tables = rope.rope_tables(rope.token_positions((2, 3), 1), 8, 100.0)
    tables = tuple(t.astype(jnp.float64) for t in tables)
    x = jax.random.normal(jax.random.key(1), (1, 7, 16), jnp.float64)

    @jax.jit
    def f(params, x):
      return nnx.merge(graphdef, params)(x, tables)

    # every op in float64 (softmax included): the tolerance is check_grads' finite-difference error.
    check_grads(f, (params, x), order=1, modes=('rev',), atol=5e-5, rtol=5e-5)


def test_linear_accumulates_in_float32():
  """bf16 Linear: bf16 operands, one f32-result dot (AMX on XLA:CPU), bias added in f32, bf16 out."""
  from vggt_occ_jax.models.linear import Linear
  lin = Linear(64, 8, policy=Policy.named('bfloat16'), rngs=nnx.Rngs(0))
  lin.bias[...] = jnp.linspace(-1.0, 1.0, 8)
  x = jax.random.normal(jax.random.key(1), (5, 64), jnp.float32)
  out = lin(x)
  assert out.dtype == jnp.bfloat16
  r = lambda a: np.asarray(jnp.asarray(a, jnp.bfloat16), np.float64)
  want = r(x) @ r(lin.kernel[...]) + r(lin.bias[...])
  np.testing.assert_allclose(np.asarray(out, np.float64), want, rtol=8e-3, atol=1e-2)  # one bf16 rounding of out
  hlo = jax.jit(lambda x: lin(x)).lower(x).as_text()
  assert 'tensor<5x64xbf16>, tensor<64x8xbf16>) -> tensor<5x8xf32>' in hlo, hlo
