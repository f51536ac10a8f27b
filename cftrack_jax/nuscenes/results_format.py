"""The nuScenes results format: one definition of a well-formed results file and box.

The format (https://www.nuscenes.org/tracking, /object-detection):
  {"meta": {"use_camera": bool, "use_lidar": bool, "use_radar": bool, "use_map": bool,
            "use_external": bool},
   "results": {sample_token: [box, ...] for every sample of the split}}
with, per box, `sample_token`, `translation` [3] (global frame, m), `size` [3] (w, l, h > 0),
`rotation` [4] (unit quaternion w, x, y, z), `velocity` [2] (global vx, vy, m/s), and
  tracking:  `tracking_id` (str), `tracking_name` (one of the 7 classes), `tracking_score` [0, 1];
  detection: `detection_name` (one of the 10 classes), `detection_score` [0, 1],
             `attribute_name` (a nuScenes attribute or '').

Its readers check a box in one of two ways (`box_problems`):
* a submission, before the devkit scores it (cftrack_jax/nuscenes/validate.py): every field, a
  finite velocity, `sample_token` equal to the sample the box is listed under;
* a file a tool reads (a detector's boxes for `cftrack track --detections`, tracks for
  `cftrack viz`): the fields that tool reads must be there and valid; `velocity`, when given,
  may be NaN (unknown).
A field is valid by the same rule in both (but for the NaN velocity). Every problem is one line
naming the sample token, the box index, the field and its value,
"results['<token>'][<i>].<field> = <value>: <why>" (a missing field of a tool's file:
"results['<token>'][<i>] has no '<field>'"); the callers put the file in front.

Every reader parses the file with `load_json`, which also refuses a key that appears twice in
one object (a sample token listed twice, a box with two `translation`s), naming the file and
the key: plain json.load would keep the last copy and drop the rest without a word.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator, Mapping, Sequence
import json
import math
import os
from typing import Any

from nuscenes.eval.detection.constants import ATTRIBUTE_NAMES

META_FIELDS = ('use_camera', 'use_lidar', 'use_radar', 'use_map', 'use_external')
BOX_FIELDS = ('sample_token', 'translation', 'size', 'rotation', 'velocity')
KIND_FIELDS = {
    'tracking': ('tracking_id', 'tracking_name', 'tracking_score'),
    'detection': ('detection_name', 'detection_score', 'attribute_name'),
}
# | |q| - 1 | allowed for a box's rotation: float32 round trips stay far below it, a zero or
# unnormalised quaternion does not.
QUATERNION_TOL = 1e-3
SHOW = 5  # sample tokens listed per message
_MISSING = 'missing field'


# ----------------------------------------------------------------------------- files
def load_json(path: str | os.PathLike, error: type[Exception] = ValueError) -> Any:
  """The parsed JSON at `path`; `error` naming the file when it is unreadable, not JSON, or
  holds a key twice in one object (json.load would keep the last copy silently: a sample
  token listed twice would lose the boxes of its first list)."""
  repeated: dict[int, tuple[dict, list[str]]] = {}

  def pairs_hook(pairs: list[tuple[str, Any]]) -> dict:
    out = dict(pairs)
    if len(out) != len(pairs):
      seen, twice = set(), []
      for key, _ in pairs:
        if key in seen and key not in twice:
          twice.append(key)
        seen.add(key)
      repeated[id(out)] = (out, twice)   # the object itself keeps its id unique
    return out

  try:
    with open(path) as f:
      data = json.load(f, object_pairs_hook=pairs_hook)
  except OSError as e:
    raise error(f'{path}: cannot read: {e.strerror}') from None
  except json.JSONDecodeError as e:
    raise error(f'{path}: not valid JSON: {e}') from None
  except UnicodeDecodeError as e:
    raise error(f'{path}: not valid JSON: not UTF-8 text ({e.reason} at byte {e.start})'
                ) from None
  if repeated:
    raise error(f'{path}: {_repeated_key(data, repeated)} (JSON keeps only its last copy; '
                'every key of an object must be unique)')
  return data


def _repeated_key(data: Any, repeated: dict[int, tuple[dict, list[str]]]) -> str:
  """Where load_json's first repeated key is: a sample token of "results", a box's field, or
  another object's key."""
  results = data.get('results') if isinstance(data, Mapping) else None
  if isinstance(results, Mapping) and id(results) in repeated:
    twice = repeated[id(results)][1]
    more = f' (and {len(twice) - 1} more: {first(twice[1:])})' if len(twice) > 1 else ''
    return f'results: sample token {twice[0]!r} appears more than once{more}'
  if isinstance(results, Mapping):
    for token, boxes in results.items():
      for i, box in enumerate(boxes if isinstance(boxes, list) else ()):
        if id(box) in repeated:
          return f'results[{token!r}][{i}] has the field {repeated[id(box)][1][0]!r} twice'
  if id(data) in repeated:
    return f'the top level has the key {repeated[id(data)][1][0]!r} twice'
  return f'an object has the key {next(iter(repeated.values()))[1][0]!r} twice'


def results_of(data: Any, path: str | os.PathLike,
               error: type[Exception] = ValueError) -> Mapping[str, Any]:
  """`data['results']` of a parsed results file; `error` naming the file when there is none."""
  if not isinstance(data, Mapping) or not isinstance(data.get('results'), Mapping):
    raise error(f'{path} has no "results" mapping of sample tokens to boxes (the submission '
                'format)')
  return data['results']


def meta_problems(meta: Any) -> list[str]:
  """One line per problem of a submission's "meta" (each flag must be a boolean)."""
  if not isinstance(meta, Mapping):
    return [f'"meta" must be an object with the booleans {", ".join(META_FIELDS)}, not '
            f'{show(meta)}']
  return [f'meta.{k} = {show(meta.get(k, "<missing>"))}: must be true or false'
          for k in META_FIELDS if not isinstance(meta.get(k), bool)]


# ----------------------------------------------------------------------------- boxes
def results_problems(results: Mapping[str, Any], kind: str, classes: Collection[str] = (), *,
                     reads: Sequence[str] | None = None,
                     max_boxes: int | None = None) -> Iterator[str]:
  """Yields one line per problem of the boxes of {sample_token: [box, ...]}, in file order.

  Args: kind, classes, reads: as in `box_problems`; max_boxes: the most boxes a sample may have
  (None: any number).
  """
  for token, boxes in results.items():
    yield from sample_problems(token, boxes, kind, classes, reads=reads, max_boxes=max_boxes)


def sample_problems(token: str, boxes: Any, kind: str, classes: Collection[str] = (), *,
                    reads: Sequence[str] | None = None,
                    max_boxes: int | None = None) -> Iterator[str]:
  """Yields one line per problem of `results[token]` (see `results_problems`)."""
  where = f'results[{token!r}]'
  if not isinstance(boxes, list):
    yield f'{where} = {show(boxes)}: must be a list of boxes'
    return
  if max_boxes is not None and len(boxes) > max_boxes:
    yield f'{where} has {len(boxes)} boxes, more than the {max_boxes} allowed'
  for i, box in enumerate(boxes):
    for field, why in box_problems(box, kind, classes, token, reads=reads):
      if not field:
        yield f'{where}[{i}] = {show(box)}: {why}'
      elif why == _MISSING and reads is not None:
        yield f'{where}[{i}] has no {field!r}'
      else:
        yield f'{where}[{i}].{field} = {show(box.get(field, "<missing>"))}: {why}'


def box_problems(box: Any, kind: str, classes: Collection[str] = (), token: str | None = None,
                 *, reads: Sequence[str] | None = None) -> Iterator[tuple[str, str]]:
  """Yields (field, why) for each problem of one box ('' as field for the box itself).

  Args:
    box: one entry of `results[token]`.
    kind: 'tracking' or 'detection'.
    classes: the allowed tracking_name / detection_name.
    token: the sample token the box is listed under.
    reads: None for a submission box: every field of the format, a finite velocity,
      sample_token == token. Otherwise the fields a tool reads: those must be there and valid,
      `velocity` too when given (NaN = unknown); nothing else is checked.
  """
  if kind not in KIND_FIELDS:
    raise ValueError(f'kind must be one of {sorted(KIND_FIELDS)}, not {kind!r}')
  if not isinstance(box, Mapping):
    yield '', 'a box must be an object'
    return
  fields = BOX_FIELDS + KIND_FIELDS[kind] if reads is None else tuple(reads)
  for field in fields:
    if field not in box:
      yield field, _MISSING
  if reads is not None and 'velocity' in box and 'velocity' not in fields:
    fields += ('velocity',)
  for field in fields:
    if field in box:
      why = _field_problem(field, box[field], kind, classes, token, reads is None)
      if why:
        yield field, why


def _field_problem(field: str, value: Any, kind: str, classes: Collection[str],
                   token: str | None, submission: bool) -> str | None:
  """Why `value` is not a valid `field` of a box, or None."""
  if field == 'sample_token':
    return f'differs from the sample {token!r} it is listed under' if value != token else None
  if field == 'translation':
    return None if _vector(value, 3) else 'must be 3 finite numbers (global x, y, z in m)'
  if field == 'size':
    if not _vector(value, 3):
      return 'must be 3 finite numbers (w, l, h in m)'
    return 'every extent must be > 0' if min(value) <= 0 else None
  if field == 'rotation':
    if not _vector(value, 4):
      return 'must be a quaternion of 4 finite numbers (w, x, y, z)'
    norm = math.sqrt(sum(c * c for c in value))
    if abs(norm - 1) <= QUATERNION_TOL:
      return None
    allowed = '' if submission else f', allowed 1 +- {QUATERNION_TOL:g}'
    return f'not a unit quaternion (norm {norm:.6g}{allowed})'
  if field == 'velocity':
    if submission:
      return None if _vector(value, 2) else 'must be 2 finite numbers (global vx, vy in m/s)'
    return (None if _vector(value, 2, nan=True)
            else 'must be 2 numbers (global vx, vy in m/s; NaN = unknown)')
  if field == 'tracking_id':
    return None if isinstance(value, str) else 'must be a string'
  if field in ('tracking_name', 'detection_name'):
    if value in classes:
      return None
    return (f'not one of the {len(classes)} {kind} classes {sorted(classes)}' if submission
            else f'is not a {kind} class')
  if field in ('tracking_score', 'detection_score'):
    return None if _number(value) and 0 <= value <= 1 else 'must be a number in [0, 1]'
  if field == 'attribute_name':
    if value == '' or value in ATTRIBUTE_NAMES:
      return None
    return f'not one of {list(ATTRIBUTE_NAMES)} or ""'
  raise ValueError(f'{field!r} is not a field of a {kind} box')


def _number(x: Any, nan: bool = False) -> bool:
  """A finite int or float (not a bool); NaN too if `nan`."""
  return (isinstance(x, (int, float)) and not isinstance(x, bool)
          and (math.isfinite(x) or (nan and math.isnan(x))))


def _vector(v: Any, n: int, nan: bool = False) -> bool:
  """A list (or tuple) of n `_number`s."""
  return isinstance(v, (list, tuple)) and len(v) == n and all(_number(x, nan) for x in v)


# ----------------------------------------------------------------------------- messages
def show(value: Any, limit: int = 80) -> str:
  """repr(value), cut to `limit` characters."""
  text = repr(value)
  return text if len(text) <= limit else text[:limit - 3] + '...'


def first(tokens: Sequence[str], n: int = SHOW) -> str:
  """The first n tokens, comma-separated, and how many more there are."""
  more = f', ... (+{len(tokens) - n} more)' if len(tokens) > n else ''
  return ', '.join(tokens[:n]) + more
