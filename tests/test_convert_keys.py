"""Strict key mapping: the full VGGT-1B key list abstractly, and one error listing every problem."""

import json

import numpy as np
import pytest
from conftest import fixture_params, fixtures_dir, vggt_aggregator_dirs
from flax import nnx
from safetensors.numpy import load_file

from vggt_occ_jax.models.vggt import keymap
from vggt_occ_jax.models.vggt import params as core
from vggt_occ_jax.models.vggt.aggregator import Aggregator, AggregatorConfig
from vggt_occ_jax.models.vggt.keymap import KeyMappingError
from vggt_occ_jax.models.vggt.params import check_keys

FULL = fixtures_dir() / 'vggt' / 'full_vggt_keys.json'


@pytest.fixture(scope='module')
def full_shapes():
  return {k['key']: tuple(k['shape']) for k in json.loads(FULL.read_text())['keys']}


def test_full_vggt_1b_keys_map_abstractly(full_shapes):
  counts_ref = json.loads(FULL.read_text())['param_counts']
  heads = ('point_head', 'depth_head', 'track_head.feature_extractor')
  counts = check_keys(full_shapes, AggregatorConfig.vggt_1b(), heads)
  assert counts['aggregator'] == counts_ref['aggregator'] == 909_112_320
  for h in heads:
    assert counts[h] == counts_ref[h if h != 'track_head.feature_extractor' else
                                   'track_head.feature_extractor (DPTHead feature_only)']
  assert counts['skipped'] == counts_ref['camera_head'] + counts_ref['track_head.tracker']
  assert sum(counts.values()) == counts_ref['state_dict_numel']
  # aggregator only: the heads are skipped deliberately, nothing is left over
  counts = check_keys(full_shapes)
  assert counts['aggregator'] + counts['skipped'] == counts_ref['VGGT_total']


def test_full_keys_unknown_key_is_an_error(full_shapes):
  shapes = dict(full_shapes, **{'aggregator.extra_token': (1, 1024), 'some_new_head.weight': (3,)})
  with pytest.raises(KeyMappingError) as e:
    check_keys(shapes)
  assert set(e.value.unexpected) == {'aggregator.extra_token', 'some_new_head.weight'}


@pytest.mark.parametrize('fixture', fixture_params(vggt_aggregator_dirs()))
def test_strict_error_lists_all_problems(fixture):
  cfg = AggregatorConfig.from_json(fixture / 'config.json')
  sd = {k[len('aggregator.'):]: v for k, v in load_file(fixture / 'weights.safetensors').items()}
  sd.pop('frame_blocks.0.attn.proj.bias')  # dropped
  sd['global_blocks.0.mlp.fc9.weight'] = sd.pop('global_blocks.0.mlp.fc1.weight')  # renamed
  sd['patch_embed.cls_token'] = sd['patch_embed.cls_token'][..., :-1]  # reshaped
  sd['camera_token'] = np.zeros((1, 3, 1, cfg.embed_dim), np.float32)  # reshaped
  model = nnx.eval_shape(lambda: Aggregator(cfg, rngs=nnx.Rngs(0)))
  with pytest.raises(KeyMappingError) as e:
    keymap.apply_rules(sd, keymap.aggregator_rules(), core.param_shapes(model))
  err = e.value
  assert err.unexpected == ['global_blocks.0.mlp.fc9.weight']
  assert [m.split()[0] for m in err.misshaped] == ['camera_token:', 'patch_embed.cls_token:']
  assert sorted(m.split()[0] for m in err.missing) == ['frame_blocks.attn.proj.bias', 'global_blocks.mlp.fc1.kernel']
  assert 'rows [0]' in next(m for m in err.missing if m.startswith('frame_blocks.attn.proj.bias'))
  for text in ('2 missing', '1 unexpected', '2 mis-shaped', 'fc9'):
    assert text in str(err)
