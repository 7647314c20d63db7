"""A PyTorch replica of the official VGGT aggregator (facebookresearch/vggt 44b3afbd), for same-run benchmarks.

The module tree and parameter names equal the official `Aggregator`'s (with its DINOv2 `patch_embed`), so the
official state_dict's `aggregator.*` keys load strictly (`load_state_dict`); the ops follow upstream:
pre-norm blocks (LayerNorm, qkv Linear, per-head q/k LayerNorm, 2D RoPE, F.scaled_dot_product_attention, proj,
LayerScale, fc1-GELU(erf)-fc2 MLP), the DINOv2 ViT with registers (bicubic antialiased pos-embed, registers
after the pos-embed add, final norm, patch tokens kept), camera / register token slots, alternating frame and
global attention. As upstream, the RoPE angles and tables are cast to the tokens' dtype (under torch.autocast
the q / k LayerNorm outputs are bf16, so the angles are rounded to bf16): fp32 and autocast outputs equal the
official ones bit for bit on the fixtures (tests/test_bench_torch_replica.py). Imports torch only (no JAX), so
a benchmark process measures torch alone.

  model = TorchAggregator(AggregatorConfig(...)).eval(); model.load_state_dict(sd)  # sd without 'aggregator.'
  layers = model(images)  # images [B, S, 3, H, W] in [0, 1] -> depth x [B, S, P, 2C]
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from vggt_occ_jax.models.vggt.config import AggregatorConfig

_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class LayerScale(nn.Module):
  def __init__(self, dim: int, init_values: float):
    super().__init__()
    self.gamma = nn.Parameter(torch.full((dim,), init_values))

  def forward(self, x):
    return x * self.gamma


class Mlp(nn.Module):
  def __init__(self, dim: int, hidden: int, bias: bool):
    super().__init__()
    self.fc1, self.act, self.fc2 = nn.Linear(dim, hidden, bias=bias), nn.GELU(), nn.Linear(hidden, dim, bias=bias)

  def forward(self, x):
    return self.fc2(self.act(self.fc1(x)))


def rope_2d(t: torch.Tensor, pos: torch.Tensor, base: float) -> torch.Tensor:
  """t [B, heads, N, hd], pos [B, N, 2] (y, x) -> rotated t: y on the first half of hd, x on the second,
  NeoX half pairing within each half; angles (float32 products) and tables in t's dtype."""
  d = t.shape[-1] // 2
  inv_freq = 1.0 / base ** (torch.arange(0, d, 2, dtype=torch.float32) / d)
  out = []
  for half, p in zip(t.chunk(2, dim=-1), (pos[..., 0], pos[..., 1])):
    ang = p.to(torch.float32)[..., None] * inv_freq  # [B, N, d/2]
    ang = torch.cat([ang, ang], dim=-1)[:, None]  # [B, 1, N, d]
    ang = ang.to(t.dtype)
    cos, sin = ang.cos().to(t.dtype), ang.sin().to(t.dtype)
    a, b = half.chunk(2, dim=-1)
    out.append(half * cos + torch.cat([-b, a], dim=-1) * sin)
  return torch.cat(out, dim=-1)


class Attention(nn.Module):
  def __init__(self, dim: int, heads: int, *, qkv_bias: bool, proj_bias: bool, qk_norm: bool, rope_freq: float):
    super().__init__()
    self.heads, self.rope_freq = heads, rope_freq
    hd = dim // heads
    self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
    self.q_norm = nn.LayerNorm(hd) if qk_norm else nn.Identity()
    self.k_norm = nn.LayerNorm(hd) if qk_norm else nn.Identity()
    self.proj = nn.Linear(dim, dim, bias=proj_bias)

  def forward(self, x, pos=None):
    b, n, c = x.shape
    q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4).unbind(0)
    q, k = self.q_norm(q), self.k_norm(k)
    if pos is not None:
      q, k = rope_2d(q, pos, self.rope_freq), rope_2d(k, pos, self.rope_freq)
    x = F.scaled_dot_product_attention(q, k, v)
    return self.proj(x.transpose(1, 2).reshape(b, n, c))


class Block(nn.Module):
  def __init__(self, dim: int, heads: int, *, mlp_ratio: float, qkv_bias: bool, proj_bias: bool, ffn_bias: bool,
               qk_norm: bool, init_values: float, eps: float, rope_freq: float = 100.0):
    super().__init__()
    self.norm1, self.norm2 = nn.LayerNorm(dim, eps=eps), nn.LayerNorm(dim, eps=eps)
    self.attn = Attention(dim, heads, qkv_bias=qkv_bias, proj_bias=proj_bias, qk_norm=qk_norm, rope_freq=rope_freq)
    self.ls1, self.ls2 = LayerScale(dim, init_values), LayerScale(dim, init_values)
    self.mlp = Mlp(dim, int(dim * mlp_ratio), ffn_bias)

  def forward(self, x, pos=None):
    x = x + self.ls1(self.attn(self.norm1(x), pos))
    return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
  def __init__(self, patch: int, dim: int):
    super().__init__()
    self.proj = nn.Conv2d(3, dim, patch, patch)

  def forward(self, x):
    return self.proj(x).flatten(2).transpose(1, 2)


class DinoViT(nn.Module):
  """DINOv2 ViT with registers -> normalised patch tokens [N, hp*wp, C]."""

  def __init__(self, cfg: AggregatorConfig):
    super().__init__()
    dim, r, grid = cfg.dino_embed_dim, cfg.num_register_tokens, cfg.img_size // cfg.patch_size
    self.patch, self.num_register_tokens = cfg.patch_size, r
    self.patch_embed = PatchEmbed(cfg.patch_size, dim)
    self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
    self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, dim))
    self.register_tokens = nn.Parameter(torch.zeros(1, r, dim)) if r else None
    self.mask_token = nn.Parameter(torch.zeros(1, dim))  # unused at inference, as upstream
    self.blocks = nn.ModuleList(
      Block(dim, cfg.dino_num_heads, mlp_ratio=cfg.dino_mlp_ratio, qkv_bias=cfg.qkv_bias, proj_bias=cfg.proj_bias,
            ffn_bias=cfg.ffn_bias, qk_norm=False, init_values=cfg.dino_init_values, eps=1e-6)
      for _ in range(cfg.dino_depth))
    self.norm = nn.LayerNorm(dim, eps=1e-6)

  def pos_encoding(self, x, h: int, w: int):
    """The pos-embed for an (h, w) image, in x's dtype: the native table when the grid matches and the image is
    square, else the patch part resized by antialiased bicubic in float32."""
    n = self.pos_embed.shape[1] - 1
    hp, wp = h // self.patch, w // self.patch
    if hp * wp == n and h == w:
      return self.pos_embed
    pos = self.pos_embed.float()
    m = math.isqrt(n)
    grid = pos[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, size=(hp, wp), mode='bicubic', antialias=True)
    grid = grid.permute(0, 2, 3, 1).reshape(1, hp * wp, -1)
    return torch.cat([pos[:, :1], grid], dim=1).to(x.dtype)

  def forward(self, images):
    n, _, h, w = images.shape
    x = self.patch_embed(images)
    x = torch.cat([self.cls_token.expand(n, -1, -1), x], dim=1)
    x = x + self.pos_encoding(x, h, w)
    if self.register_tokens is not None:
      x = torch.cat([x[:, :1], self.register_tokens.expand(n, -1, -1), x[:, 1:]], dim=1)
    for blk in self.blocks:
      x = blk(x)
    return self.norm(x)[:, 1 + self.num_register_tokens:]


def _slots(token, b: int, s: int):
  """[1, 2, n, C] -> [B*S, n, C]: slot 0 for frame 0, slot 1 for the others."""
  per_frame = torch.cat([token[:, :1], token[:, 1:].expand(1, s - 1, *token.shape[2:])], dim=1)
  return per_frame.expand(b, s, *token.shape[2:]).reshape(b * s, *token.shape[2:])


class TorchAggregator(nn.Module):
  def __init__(self, cfg: AggregatorConfig):
    super().__init__()
    self.cfg = cfg
    c, r = cfg.embed_dim, cfg.num_register_tokens
    self.patch_embed = DinoViT(cfg)
    self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, c))
    self.register_token = nn.Parameter(torch.zeros(1, 2, r, c))

    def make():
      return Block(c, cfg.num_heads, mlp_ratio=cfg.mlp_ratio, qkv_bias=cfg.qkv_bias, proj_bias=cfg.proj_bias,
                   ffn_bias=cfg.ffn_bias, qk_norm=cfg.qk_norm, init_values=cfg.init_values, eps=1e-5,
                   rope_freq=cfg.rope_freq)

    self.frame_blocks = nn.ModuleList(make() for _ in range(cfg.depth))
    self.global_blocks = nn.ModuleList(make() for _ in range(cfg.depth))
    self.register_buffer('mean', torch.tensor(_MEAN).reshape(1, 1, 3, 1, 1), persistent=False)
    self.register_buffer('std', torch.tensor(_STD).reshape(1, 1, 3, 1, 1), persistent=False)

  def forward(self, images):
    """images [B, S, 3, H, W] in [0, 1] -> depth x [B, S, P, 2C] (frame | global block outputs)."""
    cfg = self.cfg
    b, s, _, h, w = images.shape
    images = ((images - self.mean) / self.std).reshape(b * s, 3, h, w)
    patches = self.patch_embed(images)
    x = torch.cat([_slots(self.camera_token, b, s), _slots(self.register_token, b, s), patches], dim=1)
    p, c = x.shape[1], x.shape[2]
    hp, wp = h // cfg.patch_size, w // cfg.patch_size
    yy, xx = torch.meshgrid(torch.arange(hp), torch.arange(wp), indexing='ij')
    pos = torch.cat([torch.zeros(cfg.patch_start_idx, 2, dtype=torch.long),
                     torch.stack([yy.reshape(-1), xx.reshape(-1)], -1) + 1])
    pos = {'frame': pos.expand(b * s, p, 2), 'global': pos.repeat(s, 1).expand(b, s * p, 2)}
    shape = {'frame': (b * s, p, c), 'global': (b, s * p, c)}
    blocks = {'frame': self.frame_blocks, 'global': self.global_blocks}
    k = cfg.aa_block_size
    outputs = []
    for j in range(cfg.depth // k):
      inter = {}
      for kind in cfg.aa_order:
        x = x.reshape(shape[kind])
        inter[kind] = []
        for i in range(k):
          x = blocks[kind][j * k + i](x, pos[kind])
          inter[kind].append(x.reshape(b, s, p, c))
      outputs += [torch.cat([inter['frame'][i], inter['global'][i]], dim=-1) for i in range(k)]
    return outputs


def load(cfg: AggregatorConfig, state_dict, prefix: str = 'aggregator.') -> TorchAggregator:
  """The replica in eval mode with `state_dict`'s `prefix*` tensors loaded strictly."""
  model = TorchAggregator(cfg).eval()
  model.load_state_dict({k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}, strict=True)
  return model
