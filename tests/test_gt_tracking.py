"""Ground truth through the whole tracker on the real nuScenes fixture, scored by the devkit.

Zero-noise ground truth -> gt_detections -> track_scenes -> export -> TrackingEval must give a
perfect score: AMOTA 1 and no id switch. The devkit's ground truth is restricted to the boxes the
camera was given (the fixture has CAM_FRONT only, the annotations cover 360 degrees), see
eval/ablation_association.py.
"""

from __future__ import annotations

import types as pytypes

import numpy as np
import pytest
from pyquaternion import Quaternion

from cftrack_jax import export
from cftrack_jax import geometry
from cftrack_jax import gt_detections
from cftrack_jax import tracking
from cftrack_jax import types
from eval import ablation_association as ab


@pytest.fixture(scope='module')
def tracked(real_nusc):
  seqs = ab.load_sequences(real_nusc, ('CAM_FRONT',))
  cfg = tracking.TrackConfig.from_config({}, num_slots=64, max_age=10, propagate=False)
  outs = ab.track_sequences(seqs, cfg, gt_detections.Noise.create(), cameras=('CAM_FRONT',),
                            lookback=11)
  tokens = [s['token'] for s in real_nusc.sample]
  return seqs, outs, tokens


def test_zero_noise_ground_truth_is_tracked_perfectly(tracked, real_nusc, real_root, tmp_path):
  seqs, outs, tokens = tracked
  results = ab.tracking_results(seqs, outs, tokens)
  reader_ids = ab.nuscenes_reader.Reader(real_nusc)._track_ids  # pylint: disable=protected-access
  restrict = ab.fed_pairs(seqs, lambda s: {v: k for k, v in reader_ids(s).items()})
  assert len(restrict) > 300
  m = ab.evaluate_tracking(results, real_root, 'v1.0-mini', 'mini_val', tmp_path, restrict,
                           nusc=real_nusc)
  assert m['amota'] == pytest.approx(1.0)
  assert m['ids'] == 0 and m['frag'] == 0


def test_exported_boxes_are_the_annotations(tracked, real_nusc):
  seqs, outs, tokens = tracked
  results = ab.tracking_results(seqs, outs, tokens)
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


def test_detection_export_and_the_500_cap():
  t, m = 2, 600
  rng = np.random.default_rng(0)
  out = pytypes.SimpleNamespace(
      id=np.tile(np.arange(m), (t, 1)), score=rng.uniform(0, 1, (t, m)),
      cls=rng.integers(0, 10, (t, m)), location=rng.normal(0, 5, (t, m, 3)) + [0, 0, 20],
      dim=np.ones((t, m, 3)), rot_y=rng.uniform(-3, 3, (t, m)), velocity=np.zeros((t, m, 3)),
      attribute=rng.integers(-1, 8, (t, m)), valid=np.ones((t, m), bool))
  out.valid[1] = False
  seq = export.sequence_boxes(out, np.tile(np.eye(4), (t, 1, 1)), np.tile(np.eye(4), (t, 1, 1)),
                              ['a', 'b'], kind='detection')
  res = export.results_dict([seq], ['a', 'b', 'c'], kind='detection')
  assert len(res['results']['a']) == 500 and res['results']['b'] == res['results']['c'] == []
  scores = [b['detection_score'] for b in res['results']['a']]
  assert scores == sorted(scores, reverse=True) and scores[-1] >= np.sort(out.score[0])[-500]
  from nuscenes.eval.detection.data_classes import DetectionBox  # pylint: disable=g-import-not-at-top
  for b in res['results']['a']:
    DetectionBox.deserialize(b)                              # the devkit accepts every field
    lo, hi = types.ATTRIBUTE_RANGE[b['detection_name']]
    if lo == hi:
      assert b['attribute_name'] == ''
    else:
      assert b['attribute_name'] in types.ATTRIBUTES[lo:hi]
  with pytest.raises(export.ExportError, match='not in the split'):
    export.results_dict([seq], ['a'], kind='detection')
