"""Command-line tools over `vggt_occ_jax.models.vggt.params`: `python -m weights_convert.convert` (PyTorch VGGT
checkpoint -> converted orbax DIR) and `python -m weights_convert.verify` (a checkpoint against reference
outputs). The library's loading functions live in `vggt_occ_jax.models.vggt.params`."""
