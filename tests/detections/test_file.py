"""`cftrack track --detections FILE.json`: a detector's submission through the tracker and back.

The real fixture ships a third-party PointPillars submission. Every box that the devkit finds in
CAM_FRONT's view comes back out of our export at the same global pose; the others are dropped.
"""

import json

import numpy as np
from nuscenes.utils.data_classes import Box
from nuscenes.utils.geometry_utils import box_in_image
from nuscenes.utils.geometry_utils import BoxVisibility
from pyquaternion import Quaternion
import pytest

from cftrack_jax.configs import synthetic_small
from cftrack_jax.detections import file
from cftrack_jax.evaluation import track as track_lib


@pytest.fixture(scope='module')
def tracked(real_root, real_nusc, tmp_path_factory):
  cfg = synthetic_small.get_config()
  cfg.dataroot, cfg.version = str(real_root), 'v1.0-mini'
  cfg.cache_dir = str(tmp_path_factory.mktemp('cache'))
  cfg.decode.K = 64
  out = tmp_path_factory.mktemp('tracked')
  src = real_root / 'results' / 'trelpy_pointpillars_lidar_det_scene-0916.json'
  track_lib.track(cfg, out, detections=str(src), split='mini_val')
  return (json.loads(src.read_text())['results'],
          json.loads((out / 'detection_results.json').read_text())['results'],
          json.loads((out / 'tracking_results.json').read_text())['results'])


def _in_front_camera(nusc, token, box):
  sd = nusc.get('sample_data', nusc.get('sample', token)['data']['CAM_FRONT'])
  cs = nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
  pose = nusc.get('ego_pose', sd['ego_pose_token'])
  b = Box(box['translation'], box['size'], Quaternion(box['rotation']))
  b.translate(-np.array(pose['translation']))
  b.rotate(Quaternion(pose['rotation']).inverse)
  b.translate(-np.array(cs['translation']))
  b.rotate(Quaternion(cs['rotation']).inverse)
  return box_in_image(b, np.array(cs['camera_intrinsic']), (sd['width'], sd['height']),
                      vis_level=BoxVisibility.ANY)


def _yaw(q):
  return Quaternion(q).yaw_pitch_roll[0]


def test_file_boxes_come_back_at_their_pose(tracked, real_nusc):
  src, dets, _ = tracked
  kept = 0
  for token, boxes in src.items():
    want = [b for b in boxes if _in_front_camera(real_nusc, token, b)]
    got = dets[token]
    assert len(got) == len(want), token
    for b in want:
      d = min(got, key=lambda g: np.linalg.norm(np.subtract(g['translation'], b['translation'])))
      np.testing.assert_allclose(d['translation'], b['translation'], atol=2e-3)
      np.testing.assert_allclose(d['size'], b['size'], atol=1e-4)
      dyaw = _yaw(d['rotation']) - _yaw(b['rotation'])
      assert abs(np.sin(dyaw)) < 2e-3
      assert d['detection_name'] == b['detection_name']
      assert d['detection_score'] == pytest.approx(b['detection_score'], abs=1e-6)
    kept += len(want)
  assert 0 < kept < sum(len(b) for b in src.values())


def test_tracks_carry_ids_and_only_tracking_classes(tracked):
  _, _, tracks = tracked
  boxes = [b for rows in tracks.values() for b in rows]
  assert boxes and all(b['tracking_name'] != 'barrier' for b in boxes)
  assert all(isinstance(b['tracking_id'], str) for b in boxes)


def test_bad_file_is_refused(tmp_path):
  bad = tmp_path / 'bad.json'
  bad.write_text(json.dumps({'results': {'tok': [{'translation': [0, 0, 0]}]}}))
  with pytest.raises(file.DetectionsFileError, match="results\\['tok'\\]\\[0\\] has no 'size'"):
    file.load_results(bad)
