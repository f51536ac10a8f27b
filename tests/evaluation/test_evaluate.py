"""Tests of cftrack_jax/evaluation/evaluate.py, cftrack_jax/nuscenes/validate.py and cftrack_jax/evaluation/summary.py.

The reference results are the ground truth itself, built here straight from the devkit's
sample_annotation records (global boxes, instance tokens as ids, nusc.box_velocity, the devkit's
class and attribute maps): the devkit must score them perfectly. The devkit's sequential
TrackingEval on a results file is the reference for `evaluate_tracking` with each of its options
(in-memory results, restricted ground truth, ground truth built once, the process pool). Evaluator runs are
shared through module fixtures; plots (matplotlib, ~20 s) are only rendered in a slow test.
"""

from __future__ import annotations

import argparse
import copy
import json

import numpy as np
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import add_center_dist
from nuscenes.eval.common.loaders import filter_eval_boxes
from nuscenes.eval.common.loaders import load_gt
from nuscenes.eval.detection.constants import DETECTION_NAMES
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.eval.tracking.data_classes import TrackingBox
from nuscenes.eval.tracking.evaluate import TrackingEval
from nuscenes.eval.tracking.loaders import create_tracks
from nuscenes.eval.tracking.utils import category_to_tracking_name
import pytest

from cftrack_jax.evaluation import evaluate as ev_lib
from cftrack_jax.evaluation import summary as summary_lib
from cftrack_jax.nuscenes import validate
from cftrack_jax.nuscenes.validate import ResultsError

VERSION = 'v1.0-mini'
SPLIT = 'mini_val'
TRACKING_NAMES = tuple(config_factory('tracking_nips_2019').tracking_names)
META = dict(use_camera=True, use_lidar=False, use_radar=True, use_map=False, use_external=False)


# ----------------------------------------------------------------------------- ground truth
def _annotations(nusc, token):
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
    for ann in _annotations(nusc, token):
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
    for ann in _annotations(nusc, token):
      name = category_to_detection_name(ann['category_name'])
      if name is None:
        continue
      attrs = [attribute[a] for a in ann['attribute_tokens']]
      boxes.append(dict(_box(ann, token, _velocity(nusc, ann)), detection_name=name,
                        detection_score=float(rng.uniform(0.2, 1.0)),
                        attribute_name=attrs[0] if attrs else ''))
    results[token] = boxes
  return dict(meta=dict(META), results=results)


def classes_in(results, field):
  return {b[field] for boxes in results['results'].values() for b in boxes}


def shuffle_ids(results, tokens):
  """On every other sample, cycles the ids among the instances of each class (switches)."""
  out = copy.deepcopy(results)
  for k, token in enumerate(tokens):
    if k % 2:
      for name in TRACKING_NAMES:
        boxes = [b for b in out['results'][token] if b['tracking_name'] == name]
        ids = [b['tracking_id'] for b in boxes]
        for b, new in zip(boxes, ids[1:] + ids[:1]):
          b['tracking_id'] = new
  return out


def write(folder, tracking=None, detection=None):
  folder.mkdir(parents=True, exist_ok=True)
  for name, content in (('tracking_results.json', tracking),
                        ('detection_results.json', detection)):
    if content is not None:
      (folder / name).write_text(json.dumps(content))
  return folder


@pytest.fixture(scope='module')
def tokens(real_nusc):
  return validate.split_sample_tokens(real_nusc, SPLIT)


@pytest.fixture(scope='module')
def gt(real_nusc, tokens):
  return gt_tracking(real_nusc, tokens), gt_detection(real_nusc, tokens)


@pytest.fixture(scope='module')
def gt_run(real_root, real_nusc, gt, tmp_path_factory):
  folder = write(tmp_path_factory.mktemp('gt'), *gt)
  metrics = ev_lib.evaluate(folder, real_root, VERSION, SPLIT, processes=1, nusc=real_nusc,
                            render=False)
  return folder, metrics


@pytest.fixture(scope='module')
def shuffled_sequential(real_nusc, gt, tokens, tmp_path_factory):
  """The devkit's own TrackingEval, as its main() would run it, on shuffled ids."""
  folder = write(tmp_path_factory.mktemp('shuffled'), tracking=shuffle_ids(gt[0], tokens))
  return folder, ev_lib.evaluate_tracking(folder / 'tracking_results.json', real_nusc, SPLIT,
                                          folder / 'seq', processes=1, render=False)


# ----------------------------------------------------------------------------- evaluation
def test_ground_truth_scores_perfectly(gt_run, gt):
  folder, metrics = gt_run
  assert json.loads((folder / 'metrics.json').read_text()) == metrics
  trk, det = metrics['tracking'], metrics['detection']
  assert set(trk) == {'amota', 'amotp', 'mota', 'motp', 'motar', 'recall', 'ids', 'frag',
                      'per_class_amota'}
  assert set(det) == {'map', 'nds', 'mate', 'mase', 'maoe', 'mave', 'maae', 'per_class_ap'}
  assert trk['amota'] == pytest.approx(1.0) and trk['mota'] == pytest.approx(1.0)
  assert trk['recall'] == pytest.approx(1.0) and trk['motar'] == pytest.approx(1.0)
  assert trk['ids'] == 0 and trk['frag'] == 0 and trk['amotp'] < 1e-3
  # The devkit gives AP 0 (and TP errors 1) to a class absent from the split: mAP counts it.
  present_det = classes_in(gt[1], 'detection_name')
  assert list(det['per_class_ap']) == list(DETECTION_NAMES)
  assert {c for c, ap in det['per_class_ap'].items() if ap == pytest.approx(1.0)} == present_det
  assert {c for c, ap in det['per_class_ap'].items() if ap == 0.0} == (
      set(DETECTION_NAMES) - present_det)
  assert det['map'] == pytest.approx(len(present_det) / len(DETECTION_NAMES))
  assert det['mate'] == pytest.approx(1 - len(present_det) / len(DETECTION_NAMES), abs=1e-6)
  # Classes with ground truth in the scene score AMOTA 1; the others have no score (null).
  present_trk = classes_in(gt[0], 'tracking_name')
  assert {c for c, v in trk['per_class_amota'].items() if v is not None} == present_trk
  assert all(trk['per_class_amota'][c] == pytest.approx(1.0) for c in present_trk)
  # The devkit's own files are kept beside, and agree.
  devkit = json.loads((folder / 'devkit' / 'tracking' / 'metrics_summary.json').read_text())
  assert devkit['amota'] == pytest.approx(trk['amota']) and devkit['meta'] == META
  devkit = json.loads((folder / 'devkit' / 'detection' / 'metrics_summary.json').read_text())
  assert devkit['nd_score'] == pytest.approx(det['nds'])


def test_summary_tables(gt_run):
  folder, metrics = gt_run
  text = (folder / 'summary.md').read_text()
  assert text == summary_lib.summary(metrics, text.splitlines()[0][2:])
  lines = text.splitlines()
  header = lines.index('| AMOTA↑ | AMOTP↓ | MOTA↑ | MOTP↓ | MOTAR↑ | Recall↑ | IDS↓ | FRAG↓ |')
  assert lines[header + 2].startswith('| 1.000 | 0.000 | 1.000 | 0.000 | 1.000 | 1.000 | 0 | 0 |')
  per_class = lines.index('| bicycle | bus | car | motorcycle | pedestrian | trailer | truck |')
  cells = lines[per_class + 2].strip('|').split('|')
  expect = ['-' if metrics['tracking']['per_class_amota'][c] is None else '1.000'
            for c in sorted(TRACKING_NAMES)]
  assert [c.strip() for c in cells] == expect
  assert '| mAP↑ | NDS↑ | mATE↓ | mASE↓ | mAOE↓ | mAVE↓ | mAAE↓ |' in lines
  assert '| ' + ' | '.join(DETECTION_NAMES) + ' |' in lines


def test_shuffled_ids_lower_amota(shuffled_sequential, gt_run):
  _, (metrics, _) = shuffled_sequential
  amota, ids = metrics.compute_metric('amota'), metrics.compute_metric('ids')
  assert amota < gt_run[1]['tracking']['amota'] - 0.05
  assert ids > 10


@pytest.mark.parametrize('start_method', ['fork', 'forkserver'])
def test_parallel_equals_devkit_sequential(shuffled_sequential, real_nusc, start_method):
  folder, (seq_metrics, seq_md) = shuffled_sequential
  metrics, md = ev_lib.evaluate_tracking(folder / 'tracking_results.json', real_nusc, SPLIT,
                                         folder / start_method, processes=2, render=False,
                                         start_method=start_method)
  for cls, per_metric in seq_md.serialize().items():  # every threshold of every class
    for name, values in per_metric.items():
      np.testing.assert_array_equal(md[cls].get_metric(name), values, err_msg=f'{cls} {name}')
  for name, per_class in seq_metrics.label_metrics.items():
    np.testing.assert_array_equal(list(metrics.label_metrics[name].values()),
                                  list(per_class.values()), err_msg=name)
  assert metrics.compute_metric('amota') == seq_metrics.compute_metric('amota')


def test_sequential_is_the_devkit(shuffled_sequential, real_root):
  """evaluate_tracking(processes=1) is TrackingEval.evaluate on its own NuScenes."""
  folder, (metrics, _) = shuffled_sequential
  ev = TrackingEval(config_factory('tracking_nips_2019'), str(folder / 'tracking_results.json'),
                    SPLIT, str(folder / 'devkit_own'), VERSION, str(real_root), verbose=False)
  reference, _ = ev.evaluate()
  assert json.dumps(reference.label_metrics) == json.dumps(metrics.label_metrics)


def test_aggregate_tracking_matches_devkit(shuffled_sequential):
  _, (metrics, md) = shuffled_sequential
  again = ev_lib.aggregate_tracking(config_factory('tracking_nips_2019'), md)
  assert json.dumps(again.label_metrics) == json.dumps(metrics.label_metrics)


# ----------------------------------------------------------------------------- one scorer, options
@pytest.fixture(scope='module')
def restriction(real_nusc, tokens):
  """(sample, instance) pairs to cut the ground truth to: all but every other instance's on
  every third sample, so that the devkit interpolates its tracks over the gaps."""
  instances = sorted({ann['instance_token'] for token in tokens
                      for ann in _annotations(real_nusc, token)})
  gappy = set(instances[::2])
  return {(token, ann['instance_token']) for k, token in enumerate(tokens)
          for ann in _annotations(real_nusc, token)
          if not (k % 3 == 1 and ann['instance_token'] in gappy)}


@pytest.fixture(scope='module')
def devkit_reference(shuffled_sequential, real_nusc, real_root, restriction):
  """The devkit's own sequential TrackingEval on the shuffled-id file: as it is, and with its
  ground truth rebuilt by its own steps and cut to `restriction` before create_tracks."""
  folder, _ = shuffled_sequential
  cfg = config_factory('tracking_nips_2019')
  out = {}
  for name in ('all', 'restricted'):
    ev = TrackingEval(cfg, str(folder / 'tracking_results.json'), SPLIT,
                      str(folder / f'devkit_{name}'), VERSION, str(real_root), verbose=False)
    if name == 'restricted':
      boxes = load_gt(real_nusc, SPLIT, TrackingBox, verbose=False)
      boxes = filter_eval_boxes(real_nusc, add_center_dist(real_nusc, boxes), cfg.class_range)
      kept = EvalBoxes()
      for token in boxes.sample_tokens:
        kept.add_boxes(token, [b for b in boxes[token]
                               if (token, b.tracking_id) in restriction])
      ev.tracks_gt = create_tracks(kept, real_nusc, SPLIT, gt=True)
    out[name] = ev.evaluate()
  return out


@pytest.fixture(scope='module')
def ground_truths(real_nusc, restriction):
  """The split's ground truth built once, as it is and restricted (reused by every option)."""
  return {'all': ev_lib.tracking_ground_truth(real_nusc, SPLIT),
          'restricted': ev_lib.tracking_ground_truth(real_nusc, SPLIT, restriction)}


@pytest.mark.parametrize('source,restricted,precomputed,processes', [
    ('dict', False, False, 1),        # in memory
    ('file', True, False, 1),         # restricted
    ('file', False, True, 1),         # precomputed ground truth
    ('dict', True, True, 1),          # the association study's call
    ('dict', True, True, 2),          # ... with the process pool
    ('file', False, False, 2),
])
def test_evaluate_tracking_options_give_the_devkit_numbers(
    shuffled_sequential, devkit_reference, ground_truths, restriction, real_nusc, source,
    restricted, precomputed, processes):
  folder, _ = shuffled_sequential
  path = folder / 'tracking_results.json'
  results = json.loads(path.read_text()) if source == 'dict' else path
  kind = 'restricted' if restricted else 'all'
  kw = (dict(gt=ground_truths[kind]) if precomputed
        else dict(restrict=restriction if restricted else None))
  metrics, md = ev_lib.evaluate_tracking(results, real_nusc, SPLIT, processes=processes, **kw)
  want_metrics, want_md = devkit_reference[kind]
  for cls, per_metric in want_md.serialize().items():  # every threshold of every class
    for name, values in per_metric.items():
      np.testing.assert_array_equal(md[cls].get_metric(name), values, err_msg=f'{cls} {name}')
  assert json.dumps(metrics.label_metrics) == json.dumps(want_metrics.label_metrics)


def test_restriction_changes_the_score(devkit_reference, ground_truths):
  amota = {k: m.compute_metric('amota') for k, (m, _) in devkit_reference.items()}
  assert amota['restricted'] != amota['all']
  assert ground_truths['restricted'].restricted and not ground_truths['all'].restricted


def test_evaluate_tracking_refuses_mixed_options(gt, ground_truths, restriction, real_nusc,
                                                  synth_nusc, tokens):
  with pytest.raises(ValueError, match='restrict or gt'):
    ev_lib.evaluate_tracking(gt[0], real_nusc, SPLIT, gt=ground_truths['all'],
                             restrict=restriction)
  with pytest.raises(ValueError, match='ground truth given'):
    ev_lib.evaluate_tracking(gt[0], synth_nusc, SPLIT, gt=ground_truths['all'])
  with pytest.raises(ValueError, match='render needs an out_dir'):
    ev_lib.evaluate_tracking(gt[0], real_nusc, SPLIT, render=True, gt=ground_truths['all'])
  partial = dict(gt[0], results={t: gt[0]['results'][t] for t in tokens[1:]})
  with pytest.raises(ResultsError, match='1 missing'):
    ev_lib.evaluate_tracking(partial, real_nusc, SPLIT, gt=ground_truths['all'])


def test_pool_start_method_avoids_fork_after_jax():
  import sys  # pylint: disable=g-import-not-at-top
  method = ev_lib.pool_start_method()
  assert method in ('fork', 'forkserver', 'spawn')
  assert ('jax' in sys.modules) == (method != 'fork')


def test_third_party_detections_match_the_fixture_readme(real_root, real_nusc, tmp_path):
  """The fixture's README: the devkit scores its PointPillars file mAP 0.080, NDS 0.106."""
  source = real_root / 'results' / 'trelpy_pointpillars_lidar_det_scene-0916.json'
  (tmp_path / 'detection_results.json').write_text(source.read_text())
  metrics = ev_lib.evaluate(tmp_path, real_root, VERSION, SPLIT, nusc=real_nusc, render=False)
  assert set(metrics) == {'detection'}
  assert round(metrics['detection']['map'], 3) == 0.080
  assert round(metrics['detection']['nds'], 3) == 0.106


@pytest.mark.slow
def test_plots_rendered(gt_run, real_root, real_nusc, gt, tmp_path):
  folder = write(tmp_path / 'R', *gt)
  ev_lib.evaluate(folder, real_root, VERSION, SPLIT, nusc=real_nusc)
  tracking = {p.name for p in (folder / 'plots' / 'tracking').iterdir()}
  detection = {p.name for p in (folder / 'plots' / 'detection').iterdir()}
  assert {'summary.pdf', 'mota.pdf', 'ids.pdf'} <= tracking
  assert {'summary.pdf', 'car_pr.pdf', 'car_tp.pdf', 'dist_pr_2.0.pdf'} <= detection
  assert all((folder / 'plots' / k / n).stat().st_size > 1000
             for k, names in (('tracking', tracking), ('detection', detection)) for n in names)


def test_synthetic_world_ground_truth(synth_root, synth_nusc, tmp_path):
  tokens = validate.split_sample_tokens(synth_nusc, SPLIT)
  detection = gt_detection(synth_nusc, tokens)
  folder = write(tmp_path, gt_tracking(synth_nusc, tokens), detection)
  metrics = ev_lib.evaluate(folder, synth_root, VERSION, SPLIT, nusc=synth_nusc, render=False)
  assert metrics['tracking']['amota'] == pytest.approx(1.0)
  assert metrics['tracking']['ids'] == 0
  present = classes_in(detection, 'detection_name')
  assert {c for c, ap in metrics['detection']['per_class_ap'].items()
          if ap == pytest.approx(1.0)} == present
  assert metrics['detection']['map'] == pytest.approx(len(present) / len(DETECTION_NAMES))


# ----------------------------------------------------------------------------- validation
def _check(data, kind, tokens, *expected):
  names = TRACKING_NAMES if kind == 'tracking' else DETECTION_NAMES
  with pytest.raises(ResultsError) as info:
    validate.validate_results(data, kind, tokens, names, 'R/x.json')
  message = str(info.value)
  for text in expected:
    assert text in message, message
  return message


def test_valid_ground_truth_passes(gt, tokens):
  validate.validate_results(gt[0], 'tracking', tokens, TRACKING_NAMES)
  validate.validate_results(gt[1], 'detection', tokens, DETECTION_NAMES)


def test_missing_samples_are_listed(gt, tokens):
  data = copy.deepcopy(gt[0])
  for t in tokens[3:7]:
    del data['results'][t]
  _check(data, 'tracking', tokens, 'R/x.json', f'4 of the {len(tokens)} samples of the split '
         'are missing', ', '.join(tokens[3:7]))


def test_foreign_sample_tokens_are_listed(gt, tokens):
  data = copy.deepcopy(gt[0])
  data['results']['not-a-token'] = []
  _check(data, 'tracking', tokens, '1 sample tokens are not in the split: not-a-token')


def _first_box(data, tokens):
  token = next(t for t in tokens if data['results'][t])
  return token, data['results'][token][0]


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
def test_bad_tracking_field_is_named(gt, tokens, field, value, why):
  data = copy.deepcopy(gt[0])
  token, box = _first_box(data, tokens)
  box[field] = value
  message = _check(data, 'tracking', tokens, f"results[{token!r}][0].{field} = {value!r}", why)
  assert message.startswith('R/x.json: 1 problem:')


def test_bad_detection_fields_are_named(gt, tokens):
  data = copy.deepcopy(gt[1])
  token, box = _first_box(data, tokens)
  box['detection_name'] = 'tram'
  box['attribute_name'] = 'vehicle.flying'
  del box['detection_score']
  _check(data, 'detection', tokens, 'R/x.json: 3 problems',
         f"results[{token!r}][0].detection_name = 'tram': not one of the 10 detection classes",
         "[0].attribute_name = 'vehicle.flying': not one of",
         "[0].detection_score = '<missing>': missing field")


def test_too_many_boxes_and_bad_meta(gt, tokens):
  data = copy.deepcopy(gt[0])
  token, box = _first_box(data, tokens)
  data['results'][token] = [dict(box) for _ in range(501)]
  data['meta']['use_camera'] = 'yes'
  del data['meta']['use_map']
  _check(data, 'tracking', tokens, '501 boxes, more than the 500 allowed',
         "meta.use_camera = 'yes': must be true or false",
         "meta.use_map = '<missing>': must be true or false")
  _check({'results': {}}, 'tracking', tokens, '"meta" must be an object')
  _check({'meta': META, 'results': []}, 'tracking', tokens, '"results" must be an object')
  _check({'meta': META, 'results': {t: [] for t in tokens}}, 'tracking', tokens, 'no box at all')
  data = copy.deepcopy(gt[0])
  data['results'][tokens[0]] = {'boxes': []}
  data['results'][tokens[1]] = ['box']
  _check(data, 'tracking', tokens, f"results[{tokens[0]!r}] = {{'boxes': []}}: must be a list",
         f"results[{tokens[1]!r}][0] = 'box': a box must be an object")


def test_problem_list_is_capped_but_counted(gt, tokens):
  data = copy.deepcopy(gt[0])
  n = 0
  for t in tokens:
    for b in data['results'][t]:
      b['tracking_score'] = -1.0
      n += 1
  assert n > validate.MAX_PROBLEMS
  message = _check(data, 'tracking', tokens,
                   f'{n} problems (the first {validate.MAX_PROBLEMS} listed)')
  assert message.count('\n  - ') == validate.MAX_PROBLEMS


def test_split_errors(real_nusc):
  with pytest.raises(ResultsError, match="split 'val' belongs to v1.0-trainval"):
    validate.split_sample_tokens(real_nusc, 'val')
  with pytest.raises(ResultsError, match="split 'mini_train' selects no sample"):
    validate.split_sample_tokens(real_nusc, 'mini_train')
  with pytest.raises(ResultsError, match="unknown split 'nightly'"):
    validate.split_sample_tokens(real_nusc, 'nightly')


def test_evaluate_refuses_before_the_devkit(gt, tokens, real_root, real_nusc, tmp_path):
  data = copy.deepcopy(gt[0])
  del data['results'][tokens[0]]
  folder = write(tmp_path, tracking=data)
  with pytest.raises(ResultsError, match=f'(?s)tracking_results.json: 1 problem:.*{tokens[0]}'):
    ev_lib.evaluate(folder, real_root, VERSION, SPLIT, nusc=real_nusc)
  assert sorted(p.name for p in folder.iterdir()) == ['tracking_results.json']
  with pytest.raises(ResultsError, match='holds neither tracking_results.json nor'):
    ev_lib.evaluate(tmp_path / 'empty', real_root, VERSION, SPLIT, nusc=real_nusc)
  (tmp_path / 'broken').mkdir()
  (tmp_path / 'broken' / 'detection_results.json').write_text('{"meta": ')
  with pytest.raises(ResultsError, match='detection_results.json: not valid JSON'):
    ev_lib.evaluate(tmp_path / 'broken', real_root, VERSION, SPLIT, nusc=real_nusc)


def test_cli_run_prints_the_refusal(gt, tokens, real_root, tmp_path, capsys):
  data = copy.deepcopy(gt[0])
  _, box = _first_box(data, tokens)
  box['size'] = [1.0, -2.0, 1.0]
  write(tmp_path, tracking=data)
  args = argparse.Namespace(results=str(tmp_path), dataroot=str(real_root), version=VERSION,
                            split=SPLIT)
  assert ev_lib.run(args) == 2
  err = capsys.readouterr().err
  assert err.startswith('cftrack eval: refused: ') and 'size = [1.0, -2.0, 1.0]' in err
