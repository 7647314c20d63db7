"""VGGT's DPT head (vggt/heads/dpt_head.py) as Flax NNX modules, channel-last, and its feature pyramid.

Data flow for images of H x W (hp, wp = H // 14, W // 14), all frames of all sequences at once ([B*S, ...]):
  tokens[layer][:, :, patch_start_idx:] -> shared LayerNorm(2C, eps 1e-5) -> [B*S, hp, wp, 2C]
  -> projects[i] (1x1 conv) (+ UV pos-embed) -> resize_layers[i]:
     0: ConvTranspose k4 s4 (4hp), 1: ConvTranspose k2 s2 (2hp), 2: identity (hp), 3: Conv k3 s2 pad 1 (ceil(hp/2))
  -> scratch.layer{1..4}_rn (3x3, no bias) -> refinenet4 (to the size of level 3) -> refinenet3 -> refinenet2
  -> refinenet1 (x2) -> output_conv1 -> bilinear (align_corners) to (hp*14/down_ratio, wp*14/down_ratio)
  (+ pos-embed) -> feature_only: features; else output_conv2 and the activations.

Token indexing (`tokens` argument of `__call__` / `pyramid`): either the FULL per-layer list of the aggregator
(a Sequence indexed by layer number, as upstream: entry `intermediate_layer_idx[i]` feeds level i), or a
Mapping {layer number: [B,S,P,2C]} holding at least the consumed layers, e.g.
`dict(zip(layers, aggregator(images, layers)[0]))` when the aggregator returned only the consumed layers.
A shorter Sequence is an error (not silently re-aligned).

Precision (`precision.Policy`, torch autocast's): the shared LayerNorm in the float dtype; every conv with
compute-dtype operands and float accumulation, its result in the compute dtype; the UV pos-embed added in
the float dtype (a bf16 map plus the float32 table is float32 in torch too); ReLU / sums on conv results in
their dtype; bilinear resizes computed in float and returned in their input's dtype; activations in float32.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vggt_occ_jax.models import linear as linear_lib
from vggt_occ_jax.models.precision import Policy
from vggt_occ_jax.models.vggt.layers import TORCH_LINEAR_INIT

_ACTIVATIONS = {
  'inv_log': lambda x: jnp.sign(x) * jnp.expm1(jnp.abs(x)),
  'exp': jnp.exp,
  'relu': jax.nn.relu,
  'sigmoid': jax.nn.sigmoid,
  'linear': lambda x: x,
}
_CONF_ACTIVATIONS = {'expp1': lambda c: 1 + jnp.exp(c), 'expp0': jnp.exp, 'sigmoid': jax.nn.sigmoid}


# --- static helpers (numpy at trace time) ---------------------------------------------------------------------

def uv_pos_embed(h: int, w: int, dim: int, aspect_ratio: float, ratio: float = 0.1) -> np.ndarray:
  """VGGT's UV sin-cos embedding [h, w, dim] float32 (create_uv_grid + position_grid_to_embed, omega_0 100).

  u, v grids in float32 spanning +-(ar/diag)(w-1)/w and +-(1/diag)(h-1)/h; sin/cos in float64, cast to float32;
  channels [sin(u w), cos(u w), sin(v w), cos(v w)] with w_k = 100^(-k/(dim/4)); times `ratio`.
  """
  diag = (aspect_ratio**2 + 1.0) ** 0.5
  span_x, span_y = aspect_ratio / diag, 1.0 / diag
  u = np.linspace(-span_x * (w - 1) / w, span_x * (w - 1) / w, w).astype(np.float32)
  v = np.linspace(-span_y * (h - 1) / h, span_y * (h - 1) / h, h).astype(np.float32)
  quarter = dim // 4
  omega = 1.0 / 100.0 ** (np.arange(quarter, dtype=np.float64) / quarter)

  def emb(p):  # [n] -> [n, 2*quarter]
    a = p.astype(np.float64)[:, None] * omega[None]
    return np.concatenate([np.sin(a), np.cos(a)], axis=-1).astype(np.float32)

  grid = np.concatenate([np.broadcast_to(emb(u)[None], (h, w, 2 * quarter)),
                         np.broadcast_to(emb(v)[:, None], (h, w, 2 * quarter))], axis=-1)
  return (grid * np.float32(ratio)).astype(np.float32)


def _align_corners_taps(n_in: int, n_out: int):
  """Source indices i0, i1 and weight of i1 (float32) of torch's bilinear align_corners=True along one axis."""
  scale = np.float32((n_in - 1) / (n_out - 1)) if n_out > 1 else np.float32(0)
  src = scale * np.arange(n_out, dtype=np.float32)
  i0 = np.floor(src).astype(np.int32)
  i1 = np.minimum(i0 + 1, n_in - 1)
  return i0, i1, (src - i0).astype(np.float32)


def resize_bilinear_align_corners(x: jax.Array, size: tuple[int, int]) -> jax.Array:
  """[N, h, w, C] -> [N, *size, C], F.interpolate(mode='bilinear', align_corners=True) (width, then height).

  Computed in at least float32, returned in x's dtype.
  """
  dtype = x.dtype
  x = x.astype(jnp.promote_types(dtype, jnp.float32))
  for axis, n_out in ((2, size[1]), (1, size[0])):
    n_in = x.shape[axis]
    if n_in == n_out:
      continue
    i0, i1, lam = _align_corners_taps(n_in, n_out)
    shape = [1] * x.ndim
    shape[axis] = n_out
    lam = jnp.asarray(lam.reshape(shape), x.dtype)
    x = jnp.take(x, i0, axis=axis) * (1 - lam) + jnp.take(x, i1, axis=axis) * lam
  return x.astype(dtype)


# --- layers ---------------------------------------------------------------------------------------------------

def _conv(cin, cout, k, *, bias=True, stride=1, policy: Policy, rngs):
  """torch Conv2d(k, stride, padding k//2) in NHWC (symmetric padding, so stride 2 matches torch)."""
  pad = k // 2
  return linear_lib.Conv(cin, cout, (k, k), (stride, stride), padding=((pad, pad), (pad, pad)), use_bias=bias,
                         kernel_init=TORCH_LINEAR_INIT, policy=policy, rngs=rngs)


class Identity(nnx.Module):
  def __call__(self, x):
    return x


class PatchUpsample(nnx.Module):
  """torch ConvTranspose2d(k, stride=k, padding=0) as an einsum + depth-to-space; kernel [k, k, I, O]."""

  def __init__(self, cin: int, cout: int, k: int, *, policy: Policy, rngs: nnx.Rngs):
    self.k, self.policy = k, policy
    self.kernel = nnx.Param(TORCH_LINEAR_INIT(rngs.params(), (k, k, cin, cout), policy.weight_dtype))
    self.bias = nnx.Param(jnp.zeros((cout,), policy.weight_dtype))

  def __call__(self, x: jax.Array) -> jax.Array:  # [N, h, w, I] -> [N, k*h, k*w, O] in the compute dtype
    n, h, w, _ = x.shape
    cast = self.policy.cast
    y = jnp.einsum('nhwc,ijco->nhiwjo', cast(x), cast(self.kernel[...]),
                   preferred_element_type=self.policy.float_dtype)
    return cast(y.reshape(n, h * self.k, w * self.k, -1) + cast(self.bias[...]))


class ResidualConvUnit(nnx.Module):
  """conv2(relu(conv1(relu(x)))) + relu(x): upstream's in-place ReLU also rewrites the skip input."""

  def __init__(self, features: int, *, policy: Policy, rngs: nnx.Rngs):
    self.conv1 = _conv(features, features, 3, policy=policy, rngs=rngs)
    self.conv2 = _conv(features, features, 3, policy=policy, rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    x = jax.nn.relu(x)
    return self.conv2(jax.nn.relu(self.conv1(x))) + x


class FeatureFusionBlock(nnx.Module):
  """out_conv(resize(RCU2(x0 + RCU1(x1)))), bilinear align_corners to `size` (default int(2h), int(2w))."""

  def __init__(self, features: int, *, has_residual: bool = True, policy: Policy, rngs: nnx.Rngs):
    self.resConfUnit1 = ResidualConvUnit(features, policy=policy, rngs=rngs) if has_residual else None
    self.resConfUnit2 = ResidualConvUnit(features, policy=policy, rngs=rngs)
    self.out_conv = _conv(features, features, 1, policy=policy, rngs=rngs)

  def __call__(self, x: jax.Array, skip: jax.Array | None = None, size: tuple[int, int] | None = None):
    if skip is not None:
      x = x + self.resConfUnit1(skip)
    x = self.resConfUnit2(x)
    size = size or (int(x.shape[1] * 2), int(x.shape[2] * 2))
    return self.out_conv(resize_bilinear_align_corners(x, size))


class Scratch(nnx.Module):
  """DPT's `scratch`: the layer*_rn convs, the four fusion blocks and output_conv1 (+ output_conv2)."""

  def __init__(self, out_channels, features: int, *, feature_only: bool, output_dim: int, policy: Policy,
               rngs: nnx.Rngs):
    for i, c in enumerate(out_channels, start=1):
      setattr(self, f'layer{i}_rn', _conv(c, features, 3, bias=False, policy=policy, rngs=rngs))
    for i in range(1, 5):
      setattr(self, f'refinenet{i}', FeatureFusionBlock(features, has_residual=i != 4, policy=policy, rngs=rngs))
    conv1_out = features if feature_only else features // 2
    self.output_conv1 = _conv(features, conv1_out, 3, policy=policy, rngs=rngs)
    self.output_conv2 = None if feature_only else nnx.Sequential(
      _conv(conv1_out, 32, 3, policy=policy, rngs=rngs), jax.nn.relu,
      _conv(32, output_dim, 1, policy=policy, rngs=rngs))


# --- the head -------------------------------------------------------------------------------------------------

class DPTHead(nnx.Module):
  """VGGT DPTHead (channel-last). Dtypes from `policy` (see the module docstring).

  `__call__(tokens, image_hw, patch_start_idx)`:
    feature_only: [B, S, H/down_ratio, W/down_ratio, features]
    else: (preds [B, S, H, W, output_dim - 1], conf [B, S, H, W]) after `activation` / `conf_activation`.
  `pyramid(...)`: [layer4_rn, refinenet4, refinenet3, refinenet2] outputs, each [B, S, h_l, w_l, features],
    coarse to fine (strides 28, 14, 7, 3.5 px; 14x24, 27x48, 54x96, 108x192 at 378x672).
  See the module docstring for how `tokens` is indexed.
  """

  def __init__(self, dim_in: int, *, patch_size: int = 14, features: int = 256,
               out_channels: Sequence[int] = (256, 512, 1024, 1024),
               intermediate_layer_idx: Sequence[int] = (4, 11, 17, 23), output_dim: int = 4,
               activation: str = 'inv_log', conf_activation: str = 'expp1', pos_embed: bool = True,
               feature_only: bool = False, down_ratio: int = 1, policy: Policy = Policy(), rngs: nnx.Rngs):
    if not feature_only and (activation not in _ACTIVATIONS or conf_activation not in _CONF_ACTIVATIONS):
      raise ValueError(f'unsupported activation {activation!r} / {conf_activation!r}')
    self.patch_size, self.down_ratio, self.policy = patch_size, down_ratio, policy
    self.intermediate_layer_idx = tuple(intermediate_layer_idx)
    self.activation, self.conf_activation = activation, conf_activation
    self.pos_embed, self.feature_only = pos_embed, feature_only
    oc = tuple(out_channels)
    self.norm = policy.layer_norm(dim_in, epsilon=1e-5, rngs=rngs)
    self.projects = nnx.List([_conv(dim_in, c, 1, policy=policy, rngs=rngs) for c in oc])
    self.resize_layers = nnx.List([
      PatchUpsample(oc[0], oc[0], 4, policy=policy, rngs=rngs),
      PatchUpsample(oc[1], oc[1], 2, policy=policy, rngs=rngs),
      Identity(),
      _conv(oc[3], oc[3], 3, stride=2, policy=policy, rngs=rngs),
    ])
    self.scratch = Scratch(oc, features, feature_only=feature_only, output_dim=output_dim, policy=policy, rngs=rngs)

  def _add_pos_embed(self, x: jax.Array, image_hw: tuple[int, int]) -> jax.Array:
    if not self.pos_embed:
      return x
    _, h, w, c = x.shape
    return self.policy.to_float(x) + jnp.asarray(uv_pos_embed(h, w, c, image_hw[1] / image_hw[0]))

  def _select(self, tokens, i: int) -> jax.Array:
    layer = self.intermediate_layer_idx[i]
    if isinstance(tokens, Mapping):
      return tokens[layer]
    if not -len(tokens) <= layer < len(tokens):
      raise IndexError(f'tokens has {len(tokens)} layers, level {i} needs layer {layer}: pass the full layer list '
                       'or a {layer: tokens} dict')
    return tokens[layer]

  def _top_down(self, tokens, image_hw, patch_start_idx: int):
    """-> ([layer4_rn, refinenet4, refinenet3, refinenet2] as [B*S, h, w, F], layer1_rn, (B, S))."""
    hp, wp = image_hw[0] // self.patch_size, image_hw[1] // self.patch_size
    levels = []
    for i in range(4):
      x = self._select(tokens, i)[:, :, patch_start_idx:]
      b, s = x.shape[:2]
      x = self.norm(x.reshape(b * s, hp, wp, x.shape[-1]))
      x = self._add_pos_embed(self.projects[i](x), image_hw)
      levels.append(self.resize_layers[i](x))
    sc = self.scratch
    l1, l2, l3, l4 = (getattr(sc, f'layer{i + 1}_rn')(x) for i, x in enumerate(levels))
    r4 = sc.refinenet4(l4, size=l3.shape[1:3])
    r3 = sc.refinenet3(r4, l3, size=l2.shape[1:3])
    r2 = sc.refinenet2(r3, l2, size=l1.shape[1:3])
    return [l4, r4, r3, r2], l1, (b, s)

  def pyramid(self, tokens, image_hw: tuple[int, int], patch_start_idx: int) -> list[jax.Array]:
    """Four levels [B, S, h_l, w_l, features], coarse to fine (layer4_rn before any ReLU, refinenet4, 3, 2)."""
    levels, _, (b, s) = self._top_down(tokens, image_hw, patch_start_idx)
    return [x.reshape(b, s, *x.shape[1:]) for x in levels]

  def __call__(self, tokens, image_hw: tuple[int, int], patch_start_idx: int):
    levels, l1, (b, s) = self._top_down(tokens, image_hw, patch_start_idx)
    x = self.scratch.output_conv1(self.scratch.refinenet1(levels[-1], l1))
    hp, wp = image_hw[0] // self.patch_size, image_hw[1] // self.patch_size
    out_hw = (int(hp * self.patch_size / self.down_ratio), int(wp * self.patch_size / self.down_ratio))
    x = self._add_pos_embed(resize_bilinear_align_corners(x, out_hw), image_hw)
    if self.feature_only:
      return x.reshape(b, s, *x.shape[1:])
    x = self.scratch.output_conv2(x).astype(jnp.float32)
    preds = _ACTIVATIONS[self.activation](x[..., :-1])
    conf = _CONF_ACTIVATIONS[self.conf_activation](x[..., -1])
    return preds.reshape(b, s, *preds.shape[1:]), conf.reshape(b, s, *conf.shape[1:])
