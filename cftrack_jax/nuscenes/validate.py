"""Checks a nuScenes results file before the devkit sees it.

The devkit's evaluators guard their input with bare `assert`s ("Samples in split don't match
samples in predicted tracks.") that name neither the sample nor the box, and they let some bad
values through silently (a NaN velocity turns mAVE and NDS into NaN; a score of 7 shifts every
recall threshold). `validate_results` checks everything the devkit relies on, plus what the
submission format promises (cftrack_jax/nuscenes/results_format.py: the format and the box checks),
and raises one `ResultsError` that lists what is wrong: the missing or foreign sample tokens of the
split (count and the first few), and for each bad box the file, sample token, index, field and
value.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import os
import pathlib
from typing import Any

from nuscenes.utils import splits as nusc_splits

from cftrack_jax.core import errors
from cftrack_jax.nuscenes import results_format
from cftrack_jax.nuscenes.results_format import first
from cftrack_jax.nuscenes.results_format import show

QUATERNION_TOL = results_format.QUATERNION_TOL  # | |q| - 1 | that `cftrack eval` accepts

# The splits of each kind of nuScenes release, as the devkit's load_gt demands them.
SPLIT_VERSIONS = {
    'train': 'trainval', 'val': 'trainval', 'train_detect': 'trainval', 'train_track': 'trainval',
    'mini_train': 'mini', 'mini_val': 'mini', 'test': 'test'}
MAX_PROBLEMS = 20  # box problems listed per message (all are counted)


class ResultsError(errors.CftrackError, ValueError):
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
  if kind not in results_format.KIND_FIELDS:
    raise ValueError(f'kind must be one of {sorted(results_format.KIND_FIELDS)}, not {kind!r}')
  path = str(path)
  if not isinstance(data, Mapping):
    raise ResultsError(f'{path}: the top level must be an object with "meta" and "results", '
                       f'not {type(data).__name__}')
  problems = results_format.meta_problems(data.get('meta'))
  results = data.get('results')
  if not isinstance(results, Mapping):
    problems.append(f'"results" must be an object {{sample_token: [box, ...]}}, not '
                    f'{show(results)}')
    _raise(path, problems, len(problems))
  problems += _coverage_problems(results, split_tokens)

  shown, count = [], 0
  for line in results_format.results_problems(results, kind, frozenset(class_names),
                                              max_boxes=max_boxes):
    count += 1
    shown += [line] if len(shown) < MAX_PROBLEMS else []
  if not count and not any(isinstance(b, list) and b for b in results.values()):
    problems.append('no box at all: the devkit cannot evaluate an empty submission')
  _raise(path, problems + shown, len(problems) + count)


def validate_file(path: str | os.PathLike, kind: str, split_tokens: Sequence[str],
                  class_names: Sequence[str], max_boxes: int = 500) -> None:
  """`validate_results` on the JSON file at `path`."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise ResultsError(f'{path}: no such file')
  data = results_format.load_json(path, ResultsError)
  validate_results(data, kind, split_tokens, class_names, path, max_boxes)


# ----------------------------------------------------------------------------- the checks
def _coverage_problems(results: Mapping[str, Any], split_tokens: Sequence[str]) -> list[str]:
  split = set(split_tokens)
  missing = [t for t in split_tokens if t not in results]
  foreign = [t for t in results if t not in split]
  problems = []
  if missing:
    problems.append(f'{len(missing)} of the {len(split)} samples of the split are missing '
                    f'(every sample needs an entry, [] for none): {first(missing)}')
  if foreign:
    problems.append(f'{len(foreign)} sample tokens are not in the split: {first(foreign)}')
  return problems


# ----------------------------------------------------------------------------- messages
def _raise(path: str, problems: list[str], count: int) -> None:
  if not problems:
    return
  shown = f' (the first {len(problems)} listed)' if count > len(problems) else ''
  lines = '\n'.join(f'  - {p}' for p in problems)
  raise ResultsError(f'{path}: {count} problem{"s" * (count != 1)}{shown}:\n{lines}')
