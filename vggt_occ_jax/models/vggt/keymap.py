"""Strict torch state_dict -> Flax NNX param mapping, as tables of regex rules.

A `Rule` full-matches a torch key (relative to its component prefix, e.g. "aggregator.") and names the nnx
path it fills (a dotted template expanded with the match, numeric parts become list indices) and the layout
transform. A named group `layer` marks a key of a stacked block chain: it fills row `layer` of a param whose
leading axis is the depth. `apply_rules` checks every key and every target at once (shapes only, so the
same code validates a 5 GB checkpoint abstractly) and raises one `KeyMappingError` listing all missing,
unexpected and mis-shaped keys.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Iterable, Mapping, Sequence

import numpy as np

from vggt_occ_jax.errors import UserError

Path = tuple[str | int, ...]
Transform = Callable[[np.ndarray], np.ndarray]


def identity(a: np.ndarray) -> np.ndarray:
  return a


def linear(a: np.ndarray) -> np.ndarray:
  """torch Linear weight [out, in] -> Flax kernel [in, out]."""
  return a.T


def conv2d(a: np.ndarray) -> np.ndarray:
  """torch Conv2d weight [O, I, kh, kw] -> Flax kernel [kh, kw, I, O]."""
  return a.transpose(2, 3, 1, 0)


@dataclasses.dataclass(frozen=True)
class Rule:
  pattern: str  # full-match regex on the key (prefix removed); optional group (?P<layer>\d+) for stacked chains
  target: str  # dotted nnx path template, expanded with re.Match.expand (\1, \g<name>)
  transform: Transform = identity


class KeyMappingError(UserError, ValueError):
  """Every problem of one conversion, reported together."""

  def __init__(self, missing: Sequence[str], unexpected: Sequence[str], misshaped: Sequence[str]):
    self.missing, self.unexpected, self.misshaped = list(missing), list(unexpected), list(misshaped)
    parts = [f'{len(v)} {name}:\n  ' + '\n  '.join(v) for name, v in
             (('missing', self.missing), ('unexpected', self.unexpected), ('mis-shaped', self.misshaped)) if v]
    super().__init__('state_dict does not match the model:\n' + '\n'.join(parts))


def parse_path(dotted: str) -> Path:
  return tuple(int(p) if p.isdigit() else p for p in dotted.split('.'))


def path_str(path: Path) -> str:
  return '.'.join(str(p) for p in path)


def shape_view(shape: Sequence[int], dtype=np.float32) -> np.ndarray:
  """A zero-byte array of `shape` (broadcast view): transforms run on it to give the converted shape."""
  return np.broadcast_to(np.zeros((), dtype), tuple(shape))


# --- tables --------------------------------------------------------------------------------------------------

def block_rules(chain: str, target: str) -> list[Rule]:
  """Keys `{chain}.N.*` of a stacked Block chain at nnx path `target` (see models/vggt/layers.Block)."""
  c = re.escape(chain)
  rules = []
  for sub in ('norm1', 'norm2', 'attn.q_norm', 'attn.k_norm'):
    rules += [Rule(rf'{c}\.(?P<layer>\d+)\.{re.escape(sub)}\.weight', f'{target}.{sub}.scale'),
              Rule(rf'{c}\.(?P<layer>\d+)\.{re.escape(sub)}\.bias', f'{target}.{sub}.bias')]
  for sub in ('attn.qkv', 'attn.proj', 'mlp.fc1', 'mlp.fc2'):
    rules += [Rule(rf'{c}\.(?P<layer>\d+)\.{re.escape(sub)}\.weight', f'{target}.{sub}.kernel', linear),
              Rule(rf'{c}\.(?P<layer>\d+)\.{re.escape(sub)}\.bias', f'{target}.{sub}.bias')]
  rules += [Rule(rf'{c}\.(?P<layer>\d+)\.(ls[12])\.gamma', rf'{target}.\2.gamma')]
  return rules


def dino_rules(target: str = '') -> list[Rule]:
  """A DINOv2 ViT state_dict (keys as `dinov2_vit*14_reg`) into a `DinoViT` at `target` ("" = the module)."""
  t = f'{target}.' if target else ''
  return [
    Rule(r'(cls_token|pos_embed|register_tokens|mask_token)', rf'{t}\1'),
    Rule(r'patch_embed\.proj\.weight', f'{t}patch_embed.proj.kernel', conv2d),
    Rule(r'patch_embed\.proj\.bias', f'{t}patch_embed.proj.bias'),
    Rule(r'norm\.weight', f'{t}norm.scale'),
    Rule(r'norm\.bias', f'{t}norm.bias'),
    *block_rules('blocks', f'{t}blocks'),
  ]


def aggregator_rules() -> list[Rule]:
  """The `aggregator.*` keys of a VGGT checkpoint (prefix removed) into an `Aggregator`."""
  nested = [Rule('patch_embed\\.' + r.pattern, r.target, r.transform) for r in dino_rules('patch_embed')]
  return [Rule(r'(camera_token|register_token)', r'\1'), *nested,
          *block_rules('frame_blocks', 'frame_blocks'), *block_rules('global_blocks', 'global_blocks')]


# --- engine --------------------------------------------------------------------------------------------------

# Host arrays start on this boundary: jax.device_put then hands them to XLA:CPU without a copy (measured; a
# NumPy allocation, 16-byte aligned, is copied), so a loaded param is never on the host twice.
HOST_ALIGNMENT = 64


def host_array(shape: Sequence[int], dtype) -> np.ndarray:
  """An uninitialised C-contiguous array of `shape` whose data starts on a HOST_ALIGNMENT-byte boundary."""
  dtype = np.dtype(dtype)
  raw = np.empty(int(np.prod(shape)) * dtype.itemsize + HOST_ALIGNMENT, np.uint8)
  start = -raw.ctypes.data % HOST_ALIGNMENT
  return raw[start:start + raw.size - HOST_ALIGNMENT].view(dtype).reshape(shape)


@dataclasses.dataclass
class _Target:
  shape: tuple[int, ...]
  stacked: bool
  sources: dict[int | None, str] = dataclasses.field(default_factory=dict)


def apply_rules(tensors: Mapping[str, object], rules: Iterable[Rule], targets: Mapping[Path, Sequence[int]], *,
                dtypes: Mapping[Path, object] | None = None, shapes_only: bool = False,
                allow_unexpected: bool = False) -> dict[Path, np.ndarray]:
  """Maps `tensors` {key: array (or shape tuple when shapes_only)} onto `targets` {nnx path: shape}.

  Stacked targets (rule with group `layer`) get rows stacked on axis 0. Raises KeyMappingError with every
  missing / unexpected / mis-shaped key. Returns {path: array (host_array)} in `dtypes` {path: dtype} (default
  float32; {} when shapes_only). Each tensor is written into its target as it is read and not kept, so with a
  lazy `tensors` (torch_io.StateDict) the host holds the targets plus one tensor, never the source file.
  """
  rules = [(re.compile(r.pattern), r) for r in rules]
  slots = {p: _Target(tuple(s), stacked=False) for p, s in targets.items()}
  dtypes = dtypes or {}
  unexpected, misshaped, out = [], [], {}
  for key in tensors:
    hit = next(((m, r) for rx, r in rules if (m := rx.fullmatch(key))), None)
    path = parse_path(hit[0].expand(hit[1].target)) if hit else None
    if path not in slots:
      if not allow_unexpected:
        unexpected.append(key if hit is None else f'{key} (-> {path_str(path)}, not in the model)')
      continue
    m, rule = hit
    slot = slots[path]
    layer = m.groupdict().get('layer')
    layer = None if layer is None else int(layer)
    slot.stacked = layer is not None
    value = tensors[key]
    arr = rule.transform(shape_view(value) if shapes_only else np.asarray(value))
    want = slot.shape[1:] if slot.stacked else slot.shape
    if tuple(arr.shape) != want or (slot.stacked and not 0 <= layer < slot.shape[0]):
      misshaped.append(f"{key}: {tuple(arr.shape)} after transform, model wants "
                       f"{want}{f' at row {layer} of {slot.shape[0]}' if slot.stacked else ''}")
      slot.sources[layer] = key  # reported as mis-shaped, not again as missing
      continue
    slot.sources[layer] = key
    if shapes_only:
      continue
    if path not in out:
      out[path] = host_array(slot.shape, dtypes.get(path, np.float32))
    out[path][() if layer is None else layer] = arr
    del value, arr
  missing = []
  for path, slot in slots.items():
    want = set(range(slot.shape[0])) if slot.stacked else {None}
    lost = sorted(want - set(slot.sources), key=lambda i: -1 if i is None else i)
    if lost:
      rows = '' if lost == [None] else f' rows {lost}'
      missing.append(f'{path_str(path)}{rows} {slot.shape}')
  if missing or unexpected or misshaped:
    raise KeyMappingError(missing, unexpected, misshaped)
  return out
