"""The synthetic dataset on disk: scenes rendered through a rig (data.synthetic.rig: 'nuscenes', the six pinhole
cameras of the real rig, or 'fisheye4', four OpenCV fisheyes whose info cameras carry `camera_model` and
`distortion`) and written in the layout of data.label_space.name, so the real loader reads them unchanged:
- 'surroundocc': JPEGs, sparse label .npy in the LiDAR frame, info .pkl (SurroundOcc-nuScenes);
- 'occ3d' (the nuScenes rig only): JPEGs, `gts/<scene>/<token>/labels.npz` in the ego frame over data.pc_range
  (semantics: 0..16 -> the same labels with free 17; mask_camera and mask_lidar by ray marching the labels from
  the six cameras and from the LiDAR, `visibility.py`), info .pkl with `occ_gt_path` (the Occ3D challenge's).
"""

import logging
import multiprocessing
import os
import pickle

import cv2
import numpy as np
import tqdm

from vggt_occ_jax.data import rig, surroundocc
from vggt_occ_jax.data.synthetic import visibility
from vggt_occ_jax.data.synthetic.render import render
from vggt_occ_jax.data.synthetic.scene import make_scene
from vggt_occ_jax.data.synthetic.voxelize import voxelize

OCC3D_FREE = 17  # Occ3D's free label (the generator's labels are 0 free, 1..16)
MASK_RAY_STRIDE = 2  # camera-mask rays: every 2nd pixel of data.image_size in each direction

log = logging.getLogger(__name__)


def cameras(rig_name, image_hw):
  """-> (camera names, K [N,3,3], distortion [N,4] or None (pinhole), cam2lidar [N,4,4]) of a synthetic rig."""
  if rig_name == 'fisheye4':
    k, dist, cam2lidar = rig.fisheye_rig(image_hw)
    return rig.FISHEYE_CAM_NAMES, k, dist, cam2lidar
  k, cam2lidar = rig.rig(image_hw)
  return rig.CAM_NAMES, k, None, cam2lidar


def scene_rng(seed, split, scene_id) -> np.random.Generator:
  """The rng of one scene: its first draws are `make_scene`'s, so tests can rebuild the generator's scene."""
  return np.random.default_rng([seed, 0 if split == 'train' else 1, scene_id])


def scene_samples(args):
  """Generates, renders and writes one scene; returns its info dicts. args = (data_cfg dict, split, scene id)."""
  cfg, split, scene_id, root = args
  syn = cfg['synthetic']
  rng = scene_rng(syn['seed'], split, scene_id)
  frames = syn['frames_per_scene']
  scene = make_scene(rng, frames, syn['max_slope_deg'])
  hw = tuple(cfg['image_size'])
  names, k, dist, cam2lidar = cameras(syn['rig'], hw)
  lidar2ego = rig.pose(rig.LIDAR2EGO_ROTATION, rig.LIDAR2EGO_TRANSLATION)
  yaw0 = rng.uniform(-np.pi, np.pi)
  world2global = rig.pose(rig.matrix_to_quat(_rz(yaw0)), (*rng.uniform(-1000, 1000, 2), 0.0))
  tokens = [f'{split}-{scene_id:05d}-{f:02d}' for f in range(frames)]
  infos = []
  for f in range(frames):
    origin = scene.ego_path[f]
    lidar2world = rig.pose(np.eye(3), origin)
    ego2global = world2global @ lidar2world @ np.linalg.inv(lidar2ego)
    name = f'synthetic-{tokens[f]}'
    if cfg['layout'] == 'occ3d':
      occ_rel = f'gts/{split}-{scene_id:05d}/{tokens[f]}/labels.npz'
      labels = _occ3d_labels(scene, cfg, k, cam2lidar, lidar2ego, lidar2world)
      _write(os.path.join(root, occ_rel), lambda p: np.savez_compressed(p, **labels))
    else:
      occ_rel = f'nuscenes_occ/samples/{name}__LIDAR_TOP.pcd.bin.npy'
      labels = voxelize(scene, cfg['grid_size'], cfg['pc_range'], origin)
      # voxelize writes no noise label, so the ignore value never occurs
      _write(os.path.join(root, occ_rel), lambda p: np.save(p, surroundocc.dense_to_sparse(labels, ignore=255)))
    cams = {}
    for c, cam in enumerate(names):
      img, _, _ = render(scene, k[c], lidar2world @ cam2lidar[c], hw, rng, dist=None if dist is None else dist[c])
      rel = f'samples/{cam}/{name}__{cam}.jpg'
      _write(os.path.join(root, rel), lambda p, img=img: cv2.imwrite(
        p, cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, syn['jpeg_quality']]))
      cam2ego = lidar2ego @ cam2lidar[c]
      cams[cam] = dict(
        data_path=rel, type=cam, sample_data_token=f'{tokens[f]}-{cam}',
        sensor2ego_translation=cam2ego[:3, 3].tolist(),
        sensor2ego_rotation=rig.matrix_to_quat(cam2ego[:3, :3]).tolist(),
        ego2global_translation=ego2global[:3, 3].tolist(),
        ego2global_rotation=rig.matrix_to_quat(ego2global[:3, :3]).tolist(),
        timestamp=0, sensor2lidar_rotation=cam2lidar[c][:3, :3].copy(),
        sensor2lidar_translation=cam2lidar[c][:3, 3].copy(), cam_intrinsic=k[c].copy())
      if dist is not None:
        cams[cam].update(camera_model='fisheye', distortion=dist[c].tolist())
    stamp = (scene_id * 100 + f) * 500_000 + 1_500_000_000_000_000
    for cam in cams.values():
      cam['timestamp'] = stamp
    infos.append(dict(
      lidar_path=f'samples/LIDAR_TOP/{name}__LIDAR_TOP.pcd.bin',
      **{'occ_gt_path' if cfg['layout'] == 'occ3d' else 'occ_path': occ_rel}, token=tokens[f],
      prev=tokens[f - 1] if f else '', next=tokens[f + 1] if f + 1 < frames else '', can_bus=np.zeros(18),
      frame_idx=f, sweeps=[], scene_token=f'{split}-{scene_id:05d}', timestamp=stamp, lidar_token=f'{tokens[f]}-L',
      lidar2ego_translation=list(rig.LIDAR2EGO_TRANSLATION), lidar2ego_rotation=list(rig.LIDAR2EGO_ROTATION),
      ego2global_translation=ego2global[:3, 3].tolist(),
      ego2global_rotation=rig.matrix_to_quat(ego2global[:3, :3]).tolist(), cams=cams))
  return infos


def _occ3d_labels(scene, cfg, k, cam2lidar, lidar2ego, lidar2world) -> dict:
  """Occ3D labels.npz arrays of one keyframe: the scene voxelised in the ego frame, the visibility masks."""
  grid2world = lidar2world @ np.linalg.inv(lidar2ego)  # the ego frame (level, as the LiDAR)
  yaw = float(np.arctan2(grid2world[1, 0], grid2world[0, 0]))
  labels = voxelize(scene, cfg['grid_size'], cfg['pc_range'], grid2world[:3, 3], yaw)
  occupied = labels != 0
  cam2ego = lidar2ego @ cam2lidar
  mask_camera = visibility.camera_mask(occupied, cfg['pc_range'], k, cam2ego, tuple(cfg['image_size']),
                                       stride=MASK_RAY_STRIDE)
  mask_lidar = visibility.lidar_mask(occupied, cfg['pc_range'], lidar2ego[:3, 3])
  semantics = np.where(occupied, labels, OCC3D_FREE).astype(np.uint8)
  return dict(semantics=semantics, mask_lidar=mask_lidar, mask_camera=mask_camera)


def _rz(a):
  return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def _write(path, fn):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  fn(path)


def plain_config(data_cfg) -> dict:
  """The generation-relevant part of data_cfg as plain python (picklable, comparable)."""
  syn = data_cfg.synthetic
  return dict(image_size=tuple(data_cfg.image_size), grid_size=tuple(data_cfg.grid_size),
              pc_range=tuple(float(v) for v in data_cfg.pc_range), layout=data_cfg.label_space.name,
              synthetic=dict(num_train=int(syn.num_train), num_val=int(syn.num_val), seed=int(syn.seed),
                             frames_per_scene=syn.frames_per_scene, max_slope_deg=syn.max_slope_deg,
                             jpeg_quality=syn.jpeg_quality, rig=syn.rig))


def _info_files(data_cfg, root):
  return {split: os.path.join(root, os.path.basename(data_cfg.train_info if split == 'train' else data_cfg.val_info))
          for split in ('train', 'val')}


def generate_dataset(data_cfg, root, progress=True, workers=None) -> dict:
  """Writes the synthetic dataset of data_cfg into root; returns {split: info path}.

  Deterministic by data.synthetic.seed: scene i of a split uses rng([seed, split, i]) whatever the worker count.
  The info .pkl files are written last (atomically), so their presence marks a complete dataset.
  """
  cfg = plain_config(data_cfg)
  syn = cfg['synthetic']
  frames = syn['frames_per_scene']
  jobs = []
  for split, n in (('train', syn['num_train']), ('val', syn['num_val'])):
    jobs += [(cfg, split, i, root) for i in range(-(-n // frames))]
  workers = workers or min(os.cpu_count() or 1, data_cfg.synthetic.workers)
  bar = tqdm.tqdm(total=len(jobs), desc=f'synthetic scenes -> {root}', unit='scene', disable=not progress)
  results = {}
  if workers > 1 and len(jobs) > 1:
    with multiprocessing.get_context('spawn').Pool(workers) as pool:
      for job, infos in zip(jobs, pool.imap(scene_samples, jobs)):
        results[job[1:3]] = infos
        bar.update()
  else:
    for job in jobs:
      results[job[1:3]] = scene_samples(job)
      bar.update()
  bar.close()
  paths = _info_files(data_cfg, root)
  for split, n in (('train', syn['num_train']), ('val', syn['num_val'])):
    infos = [i for (s, _), v in sorted(results.items()) if s == split for i in v][:n]
    tmp = paths[split] + '.tmp'
    with open(tmp, 'wb') as f:
      pickle.dump(dict(infos=infos, metadata=dict(version='synthetic', config=cfg)), f, protocol=4)
    os.replace(tmp, paths[split])
  return paths


def ensure_dataset(data_cfg, progress=True) -> dict:
  """Generates the synthetic dataset at data.root unless an identical one (same config) is already there."""
  paths = _info_files(data_cfg, data_cfg.root)
  want = plain_config(data_cfg)
  try:
    ok = all(_metadata(p).get('config') == want for p in paths.values())
  except (OSError, EOFError, pickle.UnpicklingError, KeyError):
    ok = False
  if not ok:
    log.info('generating the synthetic dataset in %s', data_cfg.root)
    generate_dataset(data_cfg, data_cfg.root, progress=progress)
  return paths


def _metadata(path):
  with open(path, 'rb') as f:
    return pickle.load(f)['metadata']
