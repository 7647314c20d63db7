"""Random configs the fixtures do not cover (aa_block_size 2, reversed aa_order, batch 2, a single frame,
0/2 registers, non-square grids) against a float64 NumPy re-implementation written from the reference spec
(sections 2-5), through the torch-keyed converter. The fixtures stay the truth; this checks generality."""

import jax
import numpy as np
import pytest
import scipy.special
from flax import nnx

from vggt_occ_jax.models.vggt import params as core
from vggt_occ_jax.models.vggt.aggregator import Aggregator, AggregatorConfig
from vggt_occ_jax.models.vggt.pos_embed import interpolate_pos_embed

MEAN = np.array([0.485, 0.456, 0.406]).reshape(1, 1, 3, 1, 1)
STD = np.array([0.229, 0.224, 0.225]).reshape(1, 1, 3, 1, 1)


def random_state_dict(cfg: AggregatorConfig, rng) -> dict[str, np.ndarray]:
  """A torch-named aggregator state_dict (no prefix) with O(1)-output random weights."""
  c, r, hd, p = cfg.embed_dim, cfg.num_register_tokens, cfg.head_dim, cfg.patch_size
  n = lambda *s, scale=1.0: (scale * rng.standard_normal(s)).astype(np.float32)
  sd = {'camera_token': n(1, 2, 1, c), 'register_token': n(1, 2, r, c),
        'patch_embed.cls_token': n(1, 1, c), 'patch_embed.mask_token': n(1, c),
        'patch_embed.pos_embed': n(1, 1 + (cfg.img_size // p) ** 2, c, scale=0.3),
        'patch_embed.patch_embed.proj.weight': n(c, 3, p, p, scale=0.1), 'patch_embed.patch_embed.proj.bias': n(c),
        'patch_embed.norm.weight': 1 + n(c, scale=0.1), 'patch_embed.norm.bias': n(c, scale=0.05)}
  if r:
    sd['patch_embed.register_tokens'] = n(1, r, c)

  def block(prefix, hidden, qk_norm):
    for ln in ('norm1', 'norm2') + (('attn.q_norm', 'attn.k_norm') if qk_norm else ()):
      dim = hd if 'q_norm' in ln or 'k_norm' in ln else c
      sd[f'{prefix}.{ln}.weight'], sd[f'{prefix}.{ln}.bias'] = 1 + n(dim, scale=0.1), n(dim, scale=0.05)
    for name, (o, i) in {'attn.qkv': (3 * c, c), 'attn.proj': (c, c), 'mlp.fc1': (hidden, c),
                         'mlp.fc2': (c, hidden)}.items():
      sd[f'{prefix}.{name}.weight'], sd[f'{prefix}.{name}.bias'] = n(o, i, scale=i ** -0.5), n(o, scale=0.05)
    sd[f'{prefix}.ls1.gamma'], sd[f'{prefix}.ls2.gamma'] = n(c, scale=0.3), n(c, scale=0.3)

  for i in range(cfg.dino_depth):
    block(f'patch_embed.blocks.{i}', int(c * cfg.dino_mlp_ratio), False)
  for chain in ('frame_blocks', 'global_blocks'):
    for i in range(cfg.depth):
      block(f'{chain}.{i}', int(c * cfg.mlp_ratio), cfg.qk_norm)
  return sd


def _ln(x, w, b, eps):
  m = x.mean(-1, keepdims=True)
  return (x - m) / np.sqrt(((x - m) ** 2).mean(-1, keepdims=True) + eps) * w + b


def _rope(t, pos, base):  # t [B, h, N, hd], pos [N, 2] (y, x): y on the first half, x on the second
  d = t.shape[-1] // 2
  inv = 1.0 / base ** (np.arange(0, d, 2) / d)
  out = []
  for half, coord in ((t[..., :d], pos[:, 0]), (t[..., d:], pos[:, 1])):
    ang = coord[:, None] * inv
    cos, sin = np.cos(np.concatenate([ang, ang], -1)), np.sin(np.concatenate([ang, ang], -1))
    rot = np.concatenate([-half[..., d // 2:], half[..., :d // 2]], -1)
    out.append(half * cos + rot * sin)
  return np.concatenate(out, -1)


def _block(x, sd, prefix, heads, eps, pos=None, base=100.0):
  w = lambda k: sd[f'{prefix}.{k}'].astype(np.float64)
  b, n, c = x.shape
  h = _ln(x, w('norm1.weight'), w('norm1.bias'), eps)
  qkv = (h @ w('attn.qkv.weight').T + w('attn.qkv.bias')).reshape(b, n, 3, heads, c // heads).transpose(2, 0, 3, 1, 4)
  q, k, v = qkv
  if f'{prefix}.attn.q_norm.weight' in sd:
    q = _ln(q, w('attn.q_norm.weight'), w('attn.q_norm.bias'), 1e-5)
    k = _ln(k, w('attn.k_norm.weight'), w('attn.k_norm.bias'), 1e-5)
  if pos is not None:
    q, k = _rope(q, pos, base), _rope(k, pos, base)
  logits = q @ k.swapaxes(-1, -2) / np.sqrt(c // heads)
  att = np.exp(logits - logits.max(-1, keepdims=True))
  out = (att / att.sum(-1, keepdims=True)) @ v
  x = x + w('ls1.gamma') * (out.transpose(0, 2, 1, 3).reshape(b, n, c) @ w('attn.proj.weight').T + w('attn.proj.bias'))
  h = _ln(x, w('norm2.weight'), w('norm2.bias'), eps) @ w('mlp.fc1.weight').T + w('mlp.fc1.bias')
  h = 0.5 * h * (1 + scipy.special.erf(h / np.sqrt(2)))
  return x + w('ls2.gamma') * (h @ w('mlp.fc2.weight').T + w('mlp.fc2.bias'))


def numpy_aggregator(sd, cfg: AggregatorConfig, images):
  """images [B,S,3,H,W] in [0,1] (torch layout) -> list of depth [B,S,P,2C] float64."""
  bsz, s, _, hh, ww = images.shape
  p, c, r = cfg.patch_size, cfg.embed_dim, cfg.num_register_tokens
  hp, wp = hh // p, ww // p
  x = ((images - MEAN) / STD).reshape(bsz * s, 3, hp, p, wp, p)
  pe = 'patch_embed.'
  t = np.einsum('nchywx,ocyx->nhwo', x, sd[pe + 'patch_embed.proj.weight']).reshape(bsz * s, hp * wp, c)
  t = t + sd[pe + 'patch_embed.proj.bias']
  pos_embed = np.asarray(interpolate_pos_embed(sd[pe + 'pos_embed'], (hp, wp), (hh, ww)), np.float64)
  t = np.concatenate([np.broadcast_to(sd[pe + 'cls_token'], (bsz * s, 1, c)), t], 1) + pos_embed
  regs = [np.broadcast_to(sd[pe + 'register_tokens'], (bsz * s, r, c))] if r else []
  t = np.concatenate([t[:, :1], *regs, t[:, 1:]], 1)
  for i in range(cfg.dino_depth):
    t = _block(t, sd, f'{pe}blocks.{i}', cfg.dino_num_heads, 1e-6)
  patches = _ln(t, sd[pe + 'norm.weight'], sd[pe + 'norm.bias'], 1e-6)[:, 1 + r:].reshape(bsz, s, hp * wp, c)

  slot = lambda tok: np.stack([tok[0, 0] if f == 0 else tok[0, 1] for f in range(s)])[None].repeat(bsz, 0)
  tokens = np.concatenate([slot(sd['camera_token']), slot(sd['register_token']), patches], 2)
  n_tok = tokens.shape[2]
  yy, xx = np.meshgrid(np.arange(hp), np.arange(wp), indexing='ij')
  pos = np.concatenate([np.zeros((1 + r, 2)), np.stack([yy.ravel(), xx.ravel()], -1) + 1])
  outputs, fi, gi = [], 0, 0
  for _ in range(cfg.depth // cfg.aa_block_size):
    inter = {}
    for kind in cfg.aa_order:
      inter[kind] = []
      for _ in range(cfg.aa_block_size):
        if kind == 'frame':
          y = _block(tokens.reshape(bsz * s, n_tok, c), sd, f'frame_blocks.{fi}', cfg.num_heads, 1e-5, pos,
                     cfg.rope_freq)
          fi += 1
        else:
          y = _block(tokens.reshape(bsz, s * n_tok, c), sd, f'global_blocks.{gi}', cfg.num_heads, 1e-5,
                     np.tile(pos, (s, 1)), cfg.rope_freq)
          gi += 1
        tokens = y.reshape(bsz, s, n_tok, c)
        inter[kind].append(tokens)
    outputs += [np.concatenate([f, g], -1) for f, g in zip(inter['frame'], inter['global'])]
  return outputs


CONFIGS = {
  # aa_block_size 2, 2 registers, batch 2, non-square input from a square native grid (3x5 from 4x4)
  'aa2_b2_r2_nonsquare': (dict(img_size=56, embed_dim=32, depth=4, num_heads=2, num_register_tokens=2,
                               aa_block_size=2, dino_depth=2, dino_num_heads=4), (2, 3, 42, 70)),
  # a single frame, no registers, reversed aa_order, native square grid (pos-embed shortcut), no qk-norm
  's1_r0_global_first': (dict(img_size=28, embed_dim=16, depth=2, num_heads=2, num_register_tokens=0,
                              aa_order=('global', 'frame'), qk_norm=False, rope_freq=50.0, dino_depth=1,
                              dino_num_heads=2), (1, 1, 28, 28)),
}


@pytest.mark.parametrize('name', sorted(CONFIGS))
def test_random_config_matches_numpy_float64(name):
  kw, (b, s, h, w) = CONFIGS[name]
  cfg = AggregatorConfig(patch_embed='custom', **kw)
  rng = np.random.default_rng(len(name))
  sd = random_state_dict(cfg, rng)
  images = rng.integers(0, 256, (b, s, 3, h, w)) / 255.0
  want = numpy_aggregator(sd, cfg, images)
  model = core.convert_module(nnx.eval_shape(lambda: Aggregator(cfg, rngs=nnx.Rngs(0))), sd)
  outs, psi = nnx.jit(lambda m, x: m(x, stacked=True))(
      model, images.transpose(0, 1, 3, 4, 2).astype(np.float32))
  assert int(psi) == 1 + cfg.num_register_tokens and outs.shape[0] == cfg.depth
  for i, (o, ref) in enumerate(zip(outs, want)):
    # float32 vs float64 over a few blocks of O(1) tokens (the fixtures' fp32/fp64 floor is 3.4e-6).
    np.testing.assert_allclose(np.asarray(o), ref, rtol=0, atol=5e-5, err_msg=f'layer {i}')
  # Some layers (repeated, out of order, the blocks between them written into the next kept slot) of the first
  # frames only, stacked (gathered from the scan's buffer): the same numbers as those layers' full outputs.
  layers, frames = (cfg.depth - 2, 0, cfg.depth - 2), max(s - 1, 1)
  some, _ = nnx.jit(lambda m, x: m(x, layers=layers, frames=frames, stacked=True))(
      model, images.transpose(0, 1, 3, 4, 2).astype(np.float32))
  assert len(some) == len(layers)
  for i, o in zip(layers, some):
    np.testing.assert_allclose(np.asarray(o), want[i][:, :frames], rtol=0, atol=5e-5, err_msg=f'layer {i}')


def test_stacked_layers_are_the_scan_buffer():
  """stacked=True returns the scan's layer buffer itself (the jitted call's output is the while loop's result);
  a list of layers is made of slices copied out of it."""
  kw, (b, s, h, w) = CONFIGS[sorted(CONFIGS)[0]]
  graphdef, state = nnx.split(nnx.eval_shape(lambda: Aggregator(AggregatorConfig(patch_embed='custom', **kw),
                                                                rngs=nnx.Rngs(0))))
  images = jax.ShapeDtypeStruct((b, s, h, w, 3), np.float32)
  for stacked in (False, True):
    hlo = jax.jit(lambda st, x: nnx.merge(graphdef, st)(x, stacked=stacked)[0]).lower(state, images).compile().as_text()
    root = next(line for line in hlo[hlo.index('ENTRY'):].splitlines() if 'ROOT' in line)
    assert ('get-tuple-element(%while' in root) == stacked, root
