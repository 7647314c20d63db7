"""PyTorch VGGT / DINOv2 checkpoints -> Flax NNX (strict key tables, orbax output, verify tool)."""

from weights_convert.core import check_keys, convert_checkpoint, load_aggregator, load_dino_encoder, load_into
from weights_convert.keymap import KeyMappingError

__all__ = ["check_keys", "convert_checkpoint", "load_aggregator", "load_dino_encoder", "load_into", "KeyMappingError"]
