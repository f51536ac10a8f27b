"""Host side: tracker frame outputs -> nuScenes tracking / detection results (submission format).

Boxes leave the camera frame through `geometry.camera_boxes_to_global` evaluated in float64
NumPy from each frame's cam_to_ego and ego_to_global. The outputs of all cameras of a sample are
pooled and the 500 best by score kept (nuScenes' limit; no cross-camera NMS, as CenterFusion).
Every sample token of the split appears, with an empty list where nothing was reported.

* tracking: the 7 `types.TRACKING_CLASSES` only; `tracking_id` is the tracker id as a string
  (unique within the scene across cameras, tracking.py); `tracking_score` = the score.
* detection: all 10 classes; `attribute_name` is the predicted attribute when it belongs to the
  class, else the class default below ('' for barrier and traffic_cone); `velocity` global (vx, vy).
"""

from __future__ import annotations

import json
import os
from typing import Iterable, Mapping, Sequence

import numpy as np

from cftrack_jax.core import errors
from cftrack_jax.core import geometry
from cftrack_jax.core import types

MAX_BOXES_PER_SAMPLE = 500
# Attribute used when the predicted one is missing or belongs to another class.
DEFAULT_ATTRIBUTE = {
    'car': 'vehicle.parked', 'truck': 'vehicle.parked', 'bus': 'vehicle.moving',
    'trailer': 'vehicle.parked', 'construction_vehicle': 'vehicle.parked',
    'pedestrian': 'pedestrian.moving', 'motorcycle': 'cycle.without_rider',
    'bicycle': 'cycle.without_rider', 'traffic_cone': '', 'barrier': ''}
META = {'use_camera': True, 'use_lidar': False, 'use_radar': True, 'use_map': False,
        'use_external': False}


class ExportError(errors.CftrackError, ValueError):
  """Inconsistent inputs to the exporter (names the field and the offending value)."""


def _attribute_name(cls_name: str, attribute: int) -> str:
  lo, hi = types.ATTRIBUTE_RANGE[cls_name]
  if lo <= attribute < hi:
    return types.ATTRIBUTES[attribute]
  return DEFAULT_ATTRIBUTE[cls_name]


def sequence_boxes(outputs, cam_to_ego, ego_to_global, sample_tokens: Sequence[str | None],
                   kind: str = 'tracking') -> dict[str, list[dict]]:
  """Result boxes of one (scene, camera) sequence, per sample token.

  Args:
    outputs: tracking.FrameOutput with NumPy-convertible leaves [T,M] (or any object with the
      fields id, score, cls, location, dim, rot_y, velocity, attribute, valid).
    cam_to_ego, ego_to_global: [T,4,4] per frame. sample_tokens: T tokens (None = padding frame).
    kind: 'tracking' or 'detection'.
  Returns: {sample_token: [box dict, ...]} (unsorted, not capped).
  """
  f64 = lambda x: np.asarray(x, np.float64)
  trans, size, rot, vel = geometry.camera_boxes_to_global(
      f64(outputs.location), f64(outputs.dim), f64(outputs.rot_y), f64(outputs.velocity),
      f64(cam_to_ego), f64(ego_to_global))
  return _boxes(outputs, trans, size, rot, vel, sample_tokens, kind)


def world_sequence_boxes(outputs, sample_tokens: Sequence[str | None],
                         kind: str = 'tracking') -> dict[str, list[dict]]:
  """Result boxes of one scene tracked in the global frame (scene_tracking.WorldOutput [T,M]:
  location, dim (h, w, l), yaw about global z, velocity), per sample token; as sequence_boxes."""
  yaw = np.asarray(outputs.yaw, np.float64)
  dim = np.asarray(outputs.dim, np.float64)
  rot = np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], -1)
  return _boxes(outputs, np.asarray(outputs.location, np.float64),
                np.stack([dim[..., 1], dim[..., 2], dim[..., 0]], -1), rot,
                np.asarray(outputs.velocity, np.float64)[..., :2], sample_tokens, kind)


def _boxes(outputs, trans, size, rot, vel, sample_tokens, kind: str) -> dict[str, list[dict]]:
  """{token: [box dict]} of the valid slots [T,M] of `outputs`, global boxes given."""
  if kind not in ('tracking', 'detection'):
    raise ExportError(f"export kind must be 'tracking' or 'detection', got {kind!r}")
  valid = np.asarray(outputs.valid, bool)
  t = valid.shape[0]
  if len(sample_tokens) != t:
    raise ExportError(f'sample_tokens has {len(sample_tokens)} entries, outputs have {t} frames')
  cls = np.asarray(outputs.cls)
  score = np.asarray(outputs.score, np.float64)
  ids = np.asarray(outputs.id)
  attr = np.asarray(outputs.attribute)
  out: dict[str, list[dict]] = {}
  for f in range(t):
    token = sample_tokens[f]
    if token is None:
      if valid[f].any():
        raise ExportError(f'frame {f} has no sample token but reports {valid[f].sum()} boxes')
      continue
    rows = out.setdefault(token, [])
    for j in np.nonzero(valid[f])[0]:
      c = int(cls[f, j])
      if not 0 <= c < len(types.DETECTION_CLASSES):
        raise ExportError(f'frame {f} slot {j}: class index {c} out of range')
      name = types.DETECTION_CLASSES[c]
      box = {
          'sample_token': token,
          'translation': trans[f, j].tolist(),
          'size': np.maximum(size[f, j], 1e-3).tolist(),
          'rotation': rot[f, j].tolist(),
          'velocity': vel[f, j].tolist(),
      }
      if kind == 'tracking':
        if name not in types.TRACKING_CLASSES:
          continue
        box.update(tracking_id=str(int(ids[f, j])), tracking_name=name,
                   tracking_score=float(score[f, j]))
      else:
        box.update(detection_name=name, detection_score=float(score[f, j]),
                   attribute_name=_attribute_name(name, int(attr[f, j])))
      rows.append(box)
  return out


def _pool(per_sequence: Iterable[Mapping[str, list[dict]]], tokens: Iterable[str], kind: str,
          cut: dict | None) -> dict[str, list[dict]]:
  """{token: its boxes} over `tokens`: the sequences' boxes pooled, each sample's 500 best by
  score kept (cut, when given, gets {token: boxes left out}); a box of another token raises."""
  key = 'tracking_score' if kind == 'tracking' else 'detection_score'
  results: dict[str, list[dict]] = {tok: [] for tok in tokens}
  for seq in per_sequence:
    for token, rows in seq.items():
      if token not in results:
        raise ExportError(f'sample token {token!r} is not in the split being exported')
      results[token].extend(rows)
  for token, rows in results.items():
    rows.sort(key=lambda b: -b[key])
    if cut is not None and len(rows) > MAX_BOXES_PER_SAMPLE:
      cut[token] = len(rows) - MAX_BOXES_PER_SAMPLE
    del rows[MAX_BOXES_PER_SAMPLE:]
  return results


def results_dict(per_sequence: Iterable[Mapping[str, list[dict]]], all_sample_tokens: Iterable[str],
                 kind: str = 'tracking', meta: Mapping[str, bool] | None = None,
                 cut: dict | None = None) -> dict:
  """Pools sequences into the submission dict {'meta': ..., 'results': {token: [...]}}.

  Every token of all_sample_tokens is present; a sample keeps its 500 best boxes by score
  (nuScenes' limit); cut, when given, gets {token: boxes left out} of each sample that had
  more. A token produced by a sequence but absent from all_sample_tokens raises ExportError.
  """
  return {'meta': dict(META if meta is None else meta),
          'results': _pool(per_sequence, all_sample_tokens, kind, cut)}


class ResultsWriter:
  """A submission JSON written part by part: the same file as write_results(path,
  results_dict(...)) of all parts at once, byte for byte, with only one part's boxes in memory.

      with ResultsWriter(path, 'tracking') as w:
        for per_sequence, tokens in parts:   # e.g. one scene batch each
          w.add(per_sequence, tokens)

  A part holds whole samples (every box of its tokens; a token in two parts raises ExportError).
  The file is written as PATH.partial and renamed to PATH when the block ends without an error;
  on an error the partial file is removed.
  """

  def __init__(self, path, kind: str = 'tracking', meta: Mapping[str, bool] | None = None):
    if kind not in ('tracking', 'detection'):
      raise ExportError(f"export kind must be 'tracking' or 'detection', got {kind!r}")
    self.path, self.kind, self.meta = os.fspath(path), kind, dict(META if meta is None else meta)
    self._file = None
    self._tokens: set[str] = set()

  def __enter__(self) -> 'ResultsWriter':
    parent = os.path.dirname(self.path)
    if parent:
      os.makedirs(parent, exist_ok=True)
    self._file = open(self.path + '.partial', 'w')
    self._file.write('{"meta": ' + json.dumps(self.meta) + ', "results": {')
    return self

  def add(self, per_sequence: Iterable[Mapping[str, list[dict]]], tokens: Iterable[str],
          cut: dict | None = None) -> None:
    """Writes the samples `tokens` with the boxes of per_sequence (as results_dict's)."""
    part = _pool(per_sequence, tokens, self.kind, cut)
    again = self._tokens.intersection(part)
    if again:
      raise ExportError(f'sample token {sorted(again)[0]!r} was already written to {self.path}')
    for token, rows in part.items():
      self._file.write((', ' if self._tokens else '') + json.dumps(token) + ': '
                       + json.dumps(rows))
      self._tokens.add(token)

  def __exit__(self, exc_type, exc, tb) -> None:
    self._file.write('}}')
    self._file.close()
    if exc_type is None:
      os.replace(self.path + '.partial', self.path)
    else:
      os.remove(self.path + '.partial')


def write_results(path, results: dict) -> None:
  """Writes a results dict as JSON (creates the parent directory)."""
  path = os.fspath(path)
  parent = os.path.dirname(path)
  if parent:
    os.makedirs(parent, exist_ok=True)
  with open(path, 'w') as f:
    json.dump(results, f)
