"""PA-DA with all stages off == SurroundOcc's SpatialCrossAttention on every occ/sca_*.npz fixture."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import fixture_params, fixtures_dir, occ_fixtures
from flax import nnx

from vggt_occ_jax.geometry.cameras import PinholeCamera
from vggt_occ_jax.models.occ.pada import PADA, load_surroundocc_sca
from vggt_occ_jax.models.precision import Policy


def _setup(path, dtype=jnp.float32):
  d = np.load(path)
  c, heads, points, levels = (int(d[k]) for k in ('embed_dims', 'num_heads', 'num_points', 'num_levels'))
  layer = PADA(c, num_heads=heads, num_levels=levels, num_points=points, stage1=False, stage2=False, stage3=False,
               query_chunk=None, sigma_min='closed_form',
               detach_geometry=True, policy=Policy(dtype, dtype), rngs=nnx.Rngs(0))
  load_surroundocc_sca(layer, {k[len('param__'):]: d[k] for k in d if k.startswith('param__')})
  h_img, w_img = (int(x) for x in d['img_shape_hw'])
  # lidar2img as a pinhole camera with K = I: the exact fp path of SurroundOcc's point_sampling.
  l2i = jnp.asarray(d['lidar2img'], dtype)[None]
  cam = PinholeCamera(jnp.broadcast_to(jnp.eye(3, dtype=dtype), l2i.shape[:2] + (3, 3)), l2i, (h_img, w_img))
  lo, hi = d['pc_range'][:3], d['pc_range'][3:]
  ref = jnp.asarray(d['ref_3d'][:, 0] * (hi - lo) + lo, dtype)  # [1, Q, 3] metric
  value = d['value']  # [N, h*w, bs, C]
  sizes = [tuple(int(x) for x in hw) for hw in d['spatial_shapes']]
  starts = np.cumsum([0] + [h * w for h, w in sizes])
  feats = [jnp.asarray(value[:, s:s + h * w].transpose(2, 0, 1, 3).reshape(value.shape[2], value.shape[0], h, w, c),
                       dtype) for (h, w), s in zip(sizes, starts)]
  return d, layer, cam, ref, feats


def _value_and_grads(layer, query, ref, feats, cam, cot):
  def loss(q, f):
    return jnp.sum(layer(q, ref, f, cam) * cot)
  out = layer(query, ref, feats, cam)
  gq, gf = jax.grad(loss, argnums=(0, 1))(query, feats)
  return out, gq, gf


def _grad_value_layout(gf, d):
  """Feature grads [bs, N, h, w, C] per level -> the fixture's [N, sum hw, bs, C]."""
  return np.concatenate([np.asarray(g).reshape(g.shape[0], g.shape[1], -1, g.shape[-1]).transpose(1, 2, 0, 3)
                         for g in gf], axis=1)


@pytest.mark.parametrize('path', fixture_params(occ_fixtures('sca')))
def test_all_stages_off_is_spatial_cross_attention(path):
  d, layer, cam, ref, feats = _setup(path)
  query, grad_output = jnp.asarray(d['query']), jnp.asarray(d['grad_output'])
  out, gq, gf = nnx.jit(_value_and_grads)(layer, query, ref, feats, cam, grad_output)
  # f32 vs torch f32: f32 rounding of the projection moves sampling locations by ~1e-6 feature px, so both
  # sides sit ~3e-5 from a float64 recomputation at values up to ~10 (1e-5 of the largest magnitude).
  for got, key in [(out, 'output'), (gq, 'grad_query'), (_grad_value_layout(gf, d), 'grad_value')]:
    np.testing.assert_allclose(got, d[key], rtol=1e-5, atol=1e-5 * np.abs(d[key]).max(), err_msg=key)
  # The visibility mask and the count of seeing cameras are SurroundOcc's exactly.
  _, aux = layer(jnp.asarray(d['query']), ref, feats, cam, return_aux=True)
  np.testing.assert_array_equal(np.asarray(aux['mask'])[0], d['volume_mask'][:, 0, :, 0].astype(bool))
  np.testing.assert_array_equal(np.asarray(aux['mask']).sum(1), d['num_cams_seeing'])


@pytest.mark.parametrize('path', fixture_params(occ_fixtures('sca')))
def test_query_chunks_equal_one_pass(path):
  d, layer, cam, ref, feats = _setup(path)
  query = jnp.asarray(d['query'])
  chunked = nnx.jit(lambda m, q, r, f, c: m(q, r, f, c, query_chunk=128))(layer, query, ref, feats, cam)
  np.testing.assert_allclose(chunked, d['output'], rtol=1e-5, atol=1e-5 * np.abs(d['output']).max())  # as above


@pytest.mark.parametrize('path', fixture_params(occ_fixtures('sca')))
def test_rig_cameras_reproduce_point_sampling(path):
  """K and lidar2cam of the real rig (not lidar2img) give SurroundOcc's reference_points_cam and mask."""
  d = np.load(path)
  rig = json.loads((fixtures_dir() / 'occ' / 'nuscenes_rig_demo.json').read_text())
  names = rig['camera_order']
  cam = PinholeCamera(jnp.asarray([rig['cams'][c]['cam2img'] for c in names], jnp.float32),
                      jnp.asarray([rig['cams'][c]['lidar2cam'] for c in names], jnp.float32),
                      tuple(int(x) for x in d['img_shape_hw']))
  lo, hi = d['pc_range'][:3], d['pc_range'][3:]
  uv, _, valid = cam.project(jnp.asarray(d['ref_3d'][0, 0] * (hi - lo) + lo)[None])
  mask = d['volume_mask'][:, 0, :, 0].astype(bool)
  np.testing.assert_array_equal(np.asarray(valid), mask)
  # f32, two different factorisations of lidar2img: agreement to ~1e-6 of the normalised coordinate.
  np.testing.assert_allclose(np.asarray(uv)[mask], d['reference_points_cam'][:, 0, :, 0][mask], atol=2e-6)
