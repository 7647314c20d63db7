"""The label space as config (data.label_space): presets, validation, and the readers of it (losses, viz)."""

import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from configs import label_spaces, synthetic_tiny
from vggt_occ_jax import config, losses
from vggt_occ_jax.viz import bev, colors


def _space(preset):
  return config.from_dict(config.LabelSpaceConfig, preset, 'config.data.label_space')


def test_presets():
  s, o = _space(label_spaces.surroundocc()), _space(label_spaces.occ3d())
  assert (s.num_classes, s.free, s.ignore, s.class_names[1]) == (17, 0, 255, 'barrier')
  assert (o.num_classes, o.free, o.class_names[0], o.class_names[17]) == (18, 17, 'others', 'free')
  assert o.class_names[1:17] == s.class_names[1:] and o.colors[1:17] == s.colors[1:]
  assert o.occupied == tuple(range(17)) and s.occupied == tuple(range(1, 17))
  np.testing.assert_array_equal(colors.class_colors(s)[[0, 1, 16]], [[0, 0, 0], [255, 140, 0], [0, 160, 0]])


@pytest.mark.parametrize('key, value, message', [
  ('free', 18, r'free=18 is not a label in 0\.\.17'),
  ('ignore', 3, r'ignore=3 must be in 18\.\.255'),
  ('num_classes', 17, r'num_classes=17 but 18 class_names'),
  ('name', 'kitti', r"name='kitti' is not one of"),
])
def test_bad_label_space_is_an_error_naming_the_key(key, value, message):
  space = label_spaces.occ3d()
  space[key] = value
  with pytest.raises(config.ConfigError, match=message):
    _space(space)


def test_model_classes_and_data_kind_must_agree_with_the_label_space():
  cfg = synthetic_tiny.get_config()
  cfg.data.label_space = label_spaces.occ3d()  # replaces the group: model.num_classes keeps its 17
  with pytest.raises(config.ConfigError, match=r'config.model.num_classes=17 but .* 18 labels'):
    config.parse(cfg)
  cfg = synthetic_tiny.get_config()
  cfg.data.kind = 'occ3d'
  with pytest.raises(config.ConfigError, match=r"kind='occ3d' reads occ3d labels, but .*name='surroundocc'"):
    config.parse(cfg)
  with pytest.raises(config.ConfigError, match='colors'):
    _space(ml_collections.ConfigDict(dict(label_spaces.surroundocc(), colors=('zz0000',) * 17)))


def test_losses_and_bev_follow_the_free_label():
  """Occ3D labels (free = 17) give the same losses as the same scene in SurroundOcc's labels (free = 0) with the
  logits' class axis permuted to match, at every scale; the BEV draws free as background."""
  rng = np.random.default_rng(0)
  occ_s = rng.choice([0, 0, 0, 1, 4, 16, 255], size=(2, 8, 8, 4)).astype(np.uint8)
  to_occ3d = np.r_[17, np.arange(1, 17)].astype(np.uint8)  # SurroundOcc label -> Occ3D label (no `others`)
  occ_o = np.where(occ_s == 255, 255, to_occ3d[np.minimum(occ_s, 16)]).astype(np.uint8)
  logits_s = [rng.normal(size=(2, 8 // r, 8 // r, 4 // r, 17)).astype(np.float32) for r in (4, 2, 1)]
  # Occ3D logits: class 0 (others) gets a very low logit, the rest is SurroundOcc's with free moved to 17.
  logits_o = [np.concatenate([np.full(l.shape[:-1] + (1,), -30.0, np.float32), l[..., 1:], l[..., :1]], -1)
              for l in logits_s]
  ts, ps = losses.occupancy_loss([jnp.asarray(l) for l in logits_s], jnp.asarray(occ_s),
                                 terms=('ce', 'geo_scal'), label_smoothing=0.0)
  to, po = losses.occupancy_loss([jnp.asarray(l) for l in logits_o], jnp.asarray(occ_o), free=17,
                                 terms=('ce', 'geo_scal'), label_smoothing=0.0)
  np.testing.assert_allclose(float(to), float(ts), rtol=1e-5)
  for r in (2, 4):
    ms = np.asarray(losses.multiscale_labels(jnp.asarray(occ_s), r))
    mo = np.asarray(losses.multiscale_labels(jnp.asarray(occ_o), r, free=17))
    np.testing.assert_array_equal(mo, np.where(ms == 255, 255, to_occ3d[np.minimum(ms, 16)]))
  s, o = _space(label_spaces.surroundocc()), _space(label_spaces.occ3d())
  np.testing.assert_array_equal(bev.bev_image(occ_o[0], o), bev.bev_image(occ_s[0], s))
