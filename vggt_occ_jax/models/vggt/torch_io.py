"""Reading PyTorch checkpoints: `.safetensors`, or `.pt`/`.pth`/`.bin` (plain state_dict or {"model": ...}).

torch is imported only for the pickle formats. Tensors come back one at a time (`StateDict`) as float32 NumPy
arrays (bf16/fp16 upcast).
"""

from __future__ import annotations

import json
import math
import pathlib
import struct
from collections.abc import Mapping

import jax.numpy as jnp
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


# safetensors dtype names -> NumPy (bf16 as jnp.bfloat16, the ml_dtypes type).
_SAFETENSORS_DTYPES = {'F64': np.float64, 'F32': np.float32, 'F16': np.float16, 'BF16': jnp.bfloat16,
                       'I64': np.int64, 'I32': np.int32, 'I16': np.int16, 'I8': np.int8, 'U8': np.uint8,
                       'BOOL': np.bool_}


def _safetensors_index(path: pathlib.Path) -> dict[str, tuple[np.dtype, tuple[int, ...], int, int]]:
  """{key: (dtype, shape, first byte, end byte)} of a .safetensors file, from its header (offsets absolute).

  Read here rather than through safetensors.safe_open, which memory-maps the file: every page a load touches
  would stay resident (and count in the process's RSS) until the handle is gone, beside the converted params.
  A header that is not JSON, names an unknown dtype, or promises bytes the file does not hold is a BadFileError.
  """
  size = path.stat().st_size
  try:
    with open(path, 'rb') as f:
      (n,) = struct.unpack('<Q', f.read(8))
      if n > size - 8:
        raise ValueError(f'header of {n} bytes in a file of {size}')
      header = json.loads(f.read(n))
    index = {}
    for key, v in header.items():
      if key == '__metadata__':
        continue
      dtype, shape, (start, end) = np.dtype(_SAFETENSORS_DTYPES[v['dtype']]), tuple(v['shape']), v['data_offsets']
      if end - start != dtype.itemsize * math.prod(shape) or 8 + n + end > size:
        raise ValueError(f'{key!r}: bytes {start}..{end} do not hold {v["dtype"]} {list(shape)} in a file of {size}')
      index[key] = (dtype, shape, 8 + n + start, 8 + n + end)
  except (struct.error, ValueError, UnicodeDecodeError, KeyError, TypeError) as e:
    raise BadFileError(f'{path}: not a readable .safetensors file (header: {e})') from e
  return index


def _read_safetensor(path: pathlib.Path, entry) -> np.ndarray:
  dtype, shape, start, end = entry
  with open(path, 'rb') as f:
    f.seek(start)
    data = f.read(end - start)
  if len(data) != end - start:
    raise ValueError(f'{len(data)} of {end - start} bytes')
  return np.frombuffer(data, dtype).reshape(shape)


def read_shapes(path: str | pathlib.Path) -> dict[str, tuple[int, ...]]:
  """{key: shape} without reading tensor data (safetensors header, or a mmap'ed .pt)."""
  path = _checked(path)
  if path.suffix in SAFETENSORS:
    return {k: v[1] for k, v in _safetensors_index(path).items()}
  return {k: tuple(v.shape) for k, v in _load_torch(path).items()}


class StateDict(Mapping):
  """The tensors of a checkpoint file whose keys start with `prefix`, keyed without it, each read from the file
  when accessed (a float32 NumPy array): a pass over ``items()`` holds one tensor at a time, never the file.

  A truncated or corrupt tensor is a BadFileError naming the file and the key.
  """

  def __init__(self, path: str | pathlib.Path, prefix: str = ''):
    self.path, self.prefix = _checked(path), prefix
    if self.path.suffix in SAFETENSORS:
      index = _safetensors_index(self.path)
      self._read, keys = (lambda key: _read_safetensor(self.path, index[key])), index.keys()
    else:
      tensors = _load_torch(self.path)  # memory-mapped: a tensor's bytes are read when it is converted
      self._read, keys = tensors.__getitem__, tensors.keys()
    self._full = {k[len(prefix):]: k for k in keys if k.startswith(prefix)}

  def __getitem__(self, key: str) -> np.ndarray:
    full = self._full[key]
    try:
      return _to_numpy(self._read(full))
    except Exception as e:  # a header that promises more bytes than the file holds
      raise BadFileError(f'{self.path}: truncated or corrupt tensor data at {full!r} ({e})') from e

  def __iter__(self):
    return iter(self._full)

  def __len__(self) -> int:
    return len(self._full)


def _to_numpy(t) -> np.ndarray:
  if isinstance(t, np.ndarray):
    return t.astype(np.float32, copy=False)
  return t.detach().float().cpu().numpy()
