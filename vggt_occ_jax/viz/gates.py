"""Heatmaps of the coarse-to-fine fusion gates (paper Figure 4), bird's-eye view.

The fusion is h = g * Up(Proj(h_prev)) + (1 - g) * h_curr, so g is the reliance on the coarse scale; warmer
colours mean a larger g. A gate volume [X,Y,Z(,C)] is averaged over channels and height and drawn with +y
(forward) up and +x to the right, the orientation of `viz.bev.bev_image`.
"""

import cv2
import numpy as np


def gate_bev(gate: np.ndarray) -> np.ndarray:
  """Gate [X,Y,Z,C] or [X,Y,Z] in [0,1] -> float32 [Y,X] BEV map (row 0 = largest y)."""
  gate = np.asarray(gate, np.float32)
  if gate.ndim == 4:
    gate = gate.mean(-1)
  if gate.ndim != 3:
    raise ValueError(f'gate_bev: expected [X,Y,Z(,C)], got {gate.shape}')
  return np.flipud(gate.mean(-1).T)


def colorize(values: np.ndarray, vmin: float = 0.0, vmax: float = 1.0) -> np.ndarray:
  """float [H,W] -> uint8 RGB [H,W,3] with the jet colormap over [vmin, vmax]."""
  scaled = np.clip((np.asarray(values, np.float32) - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
  bgr = cv2.applyColorMap(np.round(scaled * 255).astype(np.uint8), cv2.COLORMAP_JET)
  return bgr[..., ::-1].copy()


def gate_heatmap(gate: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
  """Gate volume -> uint8 RGB [H,W,3] heatmap on the fixed range [0,1], nearest-resized to size (H,W)."""
  img = colorize(gate_bev(gate))
  if size is not None:
    img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
  return img


def colorbar(height: int, width: int = 12) -> np.ndarray:
  """A vertical jet colour bar, 1 at the top, uint8 RGB [height,width,3]."""
  ramp = np.linspace(1.0, 0.0, height, dtype=np.float32)[:, None].repeat(width, 1)
  return colorize(ramp)
