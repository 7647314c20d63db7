"""Checkpoint formats: .safetensors, .pt (plain and {"model": ...}), converted orbax DIR; the verify CLI."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import REPO_ROOT, fixture_params, vggt_aggregator_dirs, vggt_fixture_dirs
from flax import nnx
from safetensors.numpy import load_file, save_file

from vggt_occ_jax.models.vggt import dpt
from vggt_occ_jax.models.vggt import params as core
from vggt_occ_jax.models.vggt.config import AggregatorConfig
from vggt_occ_jax.models.vggt.dinov2 import DinoEncoder, DinoViT
from vggt_occ_jax.models.vggt.params import (
  convert_checkpoint,
  load_aggregator,
  load_from_converted,
  load_from_torch,
  load_weights,
)
from weights_convert import verify

FIXTURES = fixture_params(vggt_aggregator_dirs())


def _params(model):
  return {k: np.asarray(v) for k, v in nnx.to_flat_state(nnx.state(model, nnx.Param))}


def _assert_same_params(a, b):
  pa, pb = _params(a), _params(b)
  assert pa.keys() == pb.keys()
  for k in pa:
    np.testing.assert_array_equal(pa[k], pb[k], err_msg=str(k))


@pytest.mark.parametrize('fixture', FIXTURES)
def test_pt_plain_and_wrapped_load_like_safetensors(fixture, tmp_path):
  cfg = fixture / 'config.json'
  ref = load_aggregator(fixture / 'weights.safetensors', cfg)
  sd = {k: torch.from_numpy(v) for k, v in load_file(fixture / 'weights.safetensors').items()}
  torch.save(sd, tmp_path / 'plain.pt')
  torch.save({'model': sd, 'optimizer': {'state': {}}, 'epoch': 3}, tmp_path / 'train.pt')
  paths = [tmp_path / 'plain.pt', tmp_path / 'train.pt']
  if (fixture / 'weights.pt').exists():  # the fixture's own .pt, where it ships one
    paths.append(fixture / 'weights.pt')
  for path in paths:
    _assert_same_params(load_aggregator(path, cfg), ref)


@pytest.mark.parametrize('fixture', FIXTURES)
def test_orbax_round_trip(fixture, tmp_path):
  cfg = fixture / 'config.json'
  out = convert_checkpoint(fixture / 'weights.safetensors', tmp_path / 'conv', config=cfg)
  ref = load_aggregator(fixture / 'weights.safetensors', cfg)
  _assert_same_params(load_aggregator(out), ref)  # config from DIR/config.json
  vit = load_from_converted(nnx.eval_shape(lambda: DinoViT(AggregatorConfig.from_json(cfg), rngs=nnx.Rngs(0))), out,
                            'aggregator.patch_embed.')
  _assert_same_params(vit, ref.patch_embed)
  for src in (out, fixture / 'weights.safetensors'):  # load_weights: a converted DIR or a torch file
    enc = load_weights(nnx.eval_shape(lambda: DinoEncoder(AggregatorConfig.from_json(cfg), rngs=nnx.Rngs(0))), src,
                       'aggregator.patch_embed.')
    _assert_same_params(enc.patch_embed, ref.patch_embed)
  with pytest.raises(FileExistsError):
    convert_checkpoint(fixture / 'weights.safetensors', out, config=cfg)


@pytest.mark.parametrize('fixture', FIXTURES)
def test_verify_cli(fixture):
  """The CLI as a user runs it (subprocess); ends with max_abs_err=<v>, exit 0 within tolerance."""
  cmd = [sys.executable, '-m', 'weights_convert.verify', '--checkpoint', str(fixture / 'weights.safetensors'),
         '--config', str(fixture / 'config.json'), '--inputs', str(fixture / 'inputs.npz'),
         '--reference', str(fixture / 'outputs.npz')]
  env = dict(os.environ, JAX_PLATFORMS='cpu')
  res = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300)
  assert res.returncode == 0, res.stdout + res.stderr
  lines = res.stdout.strip().splitlines()
  assert lines[-1].startswith('max_abs_err=') and float(lines[-1].split('=')[1]) <= 2e-5
  assert any(line.startswith('layer_00 ') and 'max_rel=' in line for line in lines)


def test_verify_fails_outside_tolerance(capsys):
  fixture = vggt_aggregator_dirs()[0]
  argv = ['--checkpoint', str(fixture / 'weights.safetensors'), '--config', str(fixture / 'config.json'),
          '--inputs', str(fixture / 'inputs.npz'), '--reference', str(fixture / 'outputs.npz'), '--atol', '1e-12']
  assert verify.main(argv) == 1
  assert capsys.readouterr().out.strip().splitlines()[-1].startswith('max_abs_err=')


@pytest.mark.parametrize('dpt_dir', fixture_params(vggt_fixture_dirs(lambda config: 'heads' in config)))
def test_heads_convert_with_the_aggregator(dpt_dir, tmp_path):
  """A checkpoint with aggregator + DPT heads -> one converted DIR; each head loads back unchanged."""
  heads = json.loads((dpt_dir / 'config.json').read_text())['heads']
  dim_in = {kw['dim_in'] for kw in heads.values()}
  agg = next((d for d in vggt_aggregator_dirs()
              if {2 * AggregatorConfig.from_json(d / 'config.json').embed_dim} == dim_in), None)
  if agg is None:
    pytest.fail(f'no aggregator fixture with 2 x embed_dim in {dim_in} under {dpt_dir.parent}', pytrace=False)
  names = [h for h in heads if h in core.HEADS]
  merged = {**load_file(agg / 'weights.safetensors'), **load_file(dpt_dir / 'weights.safetensors')}
  save_file({k: v for k, v in merged.items() if k.split('.')[0] in ('aggregator', *{n.split('.')[0] for n in names})},
            tmp_path / 'vggt.safetensors')
  out = convert_checkpoint(tmp_path / 'vggt.safetensors', tmp_path / 'conv', config=agg / 'config.json',
                           heads=names, head_kwargs=heads)
  for name in names:
    kw = {k: v for k, v in heads[name].items() if k != 'dim_in'}
    make = lambda: dpt.DPTHead(heads[name]['dim_in'], **kw, rngs=nnx.Rngs(0))
    from_dir = load_from_converted(nnx.eval_shape(make), out, name + '.')
    from_file = load_from_torch(nnx.eval_shape(make), dpt_dir / 'weights.safetensors', name + '.')
    _assert_same_params(from_dir, from_file)


def test_safetensors_reader_dtypes_and_bad_headers(tmp_path):
  """torch_io reads F32 / F16 / BF16 tensors itself (no mmap, no torch) as float32, equal to torch's upcast."""
  import safetensors.torch

  from vggt_occ_jax.errors import BadFileError
  from vggt_occ_jax.models.vggt import torch_io

  g = torch.Generator().manual_seed(0)
  sd = {'a.w': torch.randn(3, 5, generator=g), 'a.h': torch.randn(4, generator=g).half(),
        'b.b': torch.randn(2, 3, 2, generator=g).bfloat16()}
  path = tmp_path / 'mixed.safetensors'
  safetensors.torch.save_file(sd, str(path))
  assert torch_io.read_shapes(path) == {k: tuple(v.shape) for k, v in sd.items()}
  got = torch_io.StateDict(path, 'a.')
  assert sorted(got) == ['h', 'w']
  for k, v in {**{f'a.{k}': got[k] for k in got}, 'b.b': torch_io.StateDict(path)['b.b']}.items():
    assert v.dtype == np.float32
    np.testing.assert_array_equal(v, sd[k].float().numpy(), err_msg=k)
  data = path.read_bytes()
  (tmp_path / 'cut.safetensors').write_bytes(data[:-4])  # the last tensor's bytes are short
  with pytest.raises(BadFileError, match='cut.safetensors.*bytes'):
    torch_io.StateDict(tmp_path / 'cut.safetensors')
  (tmp_path / 'odd.safetensors').write_bytes(data.replace(b'"BF16"', b'"Q7"'))
  with pytest.raises(BadFileError, match='odd.safetensors'):
    torch_io.read_shapes(tmp_path / 'odd.safetensors')


@pytest.mark.parametrize('fixture', FIXTURES[:1])
def test_loading_holds_the_params_once(fixture):
  """Host memory of a load (tracemalloc: NumPy and Python buffers) peaks near the params in their own dtypes
  (bf16 frozen weights, about half the float32 file), never at the file's tensors beside them: the float32
  tensors read at once, or a float32 staging copy of the params, would add about the file's size."""
  import tracemalloc

  from vggt_occ_jax.models.precision import Policy

  path = fixture / 'weights.safetensors'
  tracemalloc.start()
  try:
    model = load_aggregator(path, fixture / 'config.json', policy=Policy.named('bfloat16').frozen())
    _, peak = tracemalloc.get_traced_memory()
  finally:
    tracemalloc.stop()
  params, file_bytes = sum(v.nbytes for v in _params(model).values()), path.stat().st_size
  assert params < 0.6 * file_bytes  # most bytes are bf16 weights
  assert peak < params + 0.25 * file_bytes, (peak, params, file_bytes)
