"""Detections from a nuScenes detection results file, for `cftrack track --detections FILE.json`.

Any detector's submission (global frame, nuScenes format) can be tracked by the same association
and state code as the network's outputs: each sample's boxes are moved into the camera frame of
each sequence, kept if they lie in front of the camera and project into the image, and written
into the K slots of `types.Detections` in descending score order. A results file carries no
displacement, so `tracking` is zero (the pixel term then compares the current centre with the
track's); velocities are the file's (global x, y, rotated into the camera frame).
Host side, NumPy.
"""

from __future__ import annotations

import json
import math
import pathlib
import sys
from collections.abc import Iterable, Iterator

import numpy as np
from pyquaternion import Quaternion

from cftrack_jax import geometry
from cftrack_jax import types

MIN_DEPTH = 0.5   # m: boxes closer to the camera plane than this are not projected
# | |q| - 1 | allowed for a box's rotation quaternion: float32 round trips stay far below it, a
# zero or unnormalised quaternion does not (the same tolerance as eval/validate.py).
QUATERNION_TOL = 1e-3


class DetectionsFileError(ValueError):
  """A detections file that cannot be tracked (the message names the file and field)."""


def load_results(path) -> dict:
  """{sample_token: [box, ...]} of a nuScenes detection submission, every box checked.

  A box needs `translation` (3 finite numbers, global m), `size` (3 finite numbers > 0, w l h
  in m), `rotation` (a unit quaternion w x y z: |norm - 1| <= QUATERNION_TOL), `detection_name`
  (one of the 10 classes) and `detection_score` (a number in [0, 1]); `velocity`, when given,
  is 2 numbers (NaN = unknown, read as 0). Anything else is a DetectionsFileError naming the
  file, the sample token, the box index, the field and its value (eval/validate.py's wording).
  """
  path = pathlib.Path(path)
  try:
    data = json.loads(path.read_text())
  except (OSError, json.JSONDecodeError) as e:
    raise DetectionsFileError(f'{path}: not a readable JSON file ({e})') from None
  if not isinstance(data, dict) or not isinstance(data.get('results'), dict):
    raise DetectionsFileError(f'{path}: no "results" mapping of sample tokens to boxes')
  for token, boxes in data['results'].items():
    if not isinstance(boxes, list):
      raise DetectionsFileError(f'{path}: results[{token!r}] = {_show(boxes)}: must be a list '
                                'of boxes')
    for i, b in enumerate(boxes):
      where = f'{path}: results[{token!r}][{i}]'
      if not isinstance(b, dict):
        raise DetectionsFileError(f'{where} = {_show(b)}: a box must be an object')
      for field in ('translation', 'size', 'rotation', 'detection_name', 'detection_score'):
        if field not in b:
          raise DetectionsFileError(f'{where} has no {field!r}')
      problem = next(_box_problems(b), None)
      if problem is not None:
        field, why = problem
        raise DetectionsFileError(f'{where}.{field} = {_show(b[field])}: {why}')
  return data['results']


def check_tokens(results: dict, split_tokens: Iterable[str], path) -> dict:
  """`results` after checking its sample tokens against the tracked split's.

  A file none of whose tokens is in the split (another split or dataset) is a
  DetectionsFileError; tokens of other samples are counted and reported on one warning line
  on stderr (their boxes are not tracked). Returns `results`.
  """
  split = set(split_tokens)
  foreign = [t for t in results if t not in split]
  if len(foreign) == len(results):
    raise DetectionsFileError(
        f'{path}: none of its {len(results)} sample tokens is in the split ({len(split)} '
        f'samples){": " + _first(foreign) if foreign else ""}; is it for another split or '
        'dataset (--split, --dataroot)?')
  if foreign:
    print(f'warning: {path}: {len(foreign)} of its {len(results)} sample tokens are not in the '
          f'split and are ignored: {_first(foreign)}', file=sys.stderr)
  return results


def _number(x) -> bool:
  return isinstance(x, (int, float)) and not isinstance(x, bool)


def _vector(v, n: int, finite: bool = True) -> bool:
  """True if v is a list of n numbers (finite ones, unless finite=False: NaN allowed)."""
  return (isinstance(v, (list, tuple)) and len(v) == n and all(_number(x) for x in v)
          and all(math.isfinite(x) or (not finite and math.isnan(x)) for x in v))


def _box_problems(b: dict) -> Iterator[tuple[str, str]]:
  """Yields (field, why) for each bad value of a box that has every required field."""
  if not _vector(b['translation'], 3):
    yield 'translation', 'must be 3 finite numbers (global x, y, z in m)'
  if not _vector(b['size'], 3):
    yield 'size', 'must be 3 finite numbers (w, l, h in m)'
  elif min(b['size']) <= 0:
    yield 'size', 'every extent must be > 0'
  q = b['rotation']
  if not _vector(q, 4):
    yield 'rotation', 'must be a quaternion of 4 finite numbers (w, x, y, z)'
  elif abs(math.sqrt(sum(c * c for c in q)) - 1) > QUATERNION_TOL:
    yield 'rotation', (f'not a unit quaternion (norm {math.sqrt(sum(c * c for c in q)):.6g}, '
                       f'allowed 1 +- {QUATERNION_TOL:g})')
  if b['detection_name'] not in types.DETECTION_CLASSES:
    yield 'detection_name', 'is not a detection class'
  score = b['detection_score']
  if not (_number(score) and math.isfinite(score) and 0 <= score <= 1):
    yield 'detection_score', 'must be a number in [0, 1]'
  if 'velocity' in b and not _vector(b['velocity'], 2, finite=False):
    yield 'velocity', 'must be 2 numbers (global vx, vy in m/s; NaN = unknown)'


def _show(value, limit: int = 80) -> str:
  text = repr(value)
  return text if len(text) <= limit else text[:limit - 3] + '...'


def _first(tokens: list[str], show: int = 5) -> str:
  more = f', ... (+{len(tokens) - show} more)' if len(tokens) > show else ''
  return ', '.join(tokens[:show]) + more


def frame_detections(boxes: list[dict], calib, cam_to_ego, ego_to_global, image_wh,
                     k: int) -> dict:
  """One frame's boxes as the fields of types.Detections [K] (NumPy)."""
  out = dict(score=np.zeros(k, np.float32), cls=np.full(k, -1, np.int32),
             center=np.zeros((k, 2), np.float32), bbox=np.zeros((k, 4), np.float32),
             tracking=np.zeros((k, 2), np.float32), depth=np.zeros(k, np.float32),
             dim=np.zeros((k, 3), np.float32), rot_y=np.zeros(k, np.float32),
             velocity=np.zeros((k, 3), np.float32), attribute=np.full(k, -1, np.int32),
             location=np.zeros((k, 3), np.float32), valid=np.zeros(k, bool))
  if not boxes:
    return out
  global_to_cam = np.linalg.inv(np.asarray(ego_to_global, np.float64) @ cam_to_ego)
  rows = []
  for b in sorted(boxes, key=lambda b: -b['detection_score']):
    loc = global_to_cam[:3, :3] @ np.asarray(b['translation'], np.float64) + global_to_cam[:3, 3]
    if loc[2] < MIN_DEPTH:
      continue
    w, l, h = b['size']
    rot = global_to_cam[:3, :3] @ Quaternion(b['rotation']).rotation_matrix
    rot_y = float(geometry.rot_y_from_rotation_matrix(rot))
    dim = np.array([h, w, l])
    corners = geometry.box_corners(dim, loc, np.float64(rot_y))
    corners = corners[corners[:, 2] > MIN_DEPTH]
    uv = geometry.project_to_image(corners, np.asarray(calib, np.float64))
    x1, y1 = np.clip(uv.min(0), 0, image_wh)
    x2, y2 = np.clip(uv.max(0), 0, image_wh)
    if x2 - x1 < 1 or y2 - y1 < 1:
      continue
    vel = np.array(list(b.get('velocity', (0.0, 0.0))[:2]) + [0.0])
    attr = b.get('attribute_name', '')
    rows.append(dict(
        score=b['detection_score'], cls=types.DETECTION_CLASSES.index(b['detection_name']),
        center=geometry.project_to_image(loc[None], np.asarray(calib, np.float64))[0],
        bbox=(x1, y1, x2, y2), depth=loc[2], dim=dim, rot_y=rot_y,
        velocity=global_to_cam[:3, :3] @ np.nan_to_num(vel),
        attribute=types.ATTRIBUTES.index(attr) if attr in types.ATTRIBUTES else -1,
        location=loc))
    if len(rows) == k:
      break
  for name in rows[0] if rows else ():
    out[name][:len(rows)] = np.array([r[name] for r in rows])
  out['valid'][:len(rows)] = True
  return out


def sequence_detections(results: dict, frames: types.Frame, sample_tokens, image_wh,
                        k: int) -> types.Detections:
  """Detections [T,K] of one padded sequence (frames [T,...], len(sample_tokens) <= T)."""
  t = np.asarray(frames.valid).shape[0]
  per_frame = []
  for f in range(t):
    boxes = results.get(sample_tokens[f], []) if f < len(sample_tokens) else []
    per_frame.append(frame_detections(boxes, np.asarray(frames.calib[f]),
                                      np.asarray(frames.cam_to_ego[f], np.float64),
                                      np.asarray(frames.ego_to_global[f], np.float64),
                                      image_wh, k))
  return types.Detections(**{n: np.stack([d[n] for d in per_frame]) for n in per_frame[0]})


def replay(params, frame, pre_hm, pre_image, extra: types.Detections) -> types.Detections:
  """A tracker detect_fn that returns the frame's precomputed detections (the scan's `extra`):
  a detections file, or network outputs recorded by `cftrack track` (the ablation)."""
  del params, frame, pre_hm, pre_image
  return extra
