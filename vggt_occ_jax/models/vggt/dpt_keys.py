"""Key table of VGGT's DPTHead: torch state_dict names -> `vggt_occ_jax.models.vggt.dpt.DPTHead` nnx paths.

Format: `keymap.Rule`s (full-match regex -> dotted nnx path template + layout transform), consumed by
`keymap.apply_rules` exactly like the aggregator tables. Keys are relative to the head's prefix (the converter
strips e.g. "depth_head." first) unless `prefix` is given. The nnx tree mirrors torch's module names, so only
the leaf names and layouts change:
  *.weight (Conv2d [O,I,kh,kw])            -> *.kernel [kh,kw,I,O]
  resize_layers.{0,1}.weight (ConvTranspose2d [I,O,k,k]) -> resize_layers.{0,1}.kernel [k,k,I,O]
  norm.weight                              -> norm.scale
  scratch.output_conv2.{0,2}.*             -> scratch.output_conv2.layers.{0,2}.* (nnx.Sequential)
  *.bias                                   -> *.bias
"""

from __future__ import annotations

import re

import numpy as np

from vggt_occ_jax.models.vggt.keymap import Rule, conv2d

# Prefixes of the DPT heads inside a VGGT checkpoint.
VGGT_PREFIXES = ('point_head.', 'depth_head.', 'track_head.feature_extractor.')


def conv_transpose(a: np.ndarray) -> np.ndarray:
  """torch ConvTranspose2d weight [I, O, kh, kw] -> PatchUpsample kernel [kh, kw, I, O]."""
  return a.transpose(2, 3, 0, 1)


def dpt_rules(prefix: str = '') -> list[Rule]:
  """Rules for one DPTHead; `prefix` (e.g. "depth_head.") is prepended to every pattern."""
  p = re.escape(prefix)
  return [
    Rule(rf'{p}norm\.weight', 'norm.scale'),
    Rule(rf'{p}scratch\.output_conv2\.(\d+)\.weight', r'scratch.output_conv2.layers.\1.kernel', conv2d),
    Rule(rf'{p}scratch\.output_conv2\.(\d+)\.bias', r'scratch.output_conv2.layers.\1.bias'),
    Rule(rf'{p}resize_layers\.([01])\.weight', r'resize_layers.\1.kernel', conv_transpose),
    Rule(rf'{p}(projects\.\d+|resize_layers\.3|scratch\.[\w.]+)\.weight', r'\1.kernel', conv2d),
    Rule(rf'{p}((?:norm|projects\.\d+|resize_layers\.\d+|scratch\.[\w.]+))\.bias', r'\1.bias'),
  ]
