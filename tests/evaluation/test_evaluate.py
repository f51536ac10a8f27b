"""Tests of cftrack_jax/evaluation/evaluate.py and cftrack_jax/evaluation/summary.py (the results'
validation itself: tests/nuscenes/test_validate.py).

The reference results are the ground truth itself (tests/helpers/results.py, straight from the
devkit's sample_annotation records): the devkit must score them perfectly. The devkit's sequential
TrackingEval on a results file is the reference for `evaluate_tracking` with each of its options
(in-memory results, restricted ground truth, ground truth built once, the process pool).
Evaluator runs are shared through module fixtures; plots (matplotlib, ~20 s) are only rendered in
a slow test.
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
from nuscenes.eval.tracking.data_classes import TrackingBox
from nuscenes.eval.tracking.evaluate import TrackingEval
from nuscenes.eval.tracking.loaders import create_tracks
import pytest

from cftrack_jax.evaluation import evaluate as ev_lib
from cftrack_jax.evaluation import summary as summary_lib
from cftrack_jax.nuscenes import validate
from cftrack_jax.nuscenes.validate import ResultsError
from tests.helpers import results
from tests.helpers.results import META
from tests.helpers.results import TRACKING_NAMES

VERSION = 'v1.0-mini'
SPLIT = 'mini_val'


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


@pytest.fixture(scope='module')
def gt_run(real_root, real_nusc, real_val_gt, tmp_path_factory):
  folder = results.write(tmp_path_factory.mktemp('gt'), *real_val_gt)
  metrics = ev_lib.evaluate(folder, real_root, VERSION, SPLIT, processes=1, nusc=real_nusc,
                            render=False)
  return folder, metrics


@pytest.fixture(scope='module')
def shuffled_sequential(real_nusc, real_val_gt, real_val_tokens, tmp_path_factory):
  """The devkit's own TrackingEval, as its main() would run it, on shuffled ids."""
  folder = results.write(tmp_path_factory.mktemp('shuffled'),
                         tracking=shuffle_ids(real_val_gt[0], real_val_tokens))
  return folder, ev_lib.evaluate_tracking(folder / 'tracking_results.json', real_nusc, SPLIT,
                                          folder / 'seq', processes=1, render=False)


# ----------------------------------------------------------------------------- evaluation
def test_ground_truth_scores_perfectly(gt_run, real_val_gt):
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
  present_det = classes_in(real_val_gt[1], 'detection_name')
  assert list(det['per_class_ap']) == list(DETECTION_NAMES)
  assert {c for c, ap in det['per_class_ap'].items() if ap == pytest.approx(1.0)} == present_det
  assert {c for c, ap in det['per_class_ap'].items() if ap == 0.0} == (
      set(DETECTION_NAMES) - present_det)
  assert det['map'] == pytest.approx(len(present_det) / len(DETECTION_NAMES))
  assert det['mate'] == pytest.approx(1 - len(present_det) / len(DETECTION_NAMES), abs=1e-6)
  # Classes with ground truth in the scene score AMOTA 1; the others have no score (null).
  present_trk = classes_in(real_val_gt[0], 'tracking_name')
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
def restriction(real_nusc, real_val_tokens):
  """(sample, instance) pairs to cut the ground truth to: all but every other instance's on
  every third sample, so that the devkit interpolates its tracks over the gaps."""
  instances = sorted({ann['instance_token'] for token in real_val_tokens
                      for ann in results.annotations(real_nusc, token)})
  gappy = set(instances[::2])
  return {(token, ann['instance_token']) for k, token in enumerate(real_val_tokens)
          for ann in results.annotations(real_nusc, token)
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


def test_evaluate_tracking_refuses_mixed_options(real_val_gt, ground_truths, restriction,
                                                  real_nusc, synth_nusc, real_val_tokens):
  with pytest.raises(ValueError, match='restrict or gt'):
    ev_lib.evaluate_tracking(real_val_gt[0], real_nusc, SPLIT, gt=ground_truths['all'],
                             restrict=restriction)
  with pytest.raises(ValueError, match='ground truth given'):
    ev_lib.evaluate_tracking(real_val_gt[0], synth_nusc, SPLIT, gt=ground_truths['all'])
  with pytest.raises(ValueError, match='render needs an out_dir'):
    ev_lib.evaluate_tracking(real_val_gt[0], real_nusc, SPLIT, render=True,
                             gt=ground_truths['all'])
  partial = dict(real_val_gt[0],
                 results={t: real_val_gt[0]['results'][t] for t in real_val_tokens[1:]})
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
def test_plots_rendered(gt_run, real_root, real_nusc, real_val_gt, tmp_path):
  folder = results.write(tmp_path / 'R', *real_val_gt)
  ev_lib.evaluate(folder, real_root, VERSION, SPLIT, nusc=real_nusc)
  tracking = {p.name for p in (folder / 'plots' / 'tracking').iterdir()}
  detection = {p.name for p in (folder / 'plots' / 'detection').iterdir()}
  assert {'summary.pdf', 'mota.pdf', 'ids.pdf'} <= tracking
  assert {'summary.pdf', 'car_pr.pdf', 'car_tp.pdf', 'dist_pr_2.0.pdf'} <= detection
  assert all((folder / 'plots' / k / n).stat().st_size > 1000
             for k, names in (('tracking', tracking), ('detection', detection)) for n in names)


def test_synthetic_world_ground_truth(synth_root, synth_nusc, tmp_path):
  tokens = validate.split_sample_tokens(synth_nusc, SPLIT)
  detection = results.gt_detection(synth_nusc, tokens)
  folder = results.write(tmp_path, results.gt_tracking(synth_nusc, tokens), detection)
  metrics = ev_lib.evaluate(folder, synth_root, VERSION, SPLIT, nusc=synth_nusc, render=False)
  assert metrics['tracking']['amota'] == pytest.approx(1.0)
  assert metrics['tracking']['ids'] == 0
  present = classes_in(detection, 'detection_name')
  assert {c for c, ap in metrics['detection']['per_class_ap'].items()
          if ap == pytest.approx(1.0)} == present
  assert metrics['detection']['map'] == pytest.approx(len(present) / len(DETECTION_NAMES))


def test_evaluate_refuses_before_the_devkit(real_val_gt, real_val_tokens, real_root, real_nusc,
                                            tmp_path):
  data = copy.deepcopy(real_val_gt[0])
  del data['results'][real_val_tokens[0]]
  folder = results.write(tmp_path, tracking=data)
  with pytest.raises(ResultsError,
                     match=f'(?s)tracking_results.json: 1 problem:.*{real_val_tokens[0]}'):
    ev_lib.evaluate(folder, real_root, VERSION, SPLIT, nusc=real_nusc)
  assert sorted(p.name for p in folder.iterdir()) == ['tracking_results.json']
  with pytest.raises(ResultsError, match='holds neither tracking_results.json nor'):
    ev_lib.evaluate(tmp_path / 'empty', real_root, VERSION, SPLIT, nusc=real_nusc)
  (tmp_path / 'broken').mkdir()
  (tmp_path / 'broken' / 'detection_results.json').write_text('{"meta": ')
  with pytest.raises(ResultsError, match='detection_results.json: not valid JSON'):
    ev_lib.evaluate(tmp_path / 'broken', real_root, VERSION, SPLIT, nusc=real_nusc)


def test_cli_run_prints_the_refusal(real_val_gt, real_val_tokens, real_root, tmp_path, capsys):
  data = copy.deepcopy(real_val_gt[0])
  _, box = results.first_box(data, real_val_tokens)
  box['size'] = [1.0, -2.0, 1.0]
  results.write(tmp_path, tracking=data)
  args = argparse.Namespace(results=str(tmp_path), dataroot=str(real_root), version=VERSION,
                            split=SPLIT)
  assert ev_lib.run(args) == 2
  err = capsys.readouterr().err
  assert err.startswith('cftrack eval: refused: ') and 'size = [1.0, -2.0, 1.0]' in err
