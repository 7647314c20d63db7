"""3D views of a voxel grid: surface extraction, the painter's order of the PNG, and the HTML viewer drawn by
headless Chromium (skipped, with the reason, only where no chromium is installed; .ci/run installs it)."""

import os
import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from vggt_occ_jax.viz import voxels3d

FREE, IGNORE = 0, 255
COLORS = np.array([[0, 0, 0], [230, 30, 30], [30, 160, 30], [40, 60, 230]], np.uint8)
NAMES = ('free', 'red', 'green', 'blue')
VS = (0.5, 0.5, 0.5)


def _grid():
  g = np.zeros((6, 6, 3), np.uint8)
  g[:, :, 0] = 2  # a ground layer
  g[2:4, 2:4, 1:3] = 1  # a 2x2x2 block on it
  g[5, 5, 1] = 3
  g[0, 0, 1] = IGNORE  # neither drawn nor hiding anything
  return g


def test_surface_voxels():
  g = np.zeros((3, 3, 3), np.uint8)
  g[...] = 1
  g[1, 1, 1] = 2
  idx, cls, exposed = voxels3d.surface_voxels(g, FREE, IGNORE)
  assert len(idx) == 26 and 2 not in cls  # the centre voxel is enclosed
  corner = np.flatnonzero((idx == 0).all(1))[0]
  np.testing.assert_array_equal(exposed[corner], [1, 0, 1, 0, 1, 0])  # -x, -y, -z faces on the border
  g[1, 1, 2] = IGNORE  # an ignore neighbour exposes the centre's +z face
  idx, cls, exposed = voxels3d.surface_voxels(g, FREE, IGNORE)
  centre = np.flatnonzero((idx == 1).all(1))[0]
  np.testing.assert_array_equal(exposed[centre], [0, 0, 0, 0, 0, 1])


def _drawn(img):
  return np.any(img != voxels3d.BACKGROUND, -1)


def test_png_painter_order_and_shading():
  """Where two voxels overlap on screen the nearer one shows, whichever order they are listed in."""
  near = np.zeros((4, 4, 3), np.uint8)
  far = near.copy()
  near[1, 1, 0] = 1
  # Diagonally behind the near voxel (the default view looks from -x, -y, above): they overlap on screen.
  far[2, 2, 0] = 3
  kw = dict(free=FREE, ignore=IGNORE, size=300)
  a, b = voxels3d.render_png(near, VS, COLORS, **kw), voxels3d.render_png(far, VS, COLORS, **kw)
  both = voxels3d.render_png(np.maximum(near, far), VS, COLORS, **kw)
  empty = voxels3d.render_png(np.zeros_like(near), VS, COLORS, **kw)  # the bounding box only
  ka, kb = _drawn(a) & ~_drawn(empty), _drawn(b) & ~_drawn(empty)
  overlap = ka & kb
  assert overlap.sum() > 20
  np.testing.assert_array_equal(both[overlap], a[overlap])
  # Three faces of one voxel face the viewer, in three shades of its colour (+z the brightest).
  shades = voxels3d.face_shades(*voxels3d.view_basis(**voxels3d.DEFAULT_VIEW))
  pixels = a[ka].astype(int)
  for d in (0, 2, 5):  # -x, -y, +z face the default viewer
    want = np.clip(COLORS[1] * shades[d], 0, 255).astype(int)
    assert np.sum(np.all(np.abs(pixels - want) <= 1, -1)) > 20, d
  assert shades[5] == shades.max()


def test_png_of_a_scene():
  img = voxels3d.render_png(_grid(), VS, COLORS, free=FREE, ignore=IGNORE, size=400, title='scene')
  assert img.dtype == np.uint8 and img.shape[1] == 400 and img.shape[2] == 3
  for c in (1, 2, 3):  # every class shows in some shade
    ratio = img.astype(float) / np.maximum(COLORS[c].astype(float), 1)
    assert np.any(np.all(np.abs(ratio - ratio[..., :1]) < 0.05, -1) & np.all(COLORS[c] * 0.4 <= img, -1)
                  & _drawn(img)), c


def _chromium():
  for name in ('chromium', 'chromium-browser', 'google-chrome'):
    path = shutil.which(name)
    if path:
      return path
  return None


CHROMIUM = _chromium()
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason='no chromium on PATH (apt-get install -y chromium; '
                                    '.ci/run installs it)')


def _run_chromium(*args):
  cmd = [CHROMIUM, '--headless', '--no-sandbox', '--disable-gpu', '--hide-scrollbars', '--no-first-run',
         '--window-size=640,480', *args]
  return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True)


@needs_chromium
def test_html_in_headless_chromium(tmp_path):
  """The viewer draws every exposed face towards the viewer (data-faces), the canvas is not blank, and a view
  set in the URL draws a different picture."""
  grid = _grid()
  path = voxels3d.write_html(str(tmp_path / 'grid.html'), grid, VS, COLORS, NAMES, free=FREE, ignore=IGNORE,
                             title='test <grid>')
  html = open(path, encoding='utf-8').read()
  assert 'http://' not in html and 'https://' not in html and '<script src' not in html  # self-contained
  _, _, exposed = voxels3d.surface_voxels(grid, FREE, IGNORE)
  toward = voxels3d.view_basis(**voxels3d.DEFAULT_VIEW)[2]
  expect = int((exposed & (voxels3d.FACE_NORMALS @ toward > 1e-9)).sum())
  dom = _run_chromium('--dump-dom', f'file://{path}').stdout
  assert int(re.search(r'data-faces="(\d+)"', dom).group(1)) == expect
  assert 'test &lt;grid&gt;' in dom
  shots = []
  for view in ('', '#az=60&el=10&zoom=1.5'):
    shot = str(tmp_path / f'shot{len(shots)}.png')
    _run_chromium(f'--screenshot={shot}', f'file://{path}{view}')
    assert os.path.isfile(shot)
    shots.append(cv2.imread(shot)[..., ::-1])
  for img in shots:
    colourful = (img.max(-1).astype(int) - img.min(-1)) > 60  # saturated pixels: drawn voxel faces
    assert colourful.mean() > 0.02, colourful.mean()
    for c in (1, 2):
      close = np.all(np.abs(img.astype(int) - COLORS[c]) < 90, -1) & colourful
      assert close.sum() > 50, c
  assert np.mean(np.any(shots[0] != shots[1], -1)) > 0.05
