"""Drawing: the camera panels, the bird's-eye view, track colours and text (OpenCV, BGR uint8).

Everything is drawn anti-aliased with sub-pixel precision (`_SHIFT` fixed-point bits) on the
full-resolution image. A track's colour is a hash of its id into a qualitative palette, so it is
the same in every frame, every view and every run.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import dataclasses
import functools
import hashlib

import cv2
import numpy as np
from nuscenes.utils.data_classes import Box
from nuscenes.utils.geometry_utils import view_points

from cftrack_jax.viz.scene import Camera
from cftrack_jax.viz.scene import pose_matrix
from cftrack_jax.viz.scene import transform
from cftrack_jax.viz.scene import VizError

# Qualitative palette (matplotlib's tab20 without its two greys, which mean ground truth), BGR.
_PALETTE_RGB = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207), (174, 199, 232),
    (255, 187, 120), (152, 223, 138), (255, 152, 150), (197, 176, 213), (196, 156, 148),
    (247, 182, 210), (219, 219, 141), (158, 218, 229))
PALETTE = tuple((b, g, r) for r, g, b in _PALETTE_RGB)
GT_COLOR = (150, 150, 150)
BEV_BACKGROUND = (28, 26, 24)
EGO_SIZE = (4.08, 1.73)  # length, width of the nuScenes Renault Zoe [m]
_SHIFT = 4  # sub-pixel bits for OpenCV drawing
_NEAR = 0.1  # near plane [m]: box edges are clipped to z >= _NEAR before projection
_FONT = cv2.FONT_HERSHEY_DUPLEX


# ----------------------------------------------------------------------------- colours and text
def track_color(tracking_id) -> tuple[int, int, int]:
  """Stable BGR colour of a track id (md5 of its string, so equal across runs and processes)."""
  digest = hashlib.md5(str(tracking_id).encode()).digest()
  return PALETTE[int.from_bytes(digest[:4], 'little') % len(PALETTE)]


def _fix(points: np.ndarray) -> np.ndarray:
  """[N,2] float pixels -> int32 fixed point for OpenCV's `shift` argument."""
  return np.round(np.asarray(points, np.float64) * (1 << _SHIFT)).astype(np.int32)


def _line(img, p, q, color, thickness):
  cv2.line(img, tuple(_fix(p)), tuple(_fix(q)), color, thickness, cv2.LINE_AA, _SHIFT)


def _arrow(img, p, q, color, thickness):
  """An arrow with a dark outline, readable on any background."""
  p, q = tuple(_fix(p)), tuple(_fix(q))
  tip = min(0.4, 12.0 * (1 << _SHIFT) / max(np.hypot(q[0] - p[0], q[1] - p[1]), 1))
  cv2.arrowedLine(img, p, q, (20, 20, 20), thickness + 2, cv2.LINE_AA, _SHIFT, tip)
  cv2.arrowedLine(img, p, q, color, thickness, cv2.LINE_AA, _SHIFT, tip)


def _text_layout(img, text, org, scale, pad=4):
  """Where `_text` puts `text`: (rectangle (x0, y0, x1, y1), baseline origin, stroke width).

  The origin is the baseline-left `org`, moved so that the rectangle stays inside `img`.
  """
  thick = max(1, int(round(scale * 1.6)))
  (w, h), base = cv2.getTextSize(text, _FONT, scale, thick)
  x = int(np.clip(org[0], 0, max(0, img.shape[1] - w - 2 * pad)))
  y = int(np.clip(org[1], h + pad, img.shape[0] - base - pad))
  return (x, y - h - pad, x + w + 2 * pad, y + base + pad), (x + pad, y), thick


def _overlap(a, b) -> float:
  """Intersection of two rectangles (x0, y0, x1, y1) over the area of the first."""
  w = min(a[2], b[2]) - max(a[0], b[0])
  h = min(a[3], b[3]) - max(a[1], b[1])
  return max(w, 0) * max(h, 0) / max((a[2] - a[0]) * (a[3] - a[1]), 1)


def _text(img, text, org, color, scale, bg=None, pad=4) -> int:
  """Draws text on a filled box `bg` (text black or white) or with a dark halo; returns right x."""
  rect, (x, y), thick = _text_layout(img, text, org, scale, pad)
  if bg is not None:
    cv2.rectangle(img, rect[:2], rect[2:], bg, -1)
    lum = 0.114 * bg[0] + 0.587 * bg[1] + 0.299 * bg[2]
    cv2.putText(img, text, (x, y), _FONT, scale,
                (0, 0, 0) if lum > 140 else (255, 255, 255), thick, cv2.LINE_AA)
  else:
    cv2.putText(img, text, (x, y), _FONT, scale, (0, 0, 0), thick + 3, cv2.LINE_AA)
    cv2.putText(img, text, (x, y), _FONT, scale, color, thick, cv2.LINE_AA)
  return rect[2]


def _short_id(tracking_id: str) -> str:
  return tracking_id if len(tracking_id) <= 6 else tracking_id[:4]


@functools.lru_cache(maxsize=None)
def _lut(name: str) -> np.ndarray:
  """[256,3] uint8 BGR lookup table of a matplotlib colormap."""
  import matplotlib  # pylint: disable=g-import-not-at-top
  rgb = matplotlib.colormaps[name](np.linspace(0, 1, 256))[:, :3]
  return np.round(rgb[:, ::-1] * 255).astype(np.uint8)


@dataclasses.dataclass(frozen=True)
class RadarColors:
  """How radar points are coloured: by 'depth' (0..max_depth m) or radial 'velocity' (+-max_speed).
  """
  mode: str = 'depth'
  max_depth: float = 60.0
  max_speed: float = 8.0

  def __post_init__(self):
    if self.mode not in ('depth', 'velocity'):
      raise VizError(f"radar colour mode must be 'depth' or 'velocity', got {self.mode!r}")

  @property
  def lut(self) -> np.ndarray:
    return _lut('turbo' if self.mode == 'depth' else 'coolwarm')

  def index(self, depth: np.ndarray, radial: np.ndarray) -> np.ndarray:
    """[N] -> [N] int LUT indices."""
    if self.mode == 'depth':
      t = depth / self.max_depth
    else:
      t = 0.5 + 0.5 * radial / self.max_speed
    return np.round(np.clip(t, 0, 1) * 255).astype(int)

  @property
  def caption(self) -> str:
    if self.mode == 'depth':
      return f'radar depth 0-{self.max_depth:g} m'
    return f'radar radial vel. +-{self.max_speed:g} m/s'


# ----------------------------------------------------------------------------- projection
def _clip_edges(corners: np.ndarray, edges: Sequence[tuple[int, int]]):
  """Yields each edge of [3,8] camera-frame corners clipped to z >= _NEAR, as [3,2] or nothing."""
  for i, j in edges:
    p, q = corners[:, i], corners[:, j]
    if p[2] < _NEAR and q[2] < _NEAR:
      continue
    if p[2] < _NEAR or q[2] < _NEAR:
      t = (_NEAR - p[2]) / (q[2] - p[2])
      r = p + t * (q - p)
      p, q = (r, q) if p[2] < _NEAR else (p, r)
    yield np.stack([p, q], 1)


_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
          (0, 4), (1, 5), (2, 6), (3, 7))


def _project(points: np.ndarray, intrinsic: np.ndarray) -> np.ndarray:
  """[3,N] camera-frame points -> [N,2] pixels (devkit view_points)."""
  return view_points(points, intrinsic, normalize=True)[:2].T


def _in_image(uv: np.ndarray, size) -> np.ndarray:
  return (uv[:, 0] >= 0) & (uv[:, 0] < size[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < size[1])


# ----------------------------------------------------------------------------- camera panel
def project_box(cam_box: Box, intrinsic: np.ndarray, size) -> dict | None:
  """Where a camera-frame box lands in the image, or None if it does not.

  Returns: {'edges': list of [2,2] pixel segments (near-clipped), 'front': [4,2] pixels of the
  front face or None (if behind the camera), 'center': [2] pixel of the centre or None}.
  """
  corners = cam_box.corners()  # [3,8]; 0..3 front face
  if not (corners[2] > _NEAR).any():
    return None
  if (corners[2] >= _NEAR).all():
    uv = _project(corners, intrinsic)
    edges = [uv[[i, j]] for i, j in _EDGES]
  else:
    edges = [_project(e, intrinsic) for e in _clip_edges(corners, _EDGES)]
  pix = np.concatenate(edges)
  lo, hi = pix.min(0), pix.max(0)
  if hi[0] < 0 or hi[1] < 0 or lo[0] >= size[0] or lo[1] >= size[1]:
    return None
  front = _project(corners[:, :4], intrinsic) if (corners[2, :4] > _NEAR).all() else None
  center = (_project(cam_box.center[:, None], intrinsic)[0]
            if cam_box.center[2] > 1.0 else None)
  return {'edges': edges, 'front': front, 'center': center}


def draw_camera(image: np.ndarray, cam: Camera, boxes: Sequence[Box],
                gt: Sequence[Box] | None, radar: np.ndarray,
                prev_centers: Mapping[str, np.ndarray],
                colors: RadarColors) -> dict[str, np.ndarray]:
  """Draws one camera panel in place; returns {tracking_id: projected centre [2]} of its boxes.

  Args: image: [H,W,3] uint8 BGR at the camera's full resolution; boxes, gt: global frame (gt
  None: none drawn); radar: [N,4] global x, y, z, radial velocity; prev_centers: the previous
  frame's return value.
  """
  scale = image.shape[0] / 900.0
  # Radar first, so that boxes stay on top.
  xyz = transform(cam.global_to_camera(), radar[:, :3].T)
  keep = xyz[2] > 1.0
  uv = _project(xyz[:, keep], cam.intrinsic)
  inside = _in_image(uv, cam.size)
  uv, depth, radial = uv[inside], xyz[2, keep][inside], radar[keep, 3][inside]
  lut, idx = colors.lut, colors.index(depth, radial)
  order = np.argsort(-depth)  # far first
  r_out, r_in = int(round(6 * scale * (1 << _SHIFT))), int(round(4.5 * scale * (1 << _SHIFT)))
  for (x, y), c in zip(_fix(uv[order]).tolist(), lut[idx[order]].tolist()):
    cv2.circle(image, (x, y), r_out, (20, 20, 20), -1, cv2.LINE_AA, _SHIFT)
    cv2.circle(image, (x, y), r_in, c, -1, cv2.LINE_AA, _SHIFT)

  for box in gt or ():
    proj = project_box(cam.box(box), cam.intrinsic, cam.size)
    if proj is not None:
      for e in proj['edges']:
        _line(image, e[0], e[1], GT_COLOR, max(1, int(round(1.5 * scale))))

  projected = []
  for box in boxes:
    cam_box = cam.box(box)
    proj = project_box(cam_box, cam.intrinsic, cam.size)
    if proj is not None:
      projected.append((cam_box.center[2], box, proj))
  projected.sort(key=lambda t: -t[0])  # far boxes first, near boxes drawn over them

  fill = image.copy()
  for _, box, proj in projected:
    if proj['front'] is not None:
      cv2.fillPoly(fill, [_fix(proj['front'])], track_color(box.token), cv2.LINE_AA, _SHIFT)
  cv2.addWeighted(fill, 0.3, image, 0.7, 0, dst=image)

  thick = max(2, int(round(3 * scale)))
  centers = {}
  for _, box, proj in projected:
    color = track_color(box.token)
    for e in proj['edges']:
      _line(image, e[0], e[1], color, thick)
    if proj['center'] is not None:
      centers[box.token] = proj['center']
  for tid, c in centers.items():
    if tid in prev_centers and np.hypot(*(c - prev_centers[tid])) > 2:
      _arrow(image, prev_centers[tid], c, track_color(tid), thick)
  # Labels: near boxes claim their place first, a label mostly hidden by those is left out, and
  # the kept ones are drawn far to near so that near labels stay on top.
  labels = []
  for _, box, proj in reversed(projected):
    pix = np.concatenate(proj['edges'])
    top = pix[np.argmin(pix[:, 1])]
    text = f'{_short_id(box.token)} {box.name}'.strip()
    org = (top[0] - 20 * scale, top[1] - 8 * scale)
    rect = _text_layout(image, text, org, 0.75 * scale)[0]
    if not any(_overlap(rect, r) > 0.1 for r, *_ in labels):
      labels.append((rect, text, org, track_color(box.token)))
  for _, text, org, color in reversed(labels):
    _text(image, text, org, None, 0.75 * scale, bg=color)
  bottom = image.shape[0] - 18 * scale
  x = _text(image, cam.channel, (16 * scale, bottom), (255, 255, 255), 0.8 * scale)
  _text(image, 'arrows: image motion since the previous frame', (x + 12 * scale, bottom),
        (200, 200, 200), 0.55 * scale)
  return centers


# ----------------------------------------------------------------------------- bird's-eye view
@dataclasses.dataclass(frozen=True)
class BevGeometry:
  """Ego-centred BEV raster: ego x (forward) points up, ego y (left) points left.

  Pixel of an ego-frame point (x, y): u = side/2 - y * ppm, v = side/2 - x * ppm,
  with ppm = side / (2 * extent) pixels per metre.
  """
  side: int = 900
  extent: float = 50.0  # metres from the ego vehicle to the raster's edge

  @property
  def ppm(self) -> float:
    return self.side / (2.0 * self.extent)

  def pixels(self, xy: np.ndarray) -> np.ndarray:
    """[N,2] ego-frame x, y [m] -> [N,2] pixels."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    return np.stack([self.side / 2 - xy[:, 1] * self.ppm, self.side / 2 - xy[:, 0] * self.ppm], 1)


def _points_to(mat: np.ndarray, points) -> np.ndarray:
  """[N,3] points through a [4,4] matrix -> [N,3]."""
  return transform(mat, np.asarray(points, np.float64).reshape(-1, 3).T).T


def draw_bev(geo: BevGeometry, ego_pose: Mapping, cameras: Sequence[Camera],
             boxes: Sequence[Box], gt: Sequence[Box] | None, radar: np.ndarray,
             trails: Mapping[str, Sequence[np.ndarray]], colors: RadarColors) -> np.ndarray:
  """Renders the BEV panel with its captions: [side, side, 3] uint8 BGR.

  Args: ego_pose: the pose whose frame the panel shows; boxes, gt: global (gt None: none drawn);
  radar: [N,4] global; trails: {tracking_id: global centres [3] so far, oldest first}.
  """
  img = np.empty((geo.side, geo.side, 3), np.uint8)
  img[:] = BEV_BACKGROUND
  scale = geo.side / 900.0
  c = geo.side / 2
  ring = 10.0
  for r in np.arange(ring, geo.extent * 1.5, ring):
    cv2.circle(img, tuple(_fix((c, c))), int(r * geo.ppm * (1 << _SHIFT)), (60, 58, 55), 1,
               cv2.LINE_AA, _SHIFT)
    if r < geo.extent:
      _text(img, f'{r:g} m', (c + 4, c - r * geo.ppm - 4), (120, 118, 115), 0.45 * scale)

  to_ego = pose_matrix(ego_pose, inverse=True)
  for cam in cameras:  # field of view wedges
    cam_to_ego = to_ego @ cam.camera_to_global()
    w, h = cam.size
    rays = np.linalg.inv(cam.intrinsic) @ np.array([[0, h / 2, 1], [w, h / 2, 1]]).T
    origin = cam_to_ego[:3, 3]
    ends = transform(cam_to_ego, rays / np.linalg.norm(rays[[0, 2]], axis=0) * geo.extent * 1.5)
    o = geo.pixels(origin[None, :2])[0]
    for e in geo.pixels(ends[:2].T):
      _line(img, o, e, (90, 88, 85), 1)

  pts = _points_to(to_ego, radar[:, :3])
  lut = colors.lut
  idx = colors.index(np.linalg.norm(pts[:, :2], axis=1), radar[:, 3])
  radius = int(2.5 * scale * (1 << _SHIFT))
  for p, c in zip(_fix(geo.pixels(pts[:, :2])).tolist(), lut[idx].tolist()):
    cv2.circle(img, p, radius, c, -1, cv2.LINE_AA, _SHIFT)

  for box in gt or ():
    corners = _points_to(to_ego, box.bottom_corners().T)
    cv2.polylines(img, [_fix(geo.pixels(corners[:, :2]))], True, GT_COLOR, 1, cv2.LINE_AA,
                  _SHIFT)

  for tid, trail in trails.items():
    trail = np.stack(trail)
    if np.linalg.norm(trail[:, :2] - trail[-1, :2], axis=1).max() > 1.0:  # it moved
      pix = geo.pixels(_points_to(to_ego, trail)[:, :2])
      cv2.polylines(img, [_fix(pix)], False, track_color(tid), max(2, int(round(3 * scale))),
                    cv2.LINE_AA, _SHIFT)
      for p in pix[:-1]:
        cv2.circle(img, tuple(_fix(p)), int(2.5 * scale * (1 << _SHIFT)), track_color(tid), -1,
                   cv2.LINE_AA, _SHIFT)

  thick = max(2, int(round(2 * scale)))
  fill = img.copy()
  outlines = []
  for box in boxes:
    color = track_color(box.token)
    corners = geo.pixels(_points_to(to_ego, box.bottom_corners().T)[:, :2])
    cv2.fillPoly(fill, [_fix(corners)], color, cv2.LINE_AA, _SHIFT)
    outlines.append((box, color, corners))
  cv2.addWeighted(fill, 0.45, img, 0.55, 0, dst=img)
  for box, color, corners in outlines:
    cv2.polylines(img, [_fix(corners)], True, color, thick, cv2.LINE_AA, _SHIFT)
    _line(img, corners[0], corners[1], (255, 255, 255), thick)  # front edge
    vel = np.nan_to_num(box.velocity[:2])
    if np.hypot(*vel) > 0.5:  # where the box will be in one second
      ends = _points_to(to_ego, np.stack([box.center, box.center + (*vel, 0)]))
      p, q = geo.pixels(ends[:, :2])
      _arrow(img, p, q, color, max(1, thick - 1))

  half_l, half_w = EGO_SIZE[0] / 2, EGO_SIZE[1] / 2
  ego = geo.pixels(np.array([[half_l, half_w], [half_l, -half_w], [-half_l, -half_w],
                             [-half_l, half_w]]))
  cv2.fillPoly(img, [_fix(ego)], (235, 235, 235), cv2.LINE_AA, _SHIFT)
  nose = geo.pixels(np.array([[half_l, half_w * 0.8], [half_l, -half_w * 0.8],
                              [half_l + 1.2, 0.0]]))
  cv2.fillPoly(img, [_fix(nose)], (235, 235, 235), cv2.LINE_AA, _SHIFT)

  x = _text(img, 'bird\'s-eye view', (16 * scale, 34 * scale), (255, 255, 255), 0.8 * scale)
  _text(img, f'(ego frame, +-{geo.extent:g} m)', (x + 4 * scale, 34 * scale), (170, 170, 170),
        0.55 * scale)
  _colorbar(img, colors, (16 * scale, geo.side - 60 * scale), scale)
  if gt is not None:
    _text(img, 'grey: ground truth', (geo.side - 250 * scale, geo.side - 24 * scale), GT_COLOR,
          0.55 * scale)
  return img


def _colorbar(img, colors: RadarColors, org, scale):
  """A small horizontal colour bar with its caption at `org` (top-left)."""
  x, y = int(org[0]), int(org[1])
  w, h = int(220 * scale), int(12 * scale)
  bar = np.repeat(colors.lut[np.linspace(0, 255, w).astype(int)][None], h, 0)
  img[y:y + h, x:x + w] = bar
  cv2.rectangle(img, (x - 1, y - 1), (x + w, y + h), (200, 200, 200), 1)
  _text(img, colors.caption, (x, y + h + int(24 * scale)), (230, 230, 230), 0.55 * scale)


# ----------------------------------------------------------------------------- the picture
def grid(panels: Sequence[np.ndarray], columns: int = 3) -> np.ndarray:
  """Camera panels in rows of up to `columns`, all resized to the first one's size."""
  h, w = panels[0].shape[:2]
  panels = [p if p.shape[:2] == (h, w) else cv2.resize(p, (w, h)) for p in panels]
  cols = min(columns, len(panels))
  rows = [panels[i:i + cols] for i in range(0, len(panels), cols)]
  rows[-1] = rows[-1] + [np.zeros_like(panels[0])] * (cols - len(rows[-1]))
  return np.concatenate([np.concatenate(r, 1) for r in rows], 0)


def title(picture: np.ndarray, text: str) -> None:
  """Writes `text` in place at the top left of a picture, on a dark box."""
  s = picture.shape[0] / 900.0
  _text(picture, text, (16 * s, 40 * s), (255, 255, 255), 1.0 * s, bg=(30, 30, 30),
        pad=int(8 * s))
