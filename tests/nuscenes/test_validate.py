"""Results validation (cftrack_jax/nuscenes/validate.py) on the real fixture's ground truth as
results (tests/helpers/results.py): a valid file passes; each broken field, missing or foreign
sample, bad meta and oversized sample is named, with the problem list capped; bad splits are
named. (`cftrack eval` refusing before the devkit: tests/evaluation/test_evaluate.py.)
"""

from __future__ import annotations

import copy

from nuscenes.eval.detection.constants import DETECTION_NAMES
import pytest

from cftrack_jax.nuscenes import validate
from cftrack_jax.nuscenes.validate import ResultsError
from tests.helpers import results
from tests.helpers.results import META
from tests.helpers.results import TRACKING_NAMES


def _check(data, kind, tokens, *expected):
  names = TRACKING_NAMES if kind == 'tracking' else DETECTION_NAMES
  with pytest.raises(ResultsError) as info:
    validate.validate_results(data, kind, tokens, names, 'R/x.json')
  message = str(info.value)
  for text in expected:
    assert text in message, message
  return message


def test_valid_ground_truth_passes(real_val_gt, real_val_tokens):
  validate.validate_results(real_val_gt[0], 'tracking', real_val_tokens, TRACKING_NAMES)
  validate.validate_results(real_val_gt[1], 'detection', real_val_tokens, DETECTION_NAMES)


def test_missing_samples_are_listed(real_val_gt, real_val_tokens):
  data = copy.deepcopy(real_val_gt[0])
  for t in real_val_tokens[3:7]:
    del data['results'][t]
  _check(data, 'tracking', real_val_tokens, 'R/x.json',
         f'4 of the {len(real_val_tokens)} samples of the split are missing',
         ', '.join(real_val_tokens[3:7]))


def test_foreign_sample_tokens_are_listed(real_val_gt, real_val_tokens):
  data = copy.deepcopy(real_val_gt[0])
  data['results']['not-a-token'] = []
  _check(data, 'tracking', real_val_tokens, '1 sample tokens are not in the split: not-a-token')


@pytest.mark.parametrize('field, value, why', [
    ('tracking_name', 'van', 'not one of the 7 tracking classes'),
    ('translation', [1.0, float('nan'), 0.0], 'must be 3 finite numbers'),
    ('translation', [1.0, 2.0], 'must be 3 finite numbers'),
    ('size', [1.0, 0.0, 2.0], 'every extent must be > 0'),
    ('rotation', [1.0, 0.0, 0.0], 'quaternion of 4 finite numbers'),
    ('rotation', [2.0, 0.0, 0.0, 0.0], 'not a unit quaternion (norm 2)'),
    ('velocity', [0.0, 0.0, 0.0], 'must be 2 finite numbers'),
    ('velocity', [float('inf'), 0.0], 'must be 2 finite numbers'),
    ('tracking_id', 7, 'must be a string'),
    ('tracking_score', 1.5, 'must be a number in [0, 1]'),
    ('tracking_score', True, 'must be a number in [0, 1]'),
    ('sample_token', 'elsewhere', 'differs from the sample'),
])
def test_bad_tracking_field_is_named(real_val_gt, real_val_tokens, field, value, why):
  data = copy.deepcopy(real_val_gt[0])
  token, box = results.first_box(data, real_val_tokens)
  box[field] = value
  message = _check(data, 'tracking', real_val_tokens,
                   f"results[{token!r}][0].{field} = {value!r}", why)
  assert message.startswith('R/x.json: 1 problem:')


def test_bad_detection_fields_are_named(real_val_gt, real_val_tokens):
  data = copy.deepcopy(real_val_gt[1])
  token, box = results.first_box(data, real_val_tokens)
  box['detection_name'] = 'tram'
  box['attribute_name'] = 'vehicle.flying'
  del box['detection_score']
  _check(data, 'detection', real_val_tokens, 'R/x.json: 3 problems',
         f"results[{token!r}][0].detection_name = 'tram': not one of the 10 detection classes",
         "[0].attribute_name = 'vehicle.flying': not one of",
         "[0].detection_score = '<missing>': missing field")


def test_too_many_boxes_and_bad_meta(real_val_gt, real_val_tokens):
  data = copy.deepcopy(real_val_gt[0])
  token, box = results.first_box(data, real_val_tokens)
  data['results'][token] = [dict(box) for _ in range(501)]
  data['meta']['use_camera'] = 'yes'
  del data['meta']['use_map']
  _check(data, 'tracking', real_val_tokens, '501 boxes, more than the 500 allowed',
         "meta.use_camera = 'yes': must be true or false",
         "meta.use_map = '<missing>': must be true or false")
  _check({'results': {}}, 'tracking', real_val_tokens, '"meta" must be an object')
  _check({'meta': META, 'results': []}, 'tracking', real_val_tokens,
         '"results" must be an object')
  _check({'meta': META, 'results': {t: [] for t in real_val_tokens}}, 'tracking',
         real_val_tokens, 'no box at all')
  data = copy.deepcopy(real_val_gt[0])
  first, second = real_val_tokens[:2]
  data['results'][first] = {'boxes': []}
  data['results'][second] = ['box']
  _check(data, 'tracking', real_val_tokens, f"results[{first!r}] = {{'boxes': []}}: must be a list",
         f"results[{second!r}][0] = 'box': a box must be an object")


def test_problem_list_is_capped_but_counted(real_val_gt, real_val_tokens):
  data = copy.deepcopy(real_val_gt[0])
  n = 0
  for t in real_val_tokens:
    for b in data['results'][t]:
      b['tracking_score'] = -1.0
      n += 1
  assert n > validate.MAX_PROBLEMS
  message = _check(data, 'tracking', real_val_tokens,
                   f'{n} problems (the first {validate.MAX_PROBLEMS} listed)')
  assert message.count('\n  - ') == validate.MAX_PROBLEMS


def test_split_errors(real_nusc):
  with pytest.raises(ResultsError, match="split 'val' belongs to v1.0-trainval"):
    validate.split_sample_tokens(real_nusc, 'val')
  with pytest.raises(ResultsError, match="split 'mini_train' selects no sample"):
    validate.split_sample_tokens(real_nusc, 'mini_train')
  with pytest.raises(ResultsError, match="unknown split 'nightly'"):
    validate.split_sample_tokens(real_nusc, 'nightly')
