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

from collections.abc import Iterable
import pathlib
import sys

import numpy as np
from pyquaternion import Quaternion

from cftrack_jax.core import errors
from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.nuscenes import results_format

MIN_DEPTH = 0.5   # m: boxes closer to the camera plane than this are not projected
# | |q| - 1 | allowed for a box's rotation quaternion (what `cftrack eval` accepts too).
QUATERNION_TOL = results_format.QUATERNION_TOL
# The fields of a box that the tracker reads (`velocity` too, when given; NaN = unknown).
READS = ('translation', 'size', 'rotation', 'detection_name', 'detection_score')


class DetectionsFileError(errors.CftrackError, ValueError):
  """A detections file that cannot be tracked (the message names the file and field)."""


def load_results(path) -> dict:
  """{sample_token: [box, ...]} of a nuScenes detection submission, every box checked.

  A box needs `translation` (3 finite numbers, global m), `size` (3 finite numbers > 0, w l h
  in m), `rotation` (a unit quaternion w x y z: |norm - 1| <= QUATERNION_TOL), `detection_name`
  (one of the 10 classes) and `detection_score` (a number in [0, 1]); `velocity`, when given,
  is 2 numbers (NaN = unknown, read as 0). The first problem is a DetectionsFileError naming
  the file, the sample token, the box index, the field and its value (results_format's checks:
  the rules of `cftrack eval`).
  """
  path = pathlib.Path(path)
  results = results_format.results_of(results_format.load_json(path, DetectionsFileError), path,
                                      DetectionsFileError)
  problem = next(results_format.results_problems(results, 'detection', types.DETECTION_CLASSES,
                                                 reads=READS), None)
  if problem is not None:
    raise DetectionsFileError(f'{path}: {problem}')
  return results


def check_tokens(results: dict, split_tokens: Iterable[str], path) -> dict:
  """`results` after checking its sample tokens against the tracked split's.

  A file none of whose tokens is in the split (another split or dataset) is a
  DetectionsFileError; tokens of other samples are counted and reported on one warning line
  on stderr (their boxes are not tracked). Returns `results`.
  """
  split = set(split_tokens)
  foreign = [t for t in results if t not in split]
  first = results_format.first
  if len(foreign) == len(results):
    raise DetectionsFileError(
        f'{path}: none of its {len(results)} sample tokens is in the split ({len(split)} '
        f'samples){": " + first(foreign) if foreign else ""}; is it for another split or '
        'dataset (--split, --dataroot)?')
  if foreign:
    print(f'warning: {path}: {len(foreign)} of its {len(results)} sample tokens are not in the '
          f'split and are ignored: {first(foreign)}', file=sys.stderr)
  return results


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
