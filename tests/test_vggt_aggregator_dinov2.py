"""Per-view DINOv2 encoder (Table-5 ablation): standalone `dinov2_vit*14_reg` keys load, numbers match."""


import numpy as np
import pytest
from conftest import fixture_params, vggt_aggregator_dirs
from flax import nnx
from safetensors.numpy import load_file, save_file

from vggt_occ_jax.models.vggt.config import AggregatorConfig
from vggt_occ_jax.models.vggt.dinov2 import DinoViT
from vggt_occ_jax.models.vggt.params import load_dino_encoder, load_from_torch

PREFIX = 'aggregator.patch_embed.'



@pytest.mark.parametrize('fixture', fixture_params(vggt_aggregator_dirs()))
def test_standalone_dino_checkpoint_loads_and_matches(fixture, tmp_path):
  sd = {k[len(PREFIX):]: v for k, v in load_file(fixture / 'weights.safetensors').items() if k.startswith(PREFIX)}
  save_file(sd, tmp_path / 'dinov2.safetensors')  # a standalone DINOv2 state_dict: no prefix
  cfg = AggregatorConfig.from_json(fixture / 'config.json')
  enc = load_dino_encoder(tmp_path / 'dinov2.safetensors', cfg)
  images = np.load(fixture / 'inputs.npz')['images'].transpose(0, 1, 3, 4, 2)
  (last,), psi = nnx.jit(lambda m, x: m(x, (-1,)))(enc, images)
  b, s, h, w, _ = images.shape
  r = cfg.num_register_tokens
  assert psi == 1 + r
  assert last.shape == (b, s, 1 + r + (h // 14) * (w // 14), cfg.dino_embed_dim)
  dbg = np.load(fixture / 'debug.npz')
  # float32 port vs float32 torch, tokens O(1-10).
  np.testing.assert_allclose(np.asarray(last[:, :, psi:]).reshape(b * s, -1, last.shape[-1]),
                             dbg['dino_x_norm_patchtokens'], rtol=0, atol=2e-5)
  # the same weights through the VGGT checkpoint's prefix, into a bare DinoViT
  vit = load_from_torch(nnx.eval_shape(lambda: DinoViT(cfg, rngs=nnx.Rngs(0))), fixture / 'weights.safetensors',
                        PREFIX)
  np.testing.assert_array_equal(np.asarray(vit.blocks.attn.qkv.kernel[...]),
                                np.asarray(enc.patch_embed.blocks.attn.qkv.kernel[...]))


def test_dino_config_from_shapes():
  shapes = {'cls_token': (1, 1, 1024), 'pos_embed': (1, 1370, 1024), 'register_tokens': (1, 4, 1024),
            'patch_embed.proj.weight': (1024, 3, 14, 14), 'blocks.0.mlp.fc1.weight': (4096, 1024),
            **{f'blocks.{i}.attn.qkv.bias': (3072,) for i in range(24)}}
  cfg = AggregatorConfig.from_dino_shapes(shapes)
  assert (cfg.img_size, cfg.dino_depth, cfg.dino_num_heads, cfg.num_register_tokens) == (518, 24, 16, 4)
