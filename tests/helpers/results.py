"""nuScenes results that are the ground truth itself, built straight from the devkit's
sample_annotation records (global boxes, instance tokens as ids, nusc.box_velocity, the devkit's
class and attribute maps): the devkit must score them perfectly, and every field is valid.

Used by tests/evaluation/test_evaluate.py and tests/nuscenes/test_validate.py (through
tests/conftest.py's real_val_gt).
"""

from __future__ import annotations

import json

import numpy as np
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.eval.tracking.utils import category_to_tracking_name

SPLIT = 'mini_val'
TRACKING_NAMES = tuple(config_factory('tracking_nips_2019').tracking_names)
META = dict(use_camera=True, use_lidar=False, use_radar=True, use_map=False, use_external=False)


def annotations(nusc, token):
  """The sample's annotations that the devkit keeps (it drops boxes with no lidar/radar point)."""
  for ann_token in nusc.get('sample', token)['anns']:
    ann = nusc.get('sample_annotation', ann_token)
    if ann['num_lidar_pts'] + ann['num_radar_pts'] > 0:
      yield ann


def _velocity(nusc, ann):
  v = nusc.box_velocity(ann['token'])[:2]
  return [0.0, 0.0] if np.any(np.isnan(v)) else [float(x) for x in v]


def _box(ann, token, velocity):
  return dict(sample_token=token, translation=list(ann['translation']), size=list(ann['size']),
              rotation=list(ann['rotation']), velocity=velocity)


def gt_tracking(nusc, tokens, seed=0):
  """Tracking results = the ground truth, with a random score per instance."""
  rng = np.random.default_rng(seed)
  scores, results = {}, {}
  for token in tokens:
    boxes = []
    for ann in annotations(nusc, token):
      name = category_to_tracking_name(ann['category_name'])
      if name is None:
        continue
      score = scores.setdefault(ann['instance_token'], float(rng.uniform(0.2, 1.0)))
      boxes.append(dict(_box(ann, token, _velocity(nusc, ann)), tracking_id=ann['instance_token'],
                        tracking_name=name, tracking_score=score))
    results[token] = boxes
  return dict(meta=dict(META), results=results)


def gt_detection(nusc, tokens, seed=0):
  """Detection results = the ground truth (with its attributes), random scores."""
  rng = np.random.default_rng(seed)
  attribute = {a['token']: a['name'] for a in nusc.attribute}
  results = {}
  for token in tokens:
    boxes = []
    for ann in annotations(nusc, token):
      name = category_to_detection_name(ann['category_name'])
      if name is None:
        continue
      attrs = [attribute[a] for a in ann['attribute_tokens']]
      boxes.append(dict(_box(ann, token, _velocity(nusc, ann)), detection_name=name,
                        detection_score=float(rng.uniform(0.2, 1.0)),
                        attribute_name=attrs[0] if attrs else ''))
    results[token] = boxes
  return dict(meta=dict(META), results=results)


def first_box(data, tokens):
  """(token, box) of the first sample of `tokens` with a box in the results `data`."""
  token = next(t for t in tokens if data['results'][t])
  return token, data['results'][token][0]


def write(folder, tracking=None, detection=None):
  """A results folder holding the given tracking / detection results files."""
  folder.mkdir(parents=True, exist_ok=True)
  for name, content in (('tracking_results.json', tracking),
                        ('detection_results.json', detection)):
    if content is not None:
      (folder / name).write_text(json.dumps(content))
  return folder
