"""Pictures of tracking results: camera frames with projected 3D boxes, a bird's-eye view, a video.

Input is a nuScenes tracking submission (`results[sample_token]` = list of global boxes with a
`tracking_id`) and the dataset it was made on. For every key frame of one scene we draw, with
OpenCV on the full-resolution image (anti-aliased, sub-pixel), then downscale once:

* each requested camera: the tracked boxes projected through the devkit's `Box` and `view_points`
  (global -> ego -> camera with the camera's own ego pose and calibration), coloured by track id,
  an id label, the image displacement of each track since the previous frame (the quantity
  CenterTrack regresses), the radar points of every radar that sees into the image coloured by
  depth or radial velocity, and the ground truth in thin grey;
* a bird's-eye view centred on the ego vehicle (x forward = up, y left = left): the tracks'
  trajectories so far, the boxes as oriented rectangles with a velocity arrow, the ego vehicle,
  the cameras' fields of view and all radar points.

The panels are placed side by side (cameras in rows of three, the BEV to their right), written
as PNG frames and as an MP4 (OpenCV `mp4v`) or a GIF (Pillow) of the scene: `render_scene`.
A track's colour is a hash of its id into a qualitative palette, so it is the same in every
frame, every view and every run.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import json
import os
import pathlib
import sys
from collections.abc import Iterator, Mapping, Sequence

import cv2
import numpy as np
from nuscenes.utils.data_classes import Box, RadarPointCloud
from nuscenes.utils.geometry_utils import view_points
from pyquaternion import Quaternion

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
_REQUIRED = ('translation', 'size', 'rotation', 'tracking_id')


class VizError(ValueError):
  """Bad input to the visualisation: unknown scene or camera, results that do not fit."""


# ----------------------------------------------------------------------------- inputs
def track_color(tracking_id) -> tuple[int, int, int]:
  """Stable BGR colour of a track id (md5 of its string, so equal across runs and processes)."""
  digest = hashlib.md5(str(tracking_id).encode()).digest()
  return PALETTE[int.from_bytes(digest[:4], 'little') % len(PALETTE)]


def load_results(path) -> dict[str, list[dict]]:
  """`results` of a tracking submission: from a json file or a folder's tracking_results.json."""
  path = pathlib.Path(path)
  if path.is_dir():
    path = path / 'tracking_results.json'
  if not path.is_file():
    raise VizError(f'tracking results not found: {path}')
  try:
    data = json.loads(path.read_text())
  except json.JSONDecodeError as e:
    raise VizError(f'{path} is not valid json: {e}') from None
  if not isinstance(data, dict) or not isinstance(data.get('results'), dict):
    raise VizError(f'{path} has no "results" mapping sample_token -> boxes (submission format)')
  return data['results']


def scene_sample_tokens(nusc, scene_name: str) -> list[str]:
  """The key-frame sample tokens of a scene, in time order."""
  scenes = {s['name']: s for s in nusc.scene}
  if scene_name not in scenes:
    raise VizError(f'scene {scene_name!r} is not in {nusc.dataroot} ({nusc.version}); '
                   f'scenes there: {", ".join(sorted(scenes))}')
  tokens, token = [], scenes[scene_name]['first_sample_token']
  while token:
    tokens.append(token)
    token = nusc.get('sample', token)['next']
  return tokens


def result_boxes(entries: Sequence[Mapping], sample_token: str = '?') -> list[Box]:
  """Submission entries -> devkit `Box`es in the global frame (`token` = tracking id)."""
  boxes = []
  for i, e in enumerate(entries):
    missing = [k for k in _REQUIRED if k not in e]
    if missing:
      raise VizError(f'results[{sample_token}][{i}] lacks field(s) {missing}')
    for key, n in (('translation', 3), ('size', 3), ('rotation', 4)):
      if np.shape(e[key]) != (n,):
        raise VizError(f'results[{sample_token}][{i}].{key} must be {n} numbers, got {e[key]!r}')
    v = e.get('velocity', (np.nan, np.nan))
    boxes.append(Box(e['translation'], e['size'], Quaternion(e['rotation']),
                     score=float(e.get('tracking_score', np.nan)),
                     velocity=(v[0], v[1], 0.0), name=e.get('tracking_name', ''),
                     token=str(e['tracking_id'])))
  return boxes


# ----------------------------------------------------------------------------- frames
def _to_frame(box: Box, pose: Mapping) -> Box:
  """`box` (a new Box) in the frame whose pose (translation, rotation) is given in box's frame.

  The same as the devkit's `box.translate(-t); box.rotate(q.inverse)` on a copy, without the
  deep copy.
  """
  q = Quaternion(pose['rotation']).inverse
  rot = q.rotation_matrix
  return Box(rot @ (box.center - np.asarray(pose['translation'])), box.wlh, q * box.orientation,
             label=box.label, score=box.score, velocity=rot @ box.velocity, name=box.name,
             token=box.token)


def _pose_matrix(pose: Mapping) -> np.ndarray:
  """[4,4] frame -> parent matrix of a nuScenes pose record."""
  m = np.eye(4)
  m[:3, :3] = Quaternion(pose['rotation']).rotation_matrix
  m[:3, 3] = pose['translation']
  return m


def _apply(mat: np.ndarray, points: np.ndarray) -> np.ndarray:
  """[4,4] x [3,N] -> [3,N]."""
  return mat[:3, :3] @ points + mat[:3, 3:4]


@dataclasses.dataclass
class _Camera:
  """One camera of one sample: image path, intrinsics [3,3] and its poses."""
  channel: str
  path: str
  intrinsic: np.ndarray
  ego_pose: dict
  calib: dict
  size: tuple[int, int]  # width, height

  def global_to_camera(self) -> np.ndarray:
    return np.linalg.inv(_pose_matrix(self.ego_pose) @ _pose_matrix(self.calib))

  def box(self, box: Box) -> Box:
    return _to_frame(_to_frame(box, self.ego_pose), self.calib)


def _camera(nusc, sample: Mapping, channel: str, scene_name: str) -> _Camera:
  if channel not in sample['data']:
    cams = sorted(c for c in sample['data'] if c.startswith('CAM'))
    raise VizError(f'camera {channel!r} is not in the samples of {scene_name} '
                   f'(cameras there: {", ".join(cams) or "none"})')
  sd = nusc.get('sample_data', sample['data'][channel])
  if sd['sensor_modality'] != 'camera':
    raise VizError(f'{channel!r} is a {sd["sensor_modality"]}, not a camera')
  path = os.path.join(nusc.dataroot, sd['filename'])
  if not os.path.isfile(path):
    raise VizError(f'image of {channel} for sample {sample["token"]} not found: {path}')
  calib = nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
  return _Camera(channel, path, np.asarray(calib['camera_intrinsic']),
                 nusc.get('ego_pose', sd['ego_pose_token']), calib, (sd['width'], sd['height']))


def radar_points(nusc, sample: Mapping) -> np.ndarray:
  """All radar points of a sample in the global frame: [N,4] = x, y, z, radial velocity [m/s].

  Each scan goes through its own calibration and ego pose; the radial velocity is the
  ego-motion compensated velocity (vx_comp, vy_comp) along the sensor's line of sight (> 0 away).
  The devkit's default point filters (valid, non-ambiguous clusters) apply.
  """
  out = [np.zeros((0, 4))]
  for channel, token in sorted(sample['data'].items()):
    sd = nusc.get('sample_data', token)
    if sd['sensor_modality'] != 'radar':
      continue
    path = os.path.join(nusc.dataroot, sd['filename'])
    if not os.path.isfile(path):
      raise VizError(f'radar scan of {channel} for sample {sample["token"]} not found: {path}')
    pts = RadarPointCloud.from_file(path).points  # [18, N]
    xy, vxy = pts[:2], pts[8:10]
    radial = (xy * vxy).sum(0) / np.maximum(np.linalg.norm(xy, axis=0), 1e-6)
    to_global = (_pose_matrix(nusc.get('ego_pose', sd['ego_pose_token']))
                 @ _pose_matrix(nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])))
    out.append(np.concatenate([_apply(to_global, pts[:3]).T, radial[:, None]], 1))
  return np.concatenate(out)


# ----------------------------------------------------------------------------- drawing helpers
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


def draw_camera(image: np.ndarray, cam: _Camera, boxes: Sequence[Box], gt: Sequence[Box],
                radar: np.ndarray, prev_centers: Mapping[str, np.ndarray],
                colors: RadarColors) -> dict[str, np.ndarray]:
  """Draws one camera panel in place; returns {tracking_id: projected centre [2]} of its boxes.

  Args: image: [H,W,3] uint8 BGR at the camera's full resolution; boxes, gt: global frame;
  radar: [N,4] global x, y, z, radial velocity; prev_centers: the previous frame's return value.
  """
  scale = image.shape[0] / 900.0
  # Radar first, so that boxes stay on top.
  xyz = _apply(cam.global_to_camera(), radar[:, :3].T)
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

  for box in gt:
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
  return _apply(mat, np.asarray(points, np.float64).reshape(-1, 3).T).T


def draw_bev(geo: BevGeometry, ego_pose: Mapping, cameras: Sequence[_Camera],
             boxes: Sequence[Box], gt: Sequence[Box], radar: np.ndarray,
             trails: Mapping[str, Sequence[np.ndarray]], colors: RadarColors) -> np.ndarray:
  """Renders the BEV panel: [side, side, 3] uint8 BGR.

  Args: ego_pose: the pose whose frame the panel shows; boxes, gt: global; radar: [N,4] global;
  trails: {tracking_id: global centres [3] so far, oldest first}.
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

  to_ego = np.linalg.inv(_pose_matrix(ego_pose))
  for cam in cameras:  # field of view wedges
    cam_to_ego = to_ego @ _pose_matrix(cam.ego_pose) @ _pose_matrix(cam.calib)
    w, h = cam.size
    rays = np.linalg.inv(cam.intrinsic) @ np.array([[0, h / 2, 1], [w, h / 2, 1]]).T
    origin = cam_to_ego[:3, 3]
    ends = _apply(cam_to_ego, rays / np.linalg.norm(rays[[0, 2]], axis=0) * geo.extent * 1.5)
    o = geo.pixels(origin[None, :2])[0]
    for e in geo.pixels(ends[:2].T):
      _line(img, o, e, (90, 88, 85), 1)

  pts = _points_to(to_ego, radar[:, :3])
  lut = colors.lut
  idx = colors.index(np.linalg.norm(pts[:, :2], axis=1), radar[:, 3])
  radius = int(2.5 * scale * (1 << _SHIFT))
  for p, c in zip(_fix(geo.pixels(pts[:, :2])).tolist(), lut[idx].tolist()):
    cv2.circle(img, p, radius, c, -1, cv2.LINE_AA, _SHIFT)

  for box in gt:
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
  return img


def _colorbar(img, colors: RadarColors, org, scale):
  """A small horizontal colour bar with its caption at `org` (top-left)."""
  x, y = int(org[0]), int(org[1])
  w, h = int(220 * scale), int(12 * scale)
  bar = np.repeat(colors.lut[np.linspace(0, 255, w).astype(int)][None], h, 0)
  img[y:y + h, x:x + w] = bar
  cv2.rectangle(img, (x - 1, y - 1), (x + w, y + h), (200, 200, 200), 1)
  _text(img, colors.caption, (x, y + h + int(24 * scale)), (230, 230, 230), 0.55 * scale)


# ----------------------------------------------------------------------------- a scene
@dataclasses.dataclass
class _SceneState:
  """What one frame passes to the next: projected centres per camera, global trails per id."""
  centers: dict = dataclasses.field(default_factory=dict)
  trails: dict = dataclasses.field(default_factory=dict)


def _grid(panels: Sequence[np.ndarray], columns: int = 3) -> np.ndarray:
  """Cameras in rows of up to `columns`, all resized to the first one's size."""
  h, w = panels[0].shape[:2]
  panels = [p if p.shape[:2] == (h, w) else cv2.resize(p, (w, h)) for p in panels]
  cols = min(columns, len(panels))
  rows = [panels[i:i + cols] for i in range(0, len(panels), cols)]
  rows[-1] = rows[-1] + [np.zeros_like(panels[0])] * (cols - len(rows[-1]))
  return np.concatenate([np.concatenate(r, 1) for r in rows], 0)


def iter_frames(nusc, results: Mapping[str, Sequence[Mapping]], scene_name: str,
                cameras: Sequence[str] = ('CAM_FRONT',), max_frames: int | None = None,
                with_gt: bool = True, scale: float = 0.5, min_score: float = 0.0,
                radar_colors: RadarColors = RadarColors(), bev_extent: float = 50.0
                ) -> Iterator[tuple[str, np.ndarray]]:
  """Yields (sample_token, [H,W,3] uint8 BGR picture) for each key frame of a scene.

  The picture is the camera grid (full resolution) with the square BEV to its right, scaled by
  `scale` (INTER_AREA). Boxes with tracking_score < min_score are left out.
  """
  tokens = scene_sample_tokens(nusc, scene_name)
  if max_frames is not None:
    tokens = tokens[:max(0, int(max_frames))]
  missing = [t for t in tokens if t not in results]
  if missing:
    raise VizError(f'the results lack {len(missing)} of the {len(tokens)} samples of '
                   f'{scene_name} (first missing sample_token: {missing[0]})')
  cameras = tuple(cameras)
  if not cameras:
    raise VizError('no camera requested')
  for channel in cameras:  # fail before drawing anything
    _camera(nusc, nusc.get('sample', tokens[0]), channel, scene_name)
  state = _SceneState()
  for frame, token in enumerate(tokens):
    sample = nusc.get('sample', token)
    boxes = [b for b in result_boxes(results[token], token)
             if not b.score < min_score]
    gt = [nusc.get_box(a) for a in sample['anns']] if with_gt else []
    radar = radar_points(nusc, sample)
    for b in boxes:
      state.trails.setdefault(b.token, []).append(b.center.copy())
    present = {b.token for b in boxes}
    trails = {t: v for t, v in state.trails.items() if t in present}

    cams = [_camera(nusc, sample, ch, scene_name) for ch in cameras]
    panels = []
    for cam in cams:
      image = cv2.imread(cam.path, cv2.IMREAD_COLOR)
      if image is None:
        raise VizError(f'cannot decode image {cam.path}')
      if (image.shape[1], image.shape[0]) != cam.size:
        raise VizError(f'{cam.path} is {image.shape[1]}x{image.shape[0]}, its sample_data '
                       f'says {cam.size[0]}x{cam.size[1]}')
      state.centers[cam.channel] = draw_camera(image, cam, boxes, gt, radar,
                                               state.centers.get(cam.channel, {}), radar_colors)
      s = image.shape[0] / 900.0
      x = _text(image, cam.channel, (16 * s, image.shape[0] - 18 * s), (255, 255, 255), 0.8 * s)
      _text(image, 'arrows: image motion since the previous frame', (x + 12 * s,
            image.shape[0] - 18 * s), (200, 200, 200), 0.55 * s)
      panels.append(image)
    grid = _grid(panels)
    side = grid.shape[0]
    bev = draw_bev(BevGeometry(side, bev_extent), cams[0].ego_pose, cams, boxes, gt, radar,
                   trails, radar_colors)
    s = side / 900.0
    x = _text(bev, 'bird\'s-eye view', (16 * s, 34 * s), (255, 255, 255), 0.8 * s)
    _text(bev, f'(ego frame, +-{bev_extent:g} m)', (x + 4 * s, 34 * s), (170, 170, 170), 0.55 * s)
    _colorbar(bev, radar_colors, (16 * s, side - 60 * s), s)
    if with_gt:
      _text(bev, 'grey: ground truth', (side - 250 * s, side - 24 * s), GT_COLOR, 0.55 * s)
    picture = np.concatenate([grid, bev], 1)
    _text(picture, f'{scene_name}  frame {frame + 1}/{len(tokens)}  {len(boxes)} tracks',
          (16 * s, 40 * s), (255, 255, 255), 1.0 * s, bg=(30, 30, 30), pad=int(8 * s))
    if scale != 1.0:
      size = (int(round(picture.shape[1] * scale)), int(round(picture.shape[0] * scale)))
      picture = cv2.resize(picture, size, interpolation=cv2.INTER_AREA)
    yield token, picture


def _write_gif(path, frames: Sequence[np.ndarray], fps: float) -> None:
  """[H,W,3] RGB frames -> a looping GIF.

  Pillow (imageio's GIF backend) with a per-frame fast-octree palette: 7x faster than the
  median-cut default that `imageio.v3.imwrite` applies, and smaller files.
  """
  from PIL import Image  # pylint: disable=g-import-not-at-top
  ims = [Image.fromarray(f).quantize(255, method=Image.Quantize.FASTOCTREE) for f in frames]
  ims[0].save(path, save_all=True, append_images=ims[1:], duration=1000.0 / fps, loop=0)


def render_scene(nusc, results, scene_name: str, out_dir, cameras: Sequence[str] = ('CAM_FRONT',),
                 max_frames: int | None = None, with_gt: bool = True, fmt: str = 'mp4',
                 scale: float = 0.5, fps: float = 2.0, **kwargs) -> dict:
  """Writes out_dir/frames/<scene>_<index>.png and out_dir/<scene>.<fmt>.

  Args:
    nusc: devkit NuScenes; results: `results` of a tracking submission, the whole submission,
      or a path (json file or folder with tracking_results.json);
    fmt: 'mp4' (OpenCV mp4v), 'gif' (Pillow, imageio's GIF backend) or None (PNGs only);
    scale: picture size relative to full resolution; fps: video frame rate (key frames are
      2 Hz); kwargs: min_score, radar_colors, bev_extent of `iter_frames`.
  Returns: {'frames': [PNG paths], 'video': path or None}.
  """
  if fmt not in ('mp4', 'gif', None):
    raise VizError(f"video format must be 'mp4', 'gif' or None, got {fmt!r}")
  if isinstance(results, (str, os.PathLike)):
    results = load_results(results)
  elif isinstance(results.get('results'), Mapping):
    results = results['results']
  out_dir = pathlib.Path(out_dir)
  (out_dir / 'frames').mkdir(parents=True, exist_ok=True)
  video = None if fmt is None else out_dir / f'{scene_name}.{fmt}'
  frames, writes, gif, writer = [], [], [], None
  # PNG encoding (OpenCV releases the GIL) overlaps with drawing the next frames.
  with concurrent.futures.ThreadPoolExecutor(2) as pool:
    for i, (_, picture) in enumerate(iter_frames(nusc, results, scene_name, cameras, max_frames,
                                                 with_gt, scale, **kwargs)):
      path = out_dir / 'frames' / f'{scene_name}_{i:03d}.png'
      writes.append(pool.submit(cv2.imwrite, str(path), picture,
                                [cv2.IMWRITE_PNG_COMPRESSION, 1]))
      frames.append(str(path))
      if fmt == 'gif':
        gif.append(picture[..., ::-1])
      elif fmt == 'mp4':
        if writer is None:
          h, w = picture.shape[:2]
          writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*'mp4v'), fps, (w, h))
          if not writer.isOpened():
            raise VizError(f'OpenCV cannot open an mp4v video writer for {video}')
        writer.write(picture)
    for path, w in zip(frames, writes):
      if not w.result():
        raise VizError(f'OpenCV could not write {path}')
  if writer is not None:
    writer.release()
  if gif:
    _write_gif(video, gif, fps)
  if not frames:
    video = None
  return {'frames': frames, 'video': None if video is None else str(video)}


def run(args) -> int:
  """`cftrack viz --results R --dataroot D --version V --scene NAME --out DIR [--cameras ...]`.

  Reads args.results (a results folder or its tracking_results.json), args.dataroot,
  args.version, args.scene, args.out, args.cameras (a tuple or 'CAM_A,CAM_B'; default
  CAM_FRONT) and, when present, args.max_frames, args.with_gt, args.fmt. Bad input prints one
  line naming it and returns 2.
  """
  from cftrack_jax.data import nuscenes_reader  # pylint: disable=g-import-not-at-top
  cameras = getattr(args, 'cameras', None) or ('CAM_FRONT',)
  if isinstance(cameras, str):
    cameras = tuple(c for c in cameras.split(',') if c)
  version = getattr(args, 'version', None) or 'v1.0-mini'
  try:
    results = load_results(args.results)  # before the slow dataset load
    tables = pathlib.Path(args.dataroot) / version
    if not (tables / 'scene.json').is_file():
      raise VizError(f'no nuScenes tables at {tables} (check --dataroot and --version)')
    nusc = nuscenes_reader.load_nuscenes(version, args.dataroot)
    written = render_scene(nusc, results, args.scene, args.out, cameras=cameras,
                           max_frames=getattr(args, 'max_frames', None),
                           with_gt=getattr(args, 'with_gt', True),
                           fmt=getattr(args, 'fmt', 'mp4'))
  except VizError as e:
    print(f'cftrack viz: error: {e}', file=sys.stderr)
    return 2
  print(f'wrote {len(written["frames"])} frames to {pathlib.Path(args.out) / "frames"}'
        + (f' and {written["video"]}' if written['video'] else ''))
  return 0
