"""Bad input: each defect raises an error naming the sample and the file, or (skip_bad_samples) is skipped,
counted and logged. Never a silently wrong sample."""

import dataclasses
import logging
import os
import pickle
import shutil

import numpy as np
import pytest
from test_data_synthetic import tiny_cfg

from vggt_occ_jax.data import pipeline, surroundocc, synthetic


@pytest.fixture(scope='module')
def clean(tmp_path_factory):
  cfg = tiny_cfg(tmp_path_factory.mktemp('clean'), num_train=2, num_val=1)
  synthetic.ensure_dataset(cfg, progress=False)
  return cfg


def copy_dataset(cfg, tmp_path, kind):
  """A fresh copy of the dataset ``cfg`` under ``tmp_path`` read as a real root of ``kind``, and its train infos."""
  root = tmp_path / 'root'
  shutil.copytree(cfg.root, root)
  cfg = dataclasses.replace(cfg, root=str(root), kind=kind)
  with open(pipeline.info_path(cfg, 'train'), 'rb') as f:
    data = pickle.load(f)
  return cfg, data


@pytest.fixture
def broken(clean, tmp_path):
  """A fresh copy of the clean dataset (kind 'surroundocc': read as a real root) and its infos."""
  return copy_dataset(clean, tmp_path, 'surroundocc')


def write_infos(cfg, data):
  with open(pipeline.info_path(cfg, 'train'), 'wb') as f:
    pickle.dump(data, f)


def _corrupt_file(path, how):
  if how == 'delete':
    os.remove(path)
  elif how == 'garbage':
    with open(path, 'wb') as f:
      f.write(b'not an image at all' * 10)
  elif how == 'truncate':
    with open(path, 'rb') as f:
      data = f.read()
    with open(path, 'wb') as f:
      f.write(data[:len(data) // 2])
  elif how == 'gray':
    import cv2
    cv2.imwrite(path, np.zeros((8, 8), np.uint8))


def _occ(cfg, data, i=1):
  return os.path.join(cfg.root, data['infos'][i]['occ_path'])


def _set_npy(arr):
  return lambda cfg, data: np.save(_occ(cfg, data), arr)


def _cam(key, value, cam='CAM_BACK'):
  def edit(cfg, data):
    data['infos'][1]['cams'][cam][key] = value
    write_infos(cfg, data)
  return edit


def _fisheye(dist):
  def edit(cfg, data):
    data['infos'][1]['cams']['CAM_BACK'].update(camera_model='fisheye', distortion=dist)
    write_infos(cfg, data)
  return edit


def _drop_cam(cfg, data):
  del data['infos'][1]['cams']['CAM_BACK_LEFT']
  write_infos(cfg, data)


def _image(how):
  return lambda cfg, data: _corrupt_file(os.path.join(cfg.root, data['infos'][1]['cams']['CAM_BACK']['data_path']),
                                         how)


SINGULAR_K = np.diag([100.0, 0.0, 1.0])
CASES = {
  'missing image': (_image('delete'), r'CAM_BACK.*\.jpg: missing image file'),
  'corrupt image': (_image('garbage'), r'CAM_BACK.*\.jpg: cannot decode image'),
  'truncated image': (_image('truncate'), r'CAM_BACK.*\.jpg: truncated JPEG'),
  'one-channel image': (_image('gray'), r'CAM_BACK.*\.jpg: expected an 8-bit 3-channel image'),
  'missing npy': (lambda cfg, data: os.remove(_occ(cfg, data)), r'\.npy: missing occupancy file'),
  'not an npy': (lambda cfg, data: open(_occ(cfg, data), 'wb').write(b'garbage'), r'\.npy: cannot read \.npy'),
  'npy [N,3]': (_set_npy(np.zeros((5, 3), np.int64)), r'\.npy: expected an \[N,4\] array'),
  'npy float': (_set_npy(np.full((2, 4), 0.5)), r'\.npy: non-integer'),
  'label 17': (_set_npy(np.array([[0, 0, 0, 17]])), r'\.npy: 1 labels outside 0\.\.16'),
  'label -1': (_set_npy(np.array([[0, 0, 0, -1]])), r'\.npy: 1 labels outside 0\.\.16'),
  'index outside grid': (_set_npy(np.array([[48, 0, 0, 3]])), r'\.npy: 1 voxel indices outside the grid'),
  'nan intrinsics': (_cam('cam_intrinsic', np.full((3, 3), np.nan)), r'infos_train\.pkl: CAM_BACK: non-finite'),
  'singular intrinsics': (_cam('cam_intrinsic', SINGULAR_K), r'CAM_BACK: singular or malformed intrinsics'),
  'inf translation': (_cam('sensor2lidar_translation', np.array([0, np.inf, 0])), r'CAM_BACK: non-finite'),
  'singular rotation': (_cam('sensor2lidar_rotation', np.zeros((3, 3))), r'CAM_BACK: bad calibration'),
  'scaled rotation': (_cam('sensor2lidar_rotation', 2 * np.eye(3)), r'CAM_BACK: extrinsic rotation is not'),
  'five cameras': (_drop_cam, r'infos_train\.pkl: expected cameras .* frame 0 has'),
  'unknown camera model': (_cam('camera_model', 'orthographic'), r"CAM_BACK: camera_model 'orthographic' is not"),
  'fisheye with 5 coefficients': (_fisheye([0.1, 0, 0, 0, 0]),
                                  r'CAM_BACK: distortion has 5 value\(s\) for a fisheye camera, expected 4'),
  'fisheye without distortion': (_fisheye(None), r'CAM_BACK: distortion has 0 value\(s\) for a fisheye'),
  'pinhole with distortion': (_cam('distortion', [0.1, 0.0, 0.0, 0.0]),
                              r'CAM_BACK: distortion has 4 value\(s\) for a pinhole camera, expected none'),
  'nan distortion': (_fisheye([0.1, np.nan, 0, 0]), r'CAM_BACK: distortion \[0\.1, nan, 0\.0, 0\.0\] is not finite'),
}


@pytest.mark.parametrize('case', CASES)
def test_bad_sample_raises_naming_sample_and_file(broken, case):
  cfg, data = broken
  edit, pattern = CASES[case]
  edit(cfg, data)
  src = pipeline.make_source(cfg, 'train')
  src[0]  # the other sample still loads
  token = data['infos'][1]['token']
  with pytest.raises(surroundocc.SampleError, match=rf"^sample 1 \(token '{token}'\): .*{pattern}"):
    src[1]


def test_skip_bad_samples_counts_and_logs(broken, caplog):
  cfg, data = broken
  _image('garbage')(cfg, data)
  cfg = dataclasses.replace(cfg, skip_bad_samples=True, batch_size=1)
  loader = pipeline.make_loader(cfg, 'train', seed=0, shuffle=False, num_epochs=1, process_index=0,
                                process_count=1)
  with caplog.at_level(logging.WARNING, logger=surroundocc.__name__):
    batches = list(loader)
  assert [int(b['index'][0]) for b in batches] == [0]
  assert any('skipping bad sample (1 skipped so far' in r.message and 'cannot decode image' in r.message
             for r in caplog.records)


def test_skip_is_off_by_default_in_the_loader(broken):
  cfg, data = broken
  _image('delete')(cfg, data)
  assert not cfg.skip_bad_samples
  loader = pipeline.make_loader(cfg, 'train', seed=0, shuffle=False, num_epochs=1, process_index=0,
                                process_count=1)
  with pytest.raises(surroundocc.SampleError, match='missing image file'):
    list(loader)
