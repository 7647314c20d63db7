"""Parameter counts of VGGT-Occ at the paper config (abstract: nnx.eval_shape, nothing allocated).

Trainable = trainable_filter: neck + decoder (PA-DA inside its cross blocks); the frozen encoder separately.
The DPT neck module mirrors VGGT's depth_head (so its checkpoint loads), but the pyramid only uses layer4_rn and
refinenet4/3/2: the parts it never reads (model.NECK_UNUSED) are frozen, outside the trainable count, and
listed apart.

  python bench/params.py
"""

import json
import resource

import jax
import machine  # bench/machine.py
from flax import nnx

from configs import surroundocc_nuscenes
from vggt_occ_jax import config
from vggt_occ_jax.models.occ.model import NECK_UNUSED, VGGTOcc, neck_part, trainable_filter, unused_neck


def count(tree) -> int:
  return int(sum(x.size for x in jax.tree.leaves(tree)))


def main():
  cfg = config.parse(surroundocc_nuscenes.get_config()).model
  model = nnx.eval_shape(lambda: VGGTOcc(cfg, rngs=nnx.Rngs(0)))
  p = lambda m: count(nnx.state(m, nnx.Param))
  dec = model.decoder
  cross = sum(p(b.attn) for scale, kinds in zip(dec.scales, dec.kinds) for b, k in zip(scale, kinds) if k == 'cross')
  cross_rest = sum(p(b) - p(b.attn) for scale, kinds in zip(dec.scales, dec.kinds)
                   for b, k in zip(scale, kinds) if k == 'cross')
  conv = sum(p(b) for scale, kinds in zip(dec.scales, dec.kinds) for b, k in zip(scale, kinds) if k == 'conv')
  neck = model.neck
  unused = {'.'.join(map(str, q)): count(nnx.state(model, nnx.All(nnx.Param, neck_part(q)))) for q in NECK_UNUSED}
  assert sum(unused.values()) == count(nnx.state(model, nnx.All(nnx.Param, unused_neck)))
  trainable = count(nnx.state(model, trainable_filter(cfg)))
  neck_total = p(neck)
  out = dict(
      bench='params', config='configs/surroundocc_nuscenes.py',
      trainable=trainable, trainable_M=trainable / 1e6,
      neck_unused_frozen_M=sum(unused.values()) / 1e6,
      frozen_encoder=p(model.encoder), frozen_encoder_M=p(model.encoder) / 1e6,
      paper_trainable_M=41.0,
      breakdown_M=dict(
          neck_total=neck_total / 1e6, neck_used_by_pyramid=(neck_total - sum(unused.values())) / 1e6,
          neck_unused={k: v / 1e6 for k, v in unused.items()},
          decoder_total=p(dec) / 1e6, pada_x3=cross / 1e6, cross_norm_ffn=cross_rest / 1e6, conv_blocks=conv / 1e6,
          patch_splits=p(dec.splits) / 1e6, fusions=p(dec.fusions) / 1e6, heads=p(dec.heads) / 1e6,
          embed_S0=dec.embed.size / 1e6, feat_proj=p(dec.feat_proj) / 1e6),
      machine=machine.describe(),
      peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
  )
  print(json.dumps(out, indent=1))


if __name__ == '__main__':
  main()
