"""3D views of an occupancy grid: an orthographic (isometric-style) PNG and a self-contained HTML viewer.

Both draw the occupied voxels (every label but `free` and `ignore`) as shaded cubes in the class colours with the
painter's algorithm: the surface voxels (those with a face towards a non-occupied neighbour or the grid border)
far to near, each one's exposed faces that look at the viewer. Frames: voxel (i, j, k) spans
[idx, idx + 1) * voxel_size along the LiDAR frame's x (right), y (forward), z (up), the grid centred on the
origin. A view is an azimuth (about +z, from +x; -90 deg looks from behind the ego, along +y) and an
elevation above the ground plane.

  png = render_png(labels, voxel_size, colors, free=0, ignore=255)           # RGB uint8 [H, W, 3] (numpy + cv2)
  write_html('grid.html', labels, voxel_size, colors, class_names, free=0, ignore=255)

The HTML holds the voxels (base64), the palette and its drawing code inline: no network access when viewed.
Drag rotates, the wheel zooms, a double click resets; `#az=..&el=..&zoom=..` in the URL sets the first view.
When drawn, the canvas carries `data-faces` (faces drawn) for tests.
"""

import base64
import json
import os

import cv2
import numpy as np

# Face d of a voxel: outward normal and its 4 corners (offsets in voxels from the voxel's low corner), wound in
# a loop. Order: -x, +x, -y, +y, -z, +z (bit d of the exposed mask).
FACE_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], np.float64)
FACE_CORNERS = np.array([
  [[0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1]],
  [[1, 0, 0], [1, 0, 1], [1, 1, 1], [1, 1, 0]],
  [[0, 0, 0], [0, 0, 1], [1, 0, 1], [1, 0, 0]],
  [[0, 1, 0], [1, 1, 0], [1, 1, 1], [0, 1, 1]],
  [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]],
  [[0, 0, 1], [0, 1, 1], [1, 1, 1], [1, 0, 1]],
], np.float64)
DEFAULT_VIEW = dict(azimuth=-120.0, elevation=35.0)
BACKGROUND = (255, 255, 255)
# The viewer page (inline CSS and JS); __TITLE__ and __DATA__ (the `html_payload` JSON) are filled in.
VIEWER_TEMPLATE = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'voxels3d_viewer.html')


def surface_voxels(labels, free: int, ignore: int):
  """labels [X,Y,Z] -> (idx int64 [M,3], label [M], exposed bool [M,6]) of the occupied voxels with at least one
  face towards a voxel that is not occupied (free, ignore or outside the grid), in C order."""
  labels = np.asarray(labels)
  occ = (labels != free) & (labels != ignore)
  pad = np.pad(occ, 1, constant_values=False)
  inner = (slice(1, -1),) * 3
  exposed = []
  for axis in range(3):
    for step in (-1, 1):
      exposed.append(~np.roll(pad, -step, axis=axis)[inner])
  exposed = np.stack(exposed, -1) & occ[..., None]
  keep = exposed.any(-1)
  idx = np.argwhere(keep)
  return idx, labels[keep], exposed[keep]


def view_basis(azimuth: float, elevation: float):
  """(right, up, toward) unit vectors [3] of an orthographic view (degrees): screen x = p . right, screen y
  (downwards) = -p . up, depth = p . toward (larger is nearer the viewer)."""
  a, e = np.radians(azimuth), np.radians(elevation)
  toward = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
  right = np.array([-np.sin(a), np.cos(a), 0.0])
  return right, np.cross(toward, right), toward


def _light(right, up, toward):
  light = 0.3 * right + 0.7 * up + 0.6 * toward
  return light / np.linalg.norm(light)


def face_shades(right, up, toward) -> np.ndarray:
  """[6] brightness of each face direction under a light from above-left of the viewer (0.45 .. 1)."""
  return 0.45 + 0.55 * np.clip(FACE_NORMALS @ _light(right, up, toward), 0, 1)


def render_png(labels, voxel_size, colors, *, free: int, ignore: int, azimuth: float = DEFAULT_VIEW['azimuth'],
               elevation: float = DEFAULT_VIEW['elevation'], size: int = 720, title: str = '') -> np.ndarray:
  """The occupied voxels of labels [X,Y,Z] as RGB uint8 [H, size, 3] (H fits the view): shaded faces in
  `colors` ([K,3] uint8 RGB, indexed by label), far to near, the grid's bounding box drawn underneath in grey.
  voxel_size: (x, y, z) metres. The framing depends on the grid's shape only, so pictures of one grid compare."""
  labels = np.asarray(labels)
  vs = np.asarray(voxel_size, np.float64)
  colors = np.asarray(colors, np.uint8)
  right, up, toward = view_basis(azimuth, elevation)
  extent = np.asarray(labels.shape) * vs
  box = (np.array(np.meshgrid(*([0, 1],) * 3, indexing='ij')).reshape(3, -1).T * extent) - extent / 2

  def screen(p):  # [..., 3] metres -> [..., 2] screen units (x right, y down)
    return np.stack([p @ right, -(p @ up)], -1)

  corners2d = screen(box)
  lo, hi = corners2d.min(0), corners2d.max(0)
  margin, top = 0.04 * size, (24 if title else 0)
  scale = (size - 2 * margin) / (hi - lo)[0]  # the grid's box fills the width; the height follows
  height = int(np.ceil((hi - lo)[1] * scale + 2 * margin + top))
  offset = np.array([margin, margin + top]) - lo * scale
  img = np.full((height, size, 3), BACKGROUND, np.uint8)
  shift = 4  # sub-pixel vertex precision of cv2's polygon fill
  fixed = lambda xy: np.round((xy * scale + offset) * (1 << shift)).astype(np.int32)
  outline = scale * vs.min() >= 6  # dark face edges only where a voxel spans >= 6 px
  box2d = fixed(corners2d)
  for a in range(8):
    for b in range(a + 1, 8):
      if bin(a ^ b).count('1') == 1:  # corners differing in one coordinate: a box edge
        cv2.line(img, tuple(box2d[a]), tuple(box2d[b]), (200, 200, 200), 1, cv2.LINE_AA, shift)
  idx, cls, exposed = surface_voxels(labels, free, ignore)
  if len(idx):
    origin = idx * vs - extent / 2  # low corners [M,3]
    order = np.argsort((origin + vs / 2) @ toward, kind='stable')  # far first
    facing = FACE_NORMALS @ toward > 1e-9  # [6] the faces towards the viewer
    shades = face_shades(right, up, toward)
    polys = fixed(screen(origin[:, None, None, :] + FACE_CORNERS[None] * vs))  # [M,6,4,2]
    fills = np.clip(colors[cls][:, None, :] * shades[None, :, None], 0, 255).astype(np.uint8)  # [M,6,3]
    edges = (fills * 0.7).astype(np.uint8)
    for m in order:
      for d in np.flatnonzero(exposed[m] & facing):
        cv2.fillConvexPoly(img, polys[m, d], fills[m, d].tolist(), cv2.LINE_8, shift)
        if outline:
          cv2.polylines(img, [polys[m, d]], True, edges[m, d].tolist(), 1, cv2.LINE_8, shift)
  if title:
    cv2.putText(img, title, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
  return img


def html_payload(labels, voxel_size, colors, class_names, *, free: int, ignore: int) -> dict:
  """The JSON the HTML viewer draws: grid shape, voxel size, palette, class names, the surface voxels as base64
  little-endian uint16 rows (i, j, k, label, exposed-face mask)."""
  labels = np.asarray(labels)
  if max(labels.shape) > 65535:
    raise ValueError(f'grid {labels.shape} too large for the viewer (at most 65535 voxels per axis)')
  idx, cls, exposed = surface_voxels(labels, free, ignore)
  mask = (exposed * (1 << np.arange(6))).sum(-1)
  rows = np.concatenate([idx, cls[:, None], mask[:, None]], 1).astype('<u2')
  present = sorted(int(c) for c in np.unique(cls))
  return dict(shape=list(labels.shape), voxel_size=[float(v) for v in voxel_size],
              colors=['#' + ''.join(f'{int(v):02x}' for v in c) for c in np.asarray(colors, np.uint8)],
              class_names=list(class_names), present=present, count=int(len(idx)),
              voxels=base64.b64encode(rows.tobytes()).decode('ascii'), view=DEFAULT_VIEW)


def write_html(path: str, labels, voxel_size, colors, class_names, *, free: int, ignore: int,
               title: str = 'occupancy') -> str:
  """Writes the self-contained viewer of labels [X,Y,Z] to `path` (creating its folder); returns the path."""
  payload = html_payload(labels, voxel_size, colors, class_names, free=free, ignore=ignore)
  data = json.dumps(payload, separators=(',', ':')).replace('</', '<\\/')
  with open(VIEWER_TEMPLATE, encoding='utf-8') as f:
    template = f.read()
  html = template.replace('__TITLE__', _escape(title)).replace('__DATA__', data)
  os.makedirs(os.path.dirname(path) or '.', exist_ok=True)
  with open(path, 'w', encoding='utf-8') as f:
    f.write(html)
  return path


def _escape(text: str) -> str:
  return text.replace('&', '&amp;').replace('<', '&lt;').replace('>', '&gt;')
