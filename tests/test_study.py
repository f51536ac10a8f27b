"""The association study driver (eval/studies/association.py --study) on the small synth world.

The study's fast scorer must give the devkit's own numbers (`evaluate_tracking`, TrackingEval
with the restricted ground truth); the ground truth it feeds (`cftrack track --detections gt`'s
path) must be what the devkit evaluates in the camera's view, by the devkit's own functions; a
tiny study must run end to end and give a finite AMOTA for every reported variant; the selection
rule and the command line are checked by hand.
"""

from __future__ import annotations

import math

import pytest
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.utils.geometry_utils import BoxVisibility

from cftrack_jax import gt_detections
from cftrack_jax import tracking
from eval.studies import association as ab


@pytest.fixture(scope='module')
def val(synth_nusc):
  """The world's one mini_val scene (6 samples): each devkit evaluation costs seconds."""
  return ab.prepare('synth val', synth_nusc, 'mini_val')


def test_score_equals_devkit_tracking_eval(val, synth_nusc, synth_root, tmp_path):
  train = val
  cfg = tracking.TrackConfig.from_config(ab.STUDY_BASE, beta=4.0, delta=4.0, max_age=1,
                                         propagate=True)
  nz = gt_detections.Noise.create(**dict(ab.STUDY_NOISE, seed=3))
  results = ab.track_results(train, cfg, nz)
  want = ab.evaluate_tracking(results, synth_root, 'v1.0-mini', 'mini_val', tmp_path,
                              train.restrict, nusc=synth_nusc)
  got = ab.score(train, results)
  assert 0.0 < got['amota'] < 1.0   # the noise makes it imperfect, the tracker makes it useful
  for key in ('amota', 'amotp', 'mota', 'ids', 'frag', 'recall', 'tp', 'fp', 'fn'):
    assert got[key] == pytest.approx(want[key], nan_ok=True), key


def test_study_feeds_what_the_devkit_evaluates_in_view(val, synth_nusc):
  """The fed (sample, instance) pairs are, by the devkit's own functions, every annotation of
  the 10 classes with a lidar or radar point that the camera sees (a corner in the image,
  BoxVisibility.ANY): no occlusion filter, no box cut."""
  want = set()
  for seq in val.sequences:
    for token in seq.sample_tokens:
      sample = synth_nusc.get('sample', token)
      _, boxes, _ = synth_nusc.get_sample_data(sample['data'][seq.camera],
                                               box_vis_level=BoxVisibility.ANY)
      for b in boxes:
        a = synth_nusc.get('sample_annotation', b.token)
        if (category_to_detection_name(a['category_name']) is not None
            and a['num_lidar_pts'] + a['num_radar_pts'] > 0):
          want.add((token, a['instance_token']))
  assert val.restrict == want and len(want) > 30


def test_tiny_study_gives_finite_amota_per_variant(val):
  train = val   # the selection is no claim here: this only runs the driver end to end
  grid = dict(betas=(0.0, 16.0), deltas=(0.0,), ages=(1,), propagates=(True,))
  report = ab.study(train, [val], seeds=(0,), grid=grid, center_px=(8.0,), log=lambda s: None)
  chosen = report['chosen']
  assert chosen['beta'] in (0.0, 16.0) and chosen['delta'] == 0.0 and chosen['max_age'] == 1
  rows = report['tables']['synth val']
  assert set(rows) == set(ab.variants_of(chosen, ab.STUDY_NOISE))
  for name, row in rows.items():
    assert math.isfinite(row['amota']) and 0.0 <= row['amota'] <= 1.0, name
    assert math.isfinite(row['ids']) and row['ids'] >= 0, name
  sweep = report['center_px_sweep']['synth val']['8.0']
  full = next(v for k, v in rows.items() if k.startswith('full, chosen ('))
  assert sweep['full'] == full   # the same run, memoised
  text = ab.markdown(report)
  assert '| full, chosen, hungarian |' in text and '| 8 |' in text


def test_matched_weights_by_hand():
  m = ab.matched_weights(dict(center_px=8.0, depth_m=1.5, velocity_mps=0.5))
  assert m['beta'] == pytest.approx(3 * 64 / (2 * 2.25))   # 42.67 m^-2
  assert m['delta'] == pytest.approx(3 * 64 / (2 * 0.25))  # 384 (m/s)^-2


def test_best_prefers_amota_then_fewer_ids_then_grid_order():
  rows = [dict(beta=0.0, amota=0.5000, ids=9.0), dict(beta=1.0, amota=0.5005, ids=4.0),
          dict(beta=4.0, amota=0.5008, ids=4.0), dict(beta=16.0, amota=0.4, ids=0.0)]
  assert ab._best(rows, ('beta',)) == {'beta': 1.0}   # within AMOTA_TIE of 0.5008: fewest IDS
  rows[2]['amota'] = 0.6
  assert ab._best(rows, ('beta',)) == {'beta': 4.0}


def test_empty_split_names_the_dataset(synth_nusc):
  with pytest.raises(ValueError, match='no scene of split'):
    ab.prepare('none', synth_nusc, 'test')   # no mini scene is in nuScenes test


def test_cli_study_flag_parses():
  args = ab.build_parser().parse_args(
      ['--study', '--synth', 'runs/x', '--real', '', '--seeds', '0,1', '--search_seeds', '2',
       '--betas', '0,4', '--deltas', '0', '--ages', '1', '--grid', 'full', '--out', 'o.json'])
  assert args.study and args.synth == 'runs/x' and args.real == '' and args.grid == 'full'
  assert ab._floats(args.betas) == (0.0, 4.0) and args.out == 'o.json'
  assert not ab.build_parser().parse_args(['--root', 'r']).study
  with pytest.raises(SystemExit):
    ab.build_parser().parse_args(['--study', '--grid', 'random'])
  with pytest.raises(SystemExit):
    ab.main([])   # neither --root nor --study
