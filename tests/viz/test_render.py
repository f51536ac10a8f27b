"""Tests of cftrack_jax.viz on the real fixture (scene-0916, CAM_FRONT, 41 samples).

The tracking results are the ground truth itself (tracking_id = instance token), so that where a
box must appear is known independently: the devkit's `get_sample_data` gives the boxes in the
camera frame and `view_points` their pixels; the BEV mapping is re-derived here from its spec.
"""

from __future__ import annotations

import argparse
import json

import cv2
import imageio.v3 as iio
import numpy as np
from nuscenes.utils.geometry_utils import BoxVisibility
from nuscenes.utils.geometry_utils import view_points
from pyquaternion import Quaternion
import pytest

from cftrack_jax import viz
from cftrack_jax.cli import viz as viz_cli

SCENE = 'scene-0916'
CAM_W, CAM_H = 1600, 900  # CAM_FRONT; the BEV is a square of the camera's height beside it


@pytest.fixture(scope='module')
def gt_results(real_nusc):
  """A tracking submission's `results` built from the sample annotations."""
  results = {}
  for sample in real_nusc.sample:
    entries = []
    for token in sample['anns']:
      a = real_nusc.get('sample_annotation', token)
      entries.append(dict(
          sample_token=sample['token'], translation=a['translation'], size=a['size'],
          rotation=a['rotation'], velocity=list(np.nan_to_num(real_nusc.box_velocity(token))[:2]),
          tracking_id=a['instance_token'], tracking_name=a['category_name'].split('.')[-1],
          tracking_score=1.0))
    results[sample['token']] = entries
  return results


@pytest.fixture(scope='module')
def full_res(real_nusc, gt_results):
  """The first 8 pictures at full resolution, without ground truth: [(sample_token, image)]."""
  return list(viz.iter_frames(real_nusc, gt_results, SCENE, max_frames=8, with_gt=False,
                              scale=1.0))


def _scene_tokens(nusc):
  scene = next(s for s in nusc.scene if s['name'] == SCENE)
  tokens, t = [], scene['first_sample_token']
  while t:
    tokens.append(t)
    t = nusc.get('sample', t)['next']
  return tokens


def _color_fraction(image, points, color, tol=40):
  """Fraction of pixels at [N,2] (x, y) whose BGR is within tol of color on every channel."""
  p = np.round(points).astype(int)
  inside = (p[:, 0] >= 0) & (p[:, 0] < image.shape[1]) & (p[:, 1] >= 0) & (p[:, 1] < image.shape[0])
  p = p[inside]
  px = image[p[:, 1], p[:, 0]].astype(int)
  return float((np.abs(px - np.array(color)) <= tol).all(1).mean())


def _outline_points(corners_2d, per_edge=25):
  """Points along the 12 edges of a projected box, [3,8] devkit corner order; ends left out."""
  edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
           (0, 4), (1, 5), (2, 6), (3, 7)]
  t = np.linspace(0.1, 0.9, per_edge)[:, None]
  return np.concatenate([corners_2d[:, i] + t * (corners_2d[:, j] - corners_2d[:, i])
                         for i, j in edges])


def _biggest_box(nusc, sample_token):
  """The devkit's largest fully visible box of a sample in CAM_FRONT: (instance, [2,8] pixels)."""
  cam_token = nusc.get('sample', sample_token)['data']['CAM_FRONT']
  _, boxes, intrinsic = nusc.get_sample_data(cam_token, box_vis_level=BoxVisibility.ALL)
  projected = [(view_points(b.corners(), intrinsic, normalize=True)[:2], b) for b in boxes]
  corners, box = max(projected, key=lambda cb: np.ptp(cb[0][0]) * np.ptp(cb[0][1]))
  assert np.ptp(corners[0]) > 40 and np.ptp(corners[1]) > 80  # a box worth checking
  return nusc.get('sample_annotation', box.token)['instance_token'], corners


def test_writes_pngs_and_video(real_nusc, gt_results, tmp_path):
  out = viz.render_scene(real_nusc, gt_results, SCENE, tmp_path, max_frames=3, fmt='mp4')
  assert len(out['frames']) == 3
  w, h = round((CAM_W + CAM_H) * 0.5), round(CAM_H * 0.5)
  for path in out['frames']:
    assert cv2.imread(path).shape == (h, w, 3)
  cap = cv2.VideoCapture(out['video'])
  n = 0
  while True:
    ok, frame = cap.read()
    if not ok:
      break
    assert frame.shape == (h, w, 3)
    n += 1
  assert n == 3


def test_writes_gif(real_nusc, gt_results, tmp_path):
  out = viz.render_scene(real_nusc, {'meta': {}, 'results': gt_results}, SCENE, tmp_path,
                         max_frames=2, fmt='gif', scale=0.25)
  frames = iio.imread(out['video'], index=None)
  assert frames.shape[:3] == (2, round(CAM_H * 0.25), round((CAM_W + CAM_H) * 0.25))


@pytest.mark.parametrize('frame', [0, 5])
def test_box_drawn_where_devkit_projects_it(real_nusc, full_res, frame):
  token, picture = full_res[frame]
  instance, corners = _biggest_box(real_nusc, token)
  outline = _outline_points(corners)
  color = viz.track_color(instance)
  assert _color_fraction(picture[:, :CAM_W], outline, color) > 0.7
  # The colour is the drawing's, not the photo's: the raw image does not have it there ...
  raw = cv2.imread(str(real_nusc.get_sample_data_path(
      real_nusc.get('sample', token)['data']['CAM_FRONT'])))
  assert _color_fraction(raw, outline, color) < 0.2
  # ... and an outline moved by 12 pixels misses it.
  assert _color_fraction(picture[:, :CAM_W], outline + [12, 12], color) < 0.35


def test_same_id_same_color_across_frames(real_nusc, full_res):
  instance, _ = _biggest_box(real_nusc, full_res[0][0])
  color = viz.track_color(instance)
  assert color == viz.track_color(str(instance)) and color in viz.PALETTE
  hits = 0
  for token, picture in full_res[:4]:
    cam_token = real_nusc.get('sample', token)['data']['CAM_FRONT']
    _, boxes, intrinsic = real_nusc.get_sample_data(cam_token, box_vis_level=BoxVisibility.ALL)
    box = [b for b in boxes
           if real_nusc.get('sample_annotation', b.token)['instance_token'] == instance]
    if box:
      outline = _outline_points(view_points(box[0].corners(), intrinsic, normalize=True)[:2])
      assert _color_fraction(picture[:, :CAM_W], outline, color) > 0.6
      hits += 1
  assert hits >= 2


def test_bev_shows_trajectories(real_nusc, gt_results, full_res):
  tokens = _scene_tokens(real_nusc)[:len(full_res)]
  last = tokens[-1]
  # The instance that moved most over these frames among those in all of them.
  paths = {}
  for t in tokens:
    for e in gt_results[t]:
      paths.setdefault(e['tracking_id'], []).append(e['translation'])
  paths = {k: np.array(v) for k, v in paths.items() if len(v) == len(tokens)}
  instance = max(paths, key=lambda k: np.linalg.norm(np.diff(paths[k], axis=0), axis=1).sum())
  path = paths[instance]
  assert np.linalg.norm(np.diff(path, axis=0), axis=1).sum() > 5.0  # it really moves

  # Global -> ego frame of the CAM_FRONT sample data -> BEV pixels (spec of BevGeometry).
  sd = real_nusc.get('sample_data', real_nusc.get('sample', last)['data']['CAM_FRONT'])
  pose = real_nusc.get('ego_pose', sd['ego_pose_token'])
  rot = Quaternion(pose['rotation']).rotation_matrix
  ego = (path - pose['translation']) @ rot  # R^T (p - t), row-wise
  ppm = CAM_H / 100.0
  pix = np.stack([CAM_H / 2 - ego[:, 1] * ppm, CAM_H / 2 - ego[:, 0] * ppm], 1)

  # Points along the polyline, away from the current box (drawn over the trail's end).
  t = np.linspace(0, 1, 20)[:, None]
  along = np.concatenate([pix[i] + t * (pix[i + 1] - pix[i]) for i in range(len(pix) - 1)])
  far_from_box = np.linalg.norm(along - pix[-1], axis=1) > 4.0 * ppm
  along = along[far_from_box]
  assert len(along) > 20
  bev = full_res[-1][1][:, CAM_W:]
  assert bev.shape == (CAM_H, CAM_H, 3)
  color = viz.track_color(instance)
  assert _color_fraction(bev, along, color) > 0.6
  normal = np.array([-(pix[-1] - pix[0])[1], (pix[-1] - pix[0])[0]])
  normal = 10 * normal / np.linalg.norm(normal)
  assert _color_fraction(bev, along + normal, color) < 0.3


def test_bad_inputs(real_nusc, gt_results, tmp_path):
  with pytest.raises(viz.VizError, match='scene-9999.*scene-0916'):
    viz.render_scene(real_nusc, gt_results, 'scene-9999', tmp_path)
  with pytest.raises(viz.VizError, match=f'lack 41 of the 41 samples of {SCENE}'):
    viz.render_scene(real_nusc, {'some_other_sample': []}, SCENE, tmp_path)
  with pytest.raises(viz.VizError, match="camera 'CAM_BACK'.*CAM_FRONT"):
    viz.render_scene(real_nusc, gt_results, SCENE, tmp_path, cameras=('CAM_FRONT', 'CAM_BACK'))
  with pytest.raises(viz.VizError, match="'RADAR_FRONT' is a radar"):
    viz.render_scene(real_nusc, gt_results, SCENE, tmp_path, cameras=('RADAR_FRONT',))
  first = _scene_tokens(real_nusc)[0]
  broken = dict(gt_results)
  broken[first] = [{k: v for k, v in gt_results[first][0].items() if k != 'tracking_id'}]
  with pytest.raises(viz.VizError, match=rf"results\['{first}'\]\[0\] has no 'tracking_id'"):
    viz.render_scene(real_nusc, broken, SCENE, tmp_path, max_frames=1)
  broken[first] = [dict(gt_results[first][0], rotation=[1.0, 0.0, 0.0])]
  with pytest.raises(viz.VizError, match=rf"results\['{first}'\]\[0\]\.rotation = \[1.0, 0.0, "
                     r"0.0\]: must be a quaternion of 4 finite numbers"):
    viz.render_scene(real_nusc, broken, SCENE, tmp_path, max_frames=1)
  with pytest.raises(viz.VizError, match='tracking_results.json'):
    viz.load_results(tmp_path)
  (tmp_path / 'bad.json').write_text('{"meta": {}}')
  with pytest.raises(viz.VizError, match='bad.json has no "results"'):
    viz.load_results(tmp_path / 'bad.json')
  with pytest.raises(viz.VizError, match="'webm'"):
    viz.render_scene(real_nusc, gt_results, SCENE, tmp_path, fmt='webm')
  with pytest.raises(viz.VizError, match="'speed'"):
    viz.RadarColors('speed')


def test_run_reads_results_folder(real_root, gt_results, tmp_path):
  (tmp_path / 'res').mkdir()
  (tmp_path / 'res' / 'tracking_results.json').write_text(
      json.dumps({'meta': {}, 'results': gt_results}))
  args = argparse.Namespace(results=str(tmp_path / 'res'), dataroot=str(real_root),
                            version='v1.0-mini', scene=SCENE, out=str(tmp_path / 'out'),
                            cameras='CAM_FRONT', max_frames=2, fmt='gif')
  assert viz_cli.run(args) == 0
  assert sorted(p.name for p in (tmp_path / 'out' / 'frames').iterdir()) == [
      f'{SCENE}_000.png', f'{SCENE}_001.png']
  assert (tmp_path / 'out' / f'{SCENE}.gif').exists()


def test_velocity_colours_and_multi_camera_grid(real_nusc, gt_results):
  """Radar coloured by radial velocity; the same camera twice makes a two-panel grid."""
  (_, picture), = viz.iter_frames(real_nusc, gt_results, SCENE, cameras=('CAM_FRONT',) * 2,
                                  max_frames=1, scale=0.25,
                                  radar_colors=viz.RadarColors('velocity'))
  assert picture.shape == (round(CAM_H * 0.25), round((2 * CAM_W + CAM_H) * 0.25), 3)


def test_run_reports_bad_input(real_root, tmp_path, capsys):
  args = argparse.Namespace(results=str(tmp_path / 'nowhere'), dataroot=str(real_root),
                            version='v1.0-mini', scene=SCENE, out=str(tmp_path / 'out'),
                            cameras=('CAM_FRONT',))
  assert viz_cli.run(args) == 2
  assert 'tracking results not found' in capsys.readouterr().err
  (tmp_path / 'r.json').write_text('{"results": {}}')
  args.results, args.version = str(tmp_path / 'r.json'), 'v1.0-trainval'
  assert viz_cli.run(args) == 2
  assert 'v1.0-trainval' in capsys.readouterr().err
