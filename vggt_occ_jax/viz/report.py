"""One PNG per evaluated sample: the camera images, BEV predictions per scale with the fusion gates between
them (paper Figure 4), the ground truth, and a class legend in the label space's colours.

Layout (RGB, uint8):
  row 1-2  FRONT_LEFT  FRONT  FRONT_RIGHT / BACK_LEFT  BACK  BACK_RIGHT   (the current time's cameras; another
           rig: its cameras in order, three per row)
  row 3    pred S0 | gate L0 | pred S1 | gate L1 | pred S2 (final) | ground truth   (BEV, +y forward up)
  row 4    class legend
"""

import os

import cv2
import numpy as np

from vggt_occ_jax.data import rig
from vggt_occ_jax.viz import bev, colors
from vggt_occ_jax.viz import gates as gates_viz

# Camera index (SurroundOcc order FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT) per mosaic cell.
CAMERA_GRID = ((2, 0, 1), (4, 3, 5))
CAMERA_NAMES = ('FRONT', 'FRONT_RIGHT', 'FRONT_LEFT', 'BACK', 'BACK_LEFT', 'BACK_RIGHT')
FONT = cv2.FONT_HERSHEY_SIMPLEX
TITLE_H = 18
PAD = 4
BACKGROUND = 255


def _titled(img: np.ndarray, title: str) -> np.ndarray:
  """Puts a title strip of TITLE_H px above an RGB image."""
  strip = np.full((TITLE_H, img.shape[1], 3), BACKGROUND, np.uint8)
  cv2.putText(strip, title, (2, TITLE_H - 5), FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
  return np.concatenate([strip, img], 0)


def _stack(tiles: list[np.ndarray], axis: int) -> np.ndarray:
  """Tiles along `axis` (1: side by side, top-aligned; 0: in rows, left-aligned) with PAD px gaps,
  background-filled to the largest extent across that axis."""
  across = 1 - axis
  extent = max(t.shape[across] for t in tiles)
  gap_shape = [extent, extent, 3]
  gap_shape[axis] = PAD
  out = []
  for i, t in enumerate(tiles):
    if i:
      out.append(np.full(gap_shape, BACKGROUND, np.uint8))
    padding = [(0, 0)] * 3
    padding[across] = (0, extent - t.shape[across])
    out.append(np.pad(t, padding, constant_values=BACKGROUND))
  return np.concatenate(out, axis)


def mosaic_names(data_cfg):
  """The camera_names argument of `camera_mosaic` for a data config: None (the surround layout) for
  SurroundOcc's six cameras, else the rig's camera names."""
  names = tuple(data_cfg.cam_names)
  return None if names == rig.CAM_NAMES else names


def camera_mosaic(images: np.ndarray, width: int, names=None) -> np.ndarray:
  """Camera images -> a mosaic `width` px wide. names None: uint8 [S>=6,H,W,3] (current six SurroundOcc cameras
  first) in the 2x3 surround layout; otherwise the first len(names) images in rig order, three per row."""
  if names is None:
    grid, names = CAMERA_GRID, CAMERA_NAMES
  else:
    grid = [tuple(range(i, min(i + 3, len(names)))) for i in range(0, len(names), 3)]
  cell_w = (width - 2 * PAD) // 3
  cell_h = int(round(images.shape[1] * cell_w / images.shape[2]))
  rows = []
  for grid_row in grid:
    cells = [_titled(cv2.resize(np.asarray(images[c], np.uint8), (cell_w, cell_h), interpolation=cv2.INTER_AREA),
                     names[c]) for c in grid_row]
    rows.append(_stack(cells, axis=1))
  return _stack(rows, axis=0)


def bev_tile(labels: np.ndarray, size: int, label_space) -> np.ndarray:
  """Labels [X,Y,Z] -> `size` x `size` RGB BEV in the label space's colours (nearest upsampling)."""
  return cv2.resize(bev.bev_image(np.asarray(labels), label_space), (size, size), interpolation=cv2.INTER_NEAREST)


def legend(width: int, label_space) -> np.ndarray:
  """The swatches and names of every class but free, wrapped to `width` px."""
  entries = []
  rgb = colors.class_colors(label_space)
  for k in label_space.occupied:
    name = label_space.class_names[k]
    (tw, _), _ = cv2.getTextSize(name, FONT, 0.35, 1)
    cell = np.full((14, 14 + tw + 10, 3), BACKGROUND, np.uint8)
    cell[2:12, 0:10] = rgb[k]
    cv2.rectangle(cell, (0, 2), (9, 11), (0, 0, 0), 1)
    cv2.putText(cell, name, (14, 11), FONT, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    entries.append(cell)
  rows, row, used = [], [], 0
  for e in entries:
    if row and used + e.shape[1] > width:
      rows.append(np.concatenate(row, 1))
      row, used = [], 0
    row.append(e)
    used += e.shape[1]
  rows.append(np.concatenate(row, 1))
  return _stack(rows, axis=0)


def sample_report(images: np.ndarray, preds: list[np.ndarray], gt: np.ndarray | None,
                  gates: list[np.ndarray] | None, label_space, *, camera_names=None, tile: int = 160,
                  title: str = '') -> np.ndarray:
  """The per-sample figure as uint8 RGB [H,W,3].

  Args:
    images: uint8 [S,H,W,3], the current time's cameras first (only those are drawn).
    preds: predicted labels per scale [X_s,Y_s,Z_s], coarse to fine (the last one is the final prediction).
    gt: finest ground truth [X,Y,Z] in `label_space`, or None (no ground truth tile).
    gates: per fusion level the gate [X_l,Y_l,Z_l(,C)] in [0,1] (L0 = S0->S1, L1 = S1->S2), or None.
    label_space: the classes and colours (`config.LabelSpaceConfig`).
    camera_names: the current cameras in rig order (None: SurroundOcc's six, `camera_mosaic`).
    tile: BEV tile size in px.
  """
  gates = list(gates or [])
  bev_row = []
  for s, pred in enumerate(preds):
    name = f'pred S{s} (final)' if s == len(preds) - 1 else f'pred S{s}'
    bev_row.append(_titled(bev_tile(pred, tile, label_space), name))
    if s < len(gates):
      heat = gates_viz.gate_heatmap(gates[s], (tile, tile))
      bar = gates_viz.colorbar(tile)
      bev_row.append(_titled(np.concatenate([heat, np.full((tile, 2, 3), BACKGROUND, np.uint8), bar], 1),
                             f'gate L{s} (coarse=1)'))
  if gt is not None:
    bev_row.append(_titled(bev_tile(gt, tile, label_space), 'ground truth'))
  bev_strip = _stack(bev_row, axis=1)
  rows = [camera_mosaic(images, bev_strip.shape[1], camera_names), bev_strip,
          legend(bev_strip.shape[1], label_space)]
  if title:
    rows.insert(0, _titled(np.zeros((0, bev_strip.shape[1], 3), np.uint8), title))
  return np.pad(_stack(rows, axis=0), ((PAD, PAD), (PAD, PAD), (0, 0)), constant_values=BACKGROUND)


def side_by_side(images: list[np.ndarray]) -> np.ndarray:
  """RGB images next to each other, top-aligned, PAD px apart."""
  return _stack(list(images), axis=1)


def write_png(path: str, rgb: np.ndarray) -> None:
  """Writes an RGB uint8 image as PNG (creating the folder)."""
  os.makedirs(os.path.dirname(path) or '.', exist_ok=True)
  if not cv2.imwrite(path, np.ascontiguousarray(rgb[..., ::-1])):
    raise OSError(f'could not write {path}')
