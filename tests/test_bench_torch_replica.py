"""bench/torch_aggregator.py (the PyTorch replica the benchmarks time) against the official outputs.

fp32 on every aggregator fixture to 1e-5; under torch.autocast('cpu', bfloat16), on every fixture with an
autocast file, to a tenth of autocast's own error against fp32 (both run the same bf16 ops; measured: equal
bit for bit).
"""

import sys

import numpy as np
import pytest
from conftest import REPO_ROOT, find, fixture_params, vggt_aggregator_dirs

from vggt_occ_jax.models.vggt.config import AggregatorConfig

torch = pytest.importorskip('torch')
safetensors_torch = pytest.importorskip('safetensors.torch')
sys.path.insert(0, str(REPO_ROOT / 'bench'))
import torch_aggregator  # noqa: E402


def _run(d, autocast: bool):
  model = torch_aggregator.load(AggregatorConfig.from_json(d / 'config.json'),
                                safetensors_torch.load_file(d / 'weights.safetensors'))
  images = torch.from_numpy(np.load(d / 'inputs.npz')['images'])
  with torch.inference_mode(), torch.autocast('cpu', torch.bfloat16, enabled=autocast):
    return [o.float().numpy() for o in model(images)]


@pytest.mark.parametrize('d', fixture_params(vggt_aggregator_dirs(), ids=lambda p: p.name))
def test_fp32_matches_official(d):
  ref = np.load(d / 'outputs.npz')
  outs = _run(d, autocast=False)
  names = sorted(k for k in ref.files if k.startswith('layer_'))
  assert len(outs) == len(names)
  for name, out in zip(names, outs):
    np.testing.assert_allclose(out, ref[name], rtol=0, atol=1e-5, err_msg=name)


@pytest.mark.parametrize('path', fixture_params(find('vggt/*/outputs_autocast_bf16.npz'), ids=lambda p: p.parent.name))
def test_autocast_matches_official_autocast(path):
  ref, autocast = np.load(path.parent / 'outputs.npz'), np.load(path)
  outs = _run(path.parent, autocast=True)
  for i, out in enumerate(outs):
    name = f'layer_{i:02d}'
    tol = 0.1 * np.abs(autocast[name] - ref[name]).max()
    np.testing.assert_allclose(out, autocast[name], rtol=0, atol=tol, err_msg=name)
