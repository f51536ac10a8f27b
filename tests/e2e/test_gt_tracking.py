"""Ground truth through the whole tracker and our export, scored by the devkit.

Zero-noise ground truth -> gt_detections -> track_scenes -> export -> the devkit's TrackingEval
and DetectionEval must give a perfect score: AMOTA 1, no id switch, AP 1 for every class present.

* `cftrack track --detections gt` (cftrack_jax/evaluation/track.py, the command's own code path) on
  the synthetic world and on the real fixture. The devkit's ground truth is restricted, here in the
  test, to the annotations that the tracked camera sees by the devkit's own criterion (a box corner
  in the image, BoxVisibility.ANY, as get_sample_data and our reader use it): both datasets hold
  CAM_FRONT only, while the real annotations cover 360 degrees and the synthetic world gives
  points to objects whose side alone is in view (a bus alongside, no corner in the image). The
  restriction is made before the devkit builds (and interpolates) its tracks. Everything the
  export writes is scored: a box the devkit does not evaluate would be a false positive.
* The association study's path (studies/association.py: `prepare`, `track_results`, in
  memory) on the real fixture, scored by `evaluate.evaluate_tracking` with the devkit's ground
  truth restricted to the boxes fed.
"""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import add_center_dist
from nuscenes.eval.common.loaders import filter_eval_boxes
from nuscenes.eval.common.loaders import load_gt
from nuscenes.eval.detection.evaluate import DetectionEval
from nuscenes.eval.tracking.data_classes import TrackingBox
from nuscenes.eval.tracking.evaluate import TrackingEval
from nuscenes.eval.tracking.loaders import create_tracks
from nuscenes.utils.geometry_utils import BoxVisibility
from pyquaternion import Quaternion
import pytest

from cftrack_jax.configs import synthetic_small
from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.detections import gt as gt_detections
from cftrack_jax.evaluation import evaluate as ev_lib
from cftrack_jax.evaluation import track as track_lib
from cftrack_jax.nuscenes import validate
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import split as split_lib
from studies import association as ab

SPLIT = 'mini_val'
CAMERAS = ('CAM_FRONT',)


# ----------------------------------------------------------------------------- cftrack track
def camera_visible(nusc, tokens, cameras) -> set:
  """(sample_token, translation) of the annotations that one of `cameras` sees (devkit: ANY)."""
  keys = set()
  for token in tokens:
    sample = nusc.get('sample', token)
    for cam in cameras:
      _, boxes, _ = nusc.get_sample_data(sample['data'][cam], box_vis_level=BoxVisibility.ANY)
      keys.update((token, tuple(nusc.get('sample_annotation', b.token)['translation']))
                  for b in boxes)
  return keys


def restricted(boxes: EvalBoxes, keep: set) -> EvalBoxes:
  out = EvalBoxes()
  for token in boxes.sample_tokens:
    out.add_boxes(token, [b for b in boxes[token] if (token, tuple(b.translation)) in keep])
  return out


def devkit_scores(nusc, results_dir, out_dir, keep: set):
  """The devkit's TrackingEval and DetectionEval of results_dir, ground truth cut to `keep`.

  Returns (serialised TrackingMetrics, serialised DetectionMetrics, the restricted detection
  ground truth).
  """
  with contextlib.redirect_stdout(io.StringIO()):
    cfg = config_factory('tracking_nips_2019')
    ev = TrackingEval(cfg, str(results_dir / 'tracking_results.json'), SPLIT,
                      str(out_dir / 'tracking'), nusc.version, nusc.dataroot, verbose=False)
    gt = load_gt(nusc, SPLIT, TrackingBox, verbose=False)
    gt = filter_eval_boxes(nusc, add_center_dist(nusc, gt), cfg.class_range, verbose=False)
    ev.tracks_gt = create_tracks(restricted(gt, keep), nusc, SPLIT, gt=True)
    tracking_metrics, _ = ev.evaluate()
    det = DetectionEval(nusc, config_factory('detection_cvpr_2019'),
                        str(results_dir / 'detection_results.json'), SPLIT,
                        str(out_dir / 'detection'), verbose=False)
    det.gt_boxes = restricted(det.gt_boxes, keep)
    detection_metrics, _ = det.evaluate()
  return tracking_metrics.serialize(), detection_metrics.serialize(), det.gt_boxes


@pytest.fixture(scope='module', params=['synthetic', 'real'])
def track_command(request, tmp_path_factory):
  """`cftrack track --detections gt` on mini_val of one dataset, then the devkit's scores."""
  root = request.getfixturevalue('synth_root' if request.param == 'synthetic' else 'real_root')
  nusc = request.getfixturevalue('synth_nusc' if request.param == 'synthetic' else 'real_nusc')
  cfg = synthetic_small.get_config()
  cfg.dataroot, cfg.version = str(root), 'v1.0-mini'
  cfg.cache_dir = str(tmp_path_factory.mktemp('cache'))
  # The devkit interpolates its ground truth over the frames where an object has no point or
  # is out of view; a track survives such a gap only for max_age frames. Longer than any
  # sequence here: the test checks the replay and the export, not the coasting policy.
  cfg.track.max_age = 50
  cfg.track.num_slots = 96
  out = tmp_path_factory.mktemp(f'gt_{request.param}')
  track_lib.track(cfg, out, detections='gt', split=SPLIT, nusc=nusc)
  keep = camera_visible(nusc, validate.split_sample_tokens(nusc, SPLIT), CAMERAS)
  return request.param, devkit_scores(nusc, out, out / 'devkit', keep)


def test_track_command_ground_truth_scores_perfectly(track_command):
  name, (trk, det, gt) = track_command
  present = {b.detection_name for b in gt.all}
  assert len(gt.all) > (200 if name == 'real' else 60) and len(present) >= 4
  assert trk['amota'] == pytest.approx(1.0, abs=1e-6)
  assert trk['recall'] == pytest.approx(1.0, abs=1e-6)
  assert trk['ids'] == 0 and trk['frag'] == 0
  # Perfect detections: AP 1 for each class present; the devkit gives an absent class AP 0.
  aps = {c: np.mean(list(d.values())) for c, d in det['label_aps'].items()}
  assert {c for c, ap in aps.items() if ap == pytest.approx(1.0, abs=1e-6)} == present
  assert all(aps[c] == 0.0 for c in set(aps) - present)
  assert det['mean_ap'] == pytest.approx(len(present) / len(aps), abs=1e-6)
  if len(present) == len(aps):
    assert det['mean_ap'] == pytest.approx(1.0, abs=1e-6)


# ----------------------------------------------------------------------------- the study's path


@pytest.fixture(scope='module')
def tracked(real_nusc):
  es = ab.prepare('real', real_nusc, SPLIT, CAMERAS)
  cfg = camera_tracking.TrackConfig.from_config({}, num_slots=64, max_age=10, propagate=False)
  tokens = [s['token'] for s in real_nusc.sample]
  return es, ab.track_results(es, cfg, gt_detections.Noise.create()), tokens


def test_zero_noise_ground_truth_is_tracked_perfectly(tracked, real_nusc):
  es, results, _ = tracked
  assert len(es.restrict) > 300
  metrics, _ = ev_lib.evaluate_tracking(results, real_nusc, SPLIT, restrict=es.restrict)
  m = metrics.serialize()
  assert m['amota'] == pytest.approx(1.0)
  assert m['ids'] == 0 and m['frag'] == 0


def test_exported_boxes_are_the_annotations(tracked, real_nusc):
  _, results, tokens = tracked
  assert set(results['results']) == set(tokens)
  assert results['meta']['use_camera'] and results['meta']['use_radar']
  ann = {}
  for s in real_nusc.sample:
    for a in s['anns']:
      r = real_nusc.get('sample_annotation', a)
      ann.setdefault(s['token'], []).append(r)
  n = 0
  for token, rows in results['results'].items():
    for b in rows:
      assert b['tracking_name'] in types.TRACKING_CLASSES and isinstance(b['tracking_id'], str)
      d = [np.linalg.norm(np.subtract(b['translation'], a['translation'])) for a in ann[token]]
      a = ann[token][int(np.argmin(d))]
      assert min(d) < 1e-3
      np.testing.assert_allclose(b['size'], a['size'], atol=1e-4)
      # Same heading; the camera-frame yaw ignores the tilt between camera and box (a few degrees).
      q, qa = Quaternion(b['rotation']), Quaternion(a['rotation'])
      assert abs(geometry.wrap_angle(q.yaw_pitch_roll[0] - qa.yaw_pitch_roll[0])) < 2e-3
      assert Quaternion.absolute_distance(q, qa) < 0.05
      n += 1
  assert n > 300


def test_scene_batches_key_their_own_noise(tracked):
  # Each batch of a split keys its noise draws by the scenes' place in the split: two batches
  # of the same scenes at different places draw different noise.
  es, _, _ = tracked
  n = len(es.groups)
  extras = gt_detections.split_extras()
  first = split_lib.scene_batch(es.groups, n, first=0, extras=extras).extra.index
  later = split_lib.scene_batch(es.groups, n, first=n, extras=extras).extra.index
  assert not set(np.ravel(first)) & set(np.ravel(later))
  assert len(set(np.ravel(first))) == np.size(first)


def test_a_full_track_pool_is_counted_and_reported(synth_root, synth_nusc, tmp_path, capsys):
  """`cftrack track` with too few slots says so: run.json and timing.json count the lost and
  evicted tracks per scene, and one warning line names the scenes and the key to raise."""
  cfg = synthetic_small.get_config()
  cfg.dataroot, cfg.version = str(synth_root), 'v1.0-mini'
  cfg.cache_dir = str(tmp_path / 'cache')
  cfg.track.num_slots, cfg.track.max_age = 2, 3
  track_lib.track(cfg, tmp_path / 'out', detections='gt', split=SPLIT, nusc=synth_nusc)
  run = json.loads((tmp_path / 'out' / 'run.json').read_text())
  timing = json.loads((tmp_path / 'out' / 'timing.json').read_text())
  assert run['lost'] == timing['lost'] and run['lost_per_scene'] == timing['lost_per_scene']
  assert set(run['lost_per_scene']) == set(run['scenes'])
  births = {s: c['births'] for s, c in run['lost_per_scene'].items()}
  assert run['lost']['births'] == sum(births.values()) > 0 and run['lost']['evicted'] > 0
  err = capsys.readouterr().err
  lines = [line for line in err.splitlines() if 'track slot' in line]
  assert len(lines) == 1 and 'raise --config.track.num_slots (now 2)' in lines[0]
  assert all(f'{s} ({n})' in lines[0] for s, n in births.items() if n)
  # At most two tracks are reported per frame: the boxes the pool could not hold are missing.
  per_sample = [len(v) for v in json.loads(
      (tmp_path / 'out' / 'tracking_results.json').read_text())['results'].values()]
  assert max(per_sample) <= 2
