"""Reading PyTorch checkpoints: `.safetensors`, or `.pt`/`.pth`/`.bin` (plain state_dict or {"model": ...}).

torch is imported only for the pickle formats. Tensors come back as float32 NumPy arrays (bf16/fp16 upcast).
"""

from __future__ import annotations

import pathlib
from collections.abc import Mapping

import numpy as np

from vggt_occ_jax.errors import BadFileError

SAFETENSORS = ('.safetensors',)


def _unwrap(obj, path) -> Mapping:
  """A training checkpoint {"model": state_dict, "optimizer": ...} or a plain state_dict -> the state_dict."""
  if isinstance(obj, Mapping) and 'model' in obj and isinstance(obj['model'], Mapping):
    return obj['model']
  if not isinstance(obj, Mapping):
    raise BadFileError(f'{path}: holds a {type(obj).__name__}, not a state_dict')
  return obj


def _checked(path) -> pathlib.Path:
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f'{path}: no such checkpoint file')
  return path


def _load_torch(path: pathlib.Path) -> Mapping:
  import torch  # only here: the .pt path needs torch, nothing else does

  try:
    obj = torch.load(path, map_location='cpu', weights_only=True, mmap=True)
  except Exception as e:  # truncated zip, not a pickle, unsafe pickle: all mean "not a state_dict file"
    raise BadFileError(f'{path}: not a readable PyTorch checkpoint ({type(e).__name__}: {e})') from e
  return _unwrap(obj, path)


def _safetensors(path: pathlib.Path, framework: str):
  from safetensors import safe_open

  try:
    return safe_open(path, framework=framework)
  except Exception as e:  # SafetensorError: bad header / truncated file
    raise BadFileError(f'{path}: not a readable .safetensors file ({e})') from e


def read_shapes(path: str | pathlib.Path) -> dict[str, tuple[int, ...]]:
  """{key: shape} without reading tensor data (safetensors header, or a mmap'ed .pt)."""
  path = _checked(path)
  if path.suffix in SAFETENSORS:
    with _safetensors(path, 'numpy') as f:
      return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
  return {k: tuple(v.shape) for k, v in _load_torch(path).items()}


def read_state_dict(path: str | pathlib.Path, prefix: str = '') -> dict[str, np.ndarray]:
  """{key: float32 array} for the keys starting with `prefix` (kept in the keys)."""
  path = _checked(path)
  if path.suffix in SAFETENSORS:
    with _safetensors(path, 'pt' if _has_bf16(path) else 'numpy') as f:
      try:
        return {k: _to_numpy(f.get_tensor(k)) for k in f.keys() if k.startswith(prefix)}
      except Exception as e:  # a header that promises more bytes than the file holds
        raise BadFileError(f'{path}: truncated or corrupt tensor data ({e})') from e
  return {k: _to_numpy(v) for k, v in _load_torch(path).items() if k.startswith(prefix)}


def _has_bf16(path: pathlib.Path) -> bool:
  import json
  import struct

  try:
    with open(path, 'rb') as f:
      (n,) = struct.unpack('<Q', f.read(8))
      header = json.loads(f.read(n))
  except (struct.error, ValueError, UnicodeDecodeError) as e:
    raise BadFileError(f'{path}: not a readable .safetensors file (header: {e})') from e
  return any(isinstance(v, dict) and v.get('dtype') == 'BF16' for v in header.values())


def _to_numpy(t) -> np.ndarray:
  if isinstance(t, np.ndarray):
    return t.astype(np.float32, copy=False)
  return t.detach().float().cpu().numpy()
