"""Checks a nuScenes results file before the devkit sees it.

The devkit's evaluators guard their input with bare `assert`s ("Samples in split don't match
samples in predicted tracks.") that name neither the sample nor the box, and they let some bad
values through silently (a NaN velocity turns mAVE and NDS into NaN; a score of 7 shifts every
recall threshold). `validate_results` checks everything the devkit relies on, plus what the
submission format promises, and raises one `ResultsError` that lists what is wrong: the missing
or foreign sample tokens (count and the first few), and for each bad box the file, sample
token, index, field and value.

The format (https://www.nuscenes.org/tracking, /object-detection):
  {"meta": {"use_camera": bool, "use_lidar": bool, "use_radar": bool, "use_map": bool,
            "use_external": bool},
   "results": {sample_token: [box, ...] for every sample of the split}}
with, per box, `sample_token`, `translation` [3] (global frame, m), `size` [3] (w, l, h > 0),
`rotation` [4] (unit quaternion w, x, y, z), `velocity` [2] (global vx, vy, m/s), and
  tracking:  `tracking_id` (str), `tracking_name` (one of the 7 classes), `tracking_score` [0, 1];
  detection: `detection_name` (one of the 10 classes), `detection_score` [0, 1],
             `attribute_name` (a nuScenes attribute or '').
"""

from __future__ import annotations

import json
import math
import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

from nuscenes.eval.detection.constants import ATTRIBUTE_NAMES
from nuscenes.utils import splits as nusc_splits

META_FIELDS = ('use_camera', 'use_lidar', 'use_radar', 'use_map', 'use_external')
BOX_FIELDS = ('sample_token', 'translation', 'size', 'rotation', 'velocity')
KIND_FIELDS = {
    'tracking': ('tracking_id', 'tracking_name', 'tracking_score'),
    'detection': ('detection_name', 'detection_score', 'attribute_name'),
}
# The splits of each kind of nuScenes release, as the devkit's load_gt demands them.
SPLIT_VERSIONS = {
    'train': 'trainval', 'val': 'trainval', 'train_detect': 'trainval', 'train_track': 'trainval',
    'mini_train': 'mini', 'mini_val': 'mini', 'test': 'test'}
QUATERNION_TOL = 1e-3  # | |q| - 1 | allowed (float32 round trips stay far below it).
SHOW = 5  # sample tokens listed per message
MAX_PROBLEMS = 20  # box problems listed per message (all are counted)


class ResultsError(ValueError):
  """Results that the nuScenes evaluation cannot (or must not) score, with what is wrong."""


def split_sample_tokens(nusc, split: str) -> list[str]:
  """The sample tokens of `split` present in `nusc`, in the devkit's (table) order.

  Raises ResultsError for a split the devkit cannot evaluate against this release: unknown, of
  another version (mini_val on v1.0-trainval), or without a single sample in this dataroot.
  """
  predefined = nusc_splits.create_splits_scenes()
  if split in predefined:
    suffix = SPLIT_VERSIONS.get(split)
    if suffix is not None and not nusc.version.endswith(suffix):
      raise ResultsError(f'split {split!r} belongs to v1.0-{suffix}, not to {nusc.version}')
    scenes = set(predefined[split])
  else:
    try:
      scenes = set(nusc_splits.get_scenes_of_custom_split(split, nusc))
    except ValueError as e:
      raise ResultsError(
          f'unknown split {split!r}: not one of {sorted(predefined)} and no custom split '
          f'({e})') from None
  names = {s['token']: s['name'] for s in nusc.scene}
  tokens = [s['token'] for s in nusc.sample if names[s['scene_token']] in scenes]
  if not tokens:
    raise ResultsError(f'split {split!r} selects no sample of {nusc.version} in {nusc.dataroot}')
  return tokens


def load_json(path: str | os.PathLike) -> Any:
  """The parsed JSON at `path`; ResultsError naming the file when it is unreadable."""
  try:
    with open(path) as f:
      return json.load(f)
  except OSError as e:
    raise ResultsError(f'{path}: cannot read: {e.strerror}') from None
  except json.JSONDecodeError as e:
    raise ResultsError(f'{path}: not valid JSON: {e}') from None


def validate_results(data: Any, kind: str, split_tokens: Sequence[str], class_names: Sequence[str],
                     path: str | os.PathLike = '<results>', max_boxes: int = 500) -> None:
  """Raises ResultsError unless `data` is a complete, well-formed results dict for the split.

  Args:
    data: the parsed results file.
    kind: 'tracking' or 'detection'.
    split_tokens: every sample token of the evaluated split (see `split_sample_tokens`).
    class_names: the evaluation config's classes (tracking_names / class_names).
    path: the file name used in the messages.
    max_boxes: the config's max_boxes_per_sample.
  """
  if kind not in KIND_FIELDS:
    raise ValueError(f'kind must be one of {sorted(KIND_FIELDS)}, not {kind!r}')
  path = str(path)
  if not isinstance(data, Mapping):
    raise ResultsError(f'{path}: the top level must be an object with "meta" and "results", '
                       f'not {type(data).__name__}')
  problems = _meta_problems(data.get('meta'))
  results = data.get('results')
  if not isinstance(results, Mapping):
    problems.append(f'"results" must be an object {{sample_token: [box, ...]}}, not '
                    f'{_show(results)}')
    _raise(path, problems, len(problems))
  problems += _coverage_problems(results, split_tokens)

  shown, count, n_boxes = [], 0, 0
  classes = frozenset(class_names)
  for token, boxes in results.items():
    where = f'results[{token!r}]'
    if not isinstance(boxes, list):
      issues = [f'{where} = {_show(boxes)}: must be a list of boxes']
    else:
      n_boxes += len(boxes)
      issues = [f'{where} has {len(boxes)} boxes, more than the {max_boxes} allowed'
               ] if len(boxes) > max_boxes else []
      for i, box in enumerate(boxes):
        for field, why in _box_problems(box, token, kind, classes):
          if field:
            issues.append(f'{where}[{i}].{field} = {_show(box.get(field, "<missing>"))}: {why}')
          else:
            issues.append(f'{where}[{i}] = {_show(box)}: {why}')
    count += len(issues)
    shown += issues[:MAX_PROBLEMS - len(shown)]
  if not n_boxes and not count:
    problems.append('no box at all: the devkit cannot evaluate an empty submission')
  _raise(path, problems + shown, len(problems) + count)


def validate_file(path: str | os.PathLike, kind: str, split_tokens: Sequence[str],
                  class_names: Sequence[str], max_boxes: int = 500) -> None:
  """`validate_results` on the JSON file at `path`."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise ResultsError(f'{path}: no such file')
  validate_results(load_json(path), kind, split_tokens, class_names, path, max_boxes)


# ----------------------------------------------------------------------------- the checks
def _meta_problems(meta: Any) -> list[str]:
  if not isinstance(meta, Mapping):
    return [f'"meta" must be an object with the booleans {", ".join(META_FIELDS)}, not '
            f'{_show(meta)}']
  return [f'meta.{k} = {_show(meta.get(k, "<missing>"))}: must be true or false'
          for k in META_FIELDS if not isinstance(meta.get(k), bool)]


def _coverage_problems(results: Mapping[str, Any], split_tokens: Sequence[str]) -> list[str]:
  split = set(split_tokens)
  missing = [t for t in split_tokens if t not in results]
  foreign = [t for t in results if t not in split]
  problems = []
  if missing:
    problems.append(f'{len(missing)} of the {len(split)} samples of the split are missing '
                    f'(every sample needs an entry, [] for none): {_first(missing)}')
  if foreign:
    problems.append(f'{len(foreign)} sample tokens are not in the split: {_first(foreign)}')
  return problems


def _box_problems(box: Any, token: str, kind: str, classes: frozenset[str]):
  """Yields (field, why) for each problem of one box ('' as field for the box itself)."""
  if not isinstance(box, Mapping):
    yield '', 'a box must be an object'
    return
  missing = [k for k in BOX_FIELDS + KIND_FIELDS[kind] if k not in box]
  for k in missing:
    yield k, 'missing field'
  get = box.get
  if 'sample_token' not in missing and get('sample_token') != token:
    yield 'sample_token', f'differs from the sample {token!r} it is listed under'
  if 'translation' not in missing and not _finite_vector(get('translation'), 3):
    yield 'translation', 'must be 3 finite numbers (global x, y, z in m)'
  if 'size' not in missing:
    size = get('size')
    if not _finite_vector(size, 3):
      yield 'size', 'must be 3 finite numbers (w, l, h in m)'
    elif min(size) <= 0:
      yield 'size', 'every extent must be > 0'
  if 'rotation' not in missing:
    q = get('rotation')
    if not _finite_vector(q, 4):
      yield 'rotation', 'must be a quaternion of 4 finite numbers (w, x, y, z)'
    elif abs(math.sqrt(sum(c * c for c in q)) - 1) > QUATERNION_TOL:
      yield 'rotation', f'not a unit quaternion (norm {math.sqrt(sum(c * c for c in q)):.6g})'
  if 'velocity' not in missing and not _finite_vector(get('velocity'), 2):
    yield 'velocity', 'must be 2 finite numbers (global vx, vy in m/s)'
  if kind == 'tracking':
    name, score = 'tracking_name', 'tracking_score'
    if 'tracking_id' not in missing and not isinstance(get('tracking_id'), str):
      yield 'tracking_id', 'must be a string'
  else:
    name, score = 'detection_name', 'detection_score'
    attribute = get('attribute_name')
    if 'attribute_name' not in missing and attribute != '' and attribute not in ATTRIBUTE_NAMES:
      yield 'attribute_name', f'not one of {list(ATTRIBUTE_NAMES)} or ""'
  if name not in missing and get(name) not in classes:
    yield name, f'not one of the {len(classes)} {kind} classes {sorted(classes)}'
  if score not in missing and not (_number(get(score)) and 0 <= get(score) <= 1):
    yield score, 'must be a number in [0, 1]'


def _number(x: Any) -> bool:
  return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _finite_vector(v: Any, n: int) -> bool:
  return isinstance(v, (list, tuple)) and len(v) == n and all(_number(x) for x in v)


# ----------------------------------------------------------------------------- messages
def _show(value: Any, limit: int = 80) -> str:
  text = repr(value)
  return text if len(text) <= limit else text[:limit - 3] + '...'


def _first(tokens: Sequence[str]) -> str:
  more = f', ... (+{len(tokens) - SHOW} more)' if len(tokens) > SHOW else ''
  return ', '.join(tokens[:SHOW]) + more


def _raise(path: str, problems: list[str], count: int) -> None:
  if not problems:
    return
  shown = f' (the first {len(problems)} listed)' if count > len(problems) else ''
  lines = '\n'.join(f'  - {p}' for p in problems)
  raise ResultsError(f'{path}: {count} problem{"s" * (count != 1)}{shown}:\n{lines}')
