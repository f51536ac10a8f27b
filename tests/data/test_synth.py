"""`cftrack synth` writes a dataset that the unmodified nuScenes devkit reads, and whose content
agrees with the generator's world: velocities, splits, images, radar returns, determinism.

References are the devkit's own functions (NuScenes, RadarPointCloud, box_velocity, view_points,
points_in_box, create_splits_scenes) and the real nuScenes fixture's PCD header.
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import subprocess
import sys

import cv2
import numpy as np
from nuscenes.eval.detection.config import config_factory
from nuscenes.eval.detection.evaluate import DetectionEval
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.data_classes import RadarPointCloud
from nuscenes.utils.geometry_utils import BoxVisibility
from nuscenes.utils.geometry_utils import points_in_box
from nuscenes.utils.geometry_utils import view_points
from nuscenes.utils.splits import create_splits_scenes
from pyquaternion import Quaternion
import pytest

from cftrack_jax.cli import main as cli_main
from cftrack_jax.data import pipeline
from cftrack_jax.data import synth
from cftrack_jax.data.synth import radar as synth_radar
from cftrack_jax.data.synth import render
from cftrack_jax.data.synth import world as synth_world
from tests.helpers.worlds import CAMERAS6
from tests.helpers.worlds import ROOT
from tests.helpers.worlds import SYNTH_KW

ALL_STATES = dict(invalid_states=list(range(18)), dynprop_states=list(range(8)),
                  ambig_states=list(range(5)))  # RadarPointCloud.from_file keeps every point
TABLES = ('attribute', 'calibrated_sensor', 'category', 'ego_pose', 'instance', 'log', 'map',
          'sample', 'sample_annotation', 'sample_data', 'scene', 'sensor', 'visibility')


def _scene_index(nusc, sample) -> int:
  return [s['token'] for s in nusc.scene].index(sample['scene_token'])


def _sample_index(nusc, sample) -> int:
  k = 0
  while sample['prev']:
    sample, k = nusc.get('sample', sample['prev']), k + 1
  return k


@pytest.fixture(scope='module')
def worlds():
  lengths = synth.scene_lengths(SYNTH_KW['scenes'], SYNTH_KW['samples_per_scene'])
  return [synth_world.build_world(i, n, SYNTH_KW['seed']) for i, n in enumerate(lengths)]


@pytest.fixture(scope='module')
def agent_of(synth_nusc, worlds):
  """instance token -> (scene index, agent index), from the generator's token scheme."""
  tok = synth.Tokens(SYNTH_KW['seed'])
  table = {tok('instance', i, a): (i, a) for i, w in enumerate(worlds) for a in range(w.num_agents)}
  assert all(inst['token'] in table for inst in synth_nusc.instance)
  return table


def test_tables_and_files_load(synth_root, synth_nusc):
  nusc = synth_nusc
  for t in TABLES:
    assert (synth_root / 'v1.0-mini' / f'{t}.json').exists()
  for t in TABLES:
    tokens = [r['token'] for r in getattr(nusc, t)]
    assert len(set(tokens)) == len(tokens), t
    assert t == 'visibility' or all(re.fullmatch('[0-9a-f]{32}', h) for h in tokens), t
  assert all(sd['ego_pose_token'] == sd['token'] for sd in nusc.sample_data)  # as in nuScenes
  assert len(nusc.scene) == SYNTH_KW['scenes']
  lengths = [s['nbr_samples'] for s in nusc.scene]
  assert lengths == synth.scene_lengths(SYNTH_KW['scenes'], SYNTH_KW['samples_per_scene'])
  assert len(set(lengths)) > 1 and len(nusc.sample) == sum(lengths)   # as nuScenes: unequal
  val = [s['nbr_samples'] for s in nusc.scene if s['name'] in synth.MINI_VAL]
  assert len(val) == 2 and val[0] != val[1]   # a two-scene split of unequal lengths
  names = {category_to_detection_name(a['category_name']) for a in nusc.sample_annotation}
  assert names == {'car', 'truck', 'bus', 'trailer', 'construction_vehicle', 'pedestrian',
                   'motorcycle', 'bicycle', 'traffic_cone', 'barrier'}
  used = {nusc.get('attribute', t)['name'] for a in nusc.sample_annotation
          for t in a['attribute_tokens']}
  assert used >= {'vehicle.moving', 'vehicle.parked', 'pedestrian.moving', 'pedestrian.standing',
                  'cycle.with_rider', 'cycle.without_rider'}
  assert len(nusc.attribute) == 8
  total, kept = 0, 0
  for sd in nusc.sample_data:
    path = synth_root / sd['filename']
    assert path.exists(), path
    if sd['sensor_modality'] == 'camera':
      img = cv2.imread(str(path))
      assert img.shape == (sd['height'], sd['width'], 3) == (900, 1600, 3)
    elif sd['sensor_modality'] == 'lidar':
      assert 100 <= LidarPointCloud.from_file(str(path)).nbr_points() <= 2000
    else:
      every = RadarPointCloud.from_file(str(path), **ALL_STATES)
      assert every.points.shape[0] == 18 and every.nbr_points() >= 1
      total += every.nbr_points()
      kept += RadarPointCloud.from_file(str(path)).nbr_points()  # the devkit's default filters
      assert sd['filename'].startswith('samples/' if sd['is_key_frame'] else 'sweeps/')
  assert kept > 0.6 * total
  # Every sample has every channel as a key frame; annotation chains are consistent.
  channels = {s['channel'] for s in nusc.sensor}
  assert channels == {'CAM_FRONT', 'LIDAR_TOP'} | set(synth.RADARS)
  for s in nusc.sample:
    assert set(s['data']) == channels
  for inst in nusc.instance:
    ann, n = nusc.get('sample_annotation', inst['first_annotation_token']), 1
    while ann['next']:
      nxt = nusc.get('sample_annotation', ann['next'])
      assert nxt['prev'] == ann['token'] and nxt['instance_token'] == inst['token']
      ann, n = nxt, n + 1
    assert ann['token'] == inst['last_annotation_token'] and n == inst['nbr_annotations']


def test_radar_sweeps_between_key_frames(synth_nusc):
  nusc = synth_nusc
  for s in nusc.sample:
    for ch in synth.RADARS:
      sd = nusc.get('sample_data', s['data'][ch])
      assert sd['is_key_frame'] and abs(sd['timestamp'] - s['timestamp']) < 45_000
      prev = sd
      for _ in range(2):  # at least two sweeps before each key frame, ~13 Hz
        assert prev['prev']
        p = nusc.get('sample_data', prev['prev'])
        assert 60_000 < prev['timestamp'] - p['timestamp'] < 95_000 and p['next'] == prev['token']
        prev = p
      if s['prev']:
        assert not nusc.get('sample_data', sd['prev'])['is_key_frame']
    pc, times = RadarPointCloud.from_file_multisweep(nusc, s, 'RADAR_FRONT', 'CAM_FRONT', nsweeps=3)
    assert len(np.unique(times)) == 3 and times.max() < 0.25


def test_box_velocity_matches_truth(synth_nusc, worlds, agent_of):
  nusc = synth_nusc
  errors, inner = [], []
  for ann in nusc.sample_annotation:
    i, a = agent_of[ann['instance_token']]
    k = _sample_index(nusc, nusc.get('sample', ann['sample_token']))
    _, _, vel, _ = worlds[i].agents_at(0.5 * k)
    est = nusc.box_velocity(ann['token'])
    if np.isnan(est).any():
      assert not ann['prev'] and not ann['next']
      continue
    errors.append(np.linalg.norm(est[:2] - vel[a, :2]))
    if ann['prev'] and ann['next']:
      inner.append(errors[-1])
  assert np.median(errors) < 0.02
  assert np.max(inner) < 0.35  # centred differences: exact for straight paths, close on curves
  assert np.mean([np.linalg.norm(nusc.box_velocity(a['token'])[:2]) > 1.0
                  for a in nusc.sample_annotation if a['prev']]) > 0.3  # the world moves


def test_splits_select_train_and_val(synth_nusc):
  splits = create_splits_scenes()
  names = [s['name'] for s in synth_nusc.scene]
  train = [n for n in names if n in splits['mini_train']]
  val = [n for n in names if n in splits['mini_val']]
  assert train and val and len(train) + len(val) == len(names)
  for n in range(2, 11):
    got = synth.scene_names(n)
    assert len(set(got)) == n
    assert {g in splits['mini_val'] for g in got} == {True, False}
    assert sum(g in splits['mini_val'] for g in got) == (1 if n < 4 else 2)   # 2: as nuScenes
  with pytest.raises(ValueError, match='--scenes'):
    synth.scene_names(1)


def test_projected_centres_fall_on_rendered_objects(synth_root, synth_nusc, worlds):
  nusc = synth_nusc
  diffs = []
  renderers = {}
  for s in nusc.sample:
    i, k = _scene_index(nusc, s), _sample_index(nusc, s)
    sd = nusc.get('sample_data', s['data']['CAM_FRONT'])
    path, boxes, K = nusc.get_sample_data(sd['token'], box_vis_level=BoxVisibility.ALL)
    boxes = [b for b in boxes if nusc.get('sample_annotation', b.token)['visibility_token'] == '4'
             and 3.0 < b.center[2] < 40.0]
    if not boxes:
      continue
    if i not in renderers:
      cs = nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
      cam = render.camera_from_record('CAM_FRONT', cs)
      renderers[i] = (render.Renderer(worlds[i], [cam], SYNTH_KW['seed'], i), cam)
    renderer, cam = renderers[i]
    background, _, _ = renderer.render(cam, 0.5 * k, k, objects=False)
    img = cv2.imread(path).astype(float)
    for b in boxes:
      u, v = np.round(view_points(b.center[:, None], K, normalize=True)[:2, 0]).astype(int)
      patch = (slice(v - 2, v + 3), slice(u - 2, u + 3))
      diffs.append(np.abs(img[patch].mean((0, 1)) - background[patch].mean((0, 1))).sum())
  diffs = np.array(diffs)
  assert len(diffs) >= 20
  assert np.mean(diffs > 25) > 0.9, np.sort(diffs)[:10]


def _box_in_sensor_frame_at(nusc, box, sd):
  """The key-frame box (sensor frame, at the sample time) moved to the sweep's own timestamp."""
  ann = nusc.get('sample_annotation', box.token)
  sample = nusc.get('sample', ann['sample_token'])
  vel = nusc.box_velocity(box.token)
  if np.isnan(vel).any():
    vel = np.zeros(3)
  pose = nusc.get('ego_pose', sd['ego_pose_token'])
  cs = nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
  to_sensor = (Quaternion(pose['rotation']) * Quaternion(cs['rotation'])).inverse
  v_s = to_sensor.rotate(vel)
  box.translate(v_s * 1e-6 * (sd['timestamp'] - sample['timestamp']))
  return box, v_s


def test_radar_returns_inside_boxes_with_radial_velocity(synth_root, synth_nusc):
  nusc = synth_nusc
  counted, vel_err, static_v = 0, [], []
  for s in nusc.sample:
    inside = {}
    for ch in synth.RADARS:
      sd = nusc.get('sample_data', s['data'][ch])
      path, boxes, _ = nusc.get_sample_data(sd['token'])
      pc = RadarPointCloud.from_file(path)  # default filters, as num_radar_pts counts
      pts = pc.points
      r = np.linalg.norm(pts[:2], axis=0)
      hits = np.zeros(pts.shape[1], int)
      for box in boxes:
        box, v_s = _box_in_sensor_frame_at(nusc, box, sd)
        margin = 0.45 + 3 * synth_radar.SIGMA_AZ * np.linalg.norm(box.center[:2])
        big = box.copy()
        big.wlh = box.wlh + 2 * np.array([margin, margin, 0.6])
        m = points_in_box(big, pts[:3])
        inside[box.token] = inside.get(box.token, 0) + int(m.sum())
        hits += m
        if np.linalg.norm(v_s[:2]) > 1.0:
          u = pts[:2, m] / r[m]
          expected = u * np.sum(v_s[:2, None] * u, 0)
          vel_err.extend(np.linalg.norm(pts[8:10, m] - expected, axis=0))
      static_v.extend(np.linalg.norm(pts[8:10, hits == 0], axis=0))
    for tok in s['anns']:
      ann = nusc.get('sample_annotation', tok)
      if ann['num_radar_pts']:
        counted += 1
        assert inside[tok] >= ann['num_radar_pts'], ann
  assert counted >= 30
  assert len(vel_err) >= 30 and np.mean(np.array(vel_err) < 0.5) > 0.85
  assert np.mean(np.array(static_v) < 0.4) > 0.95


def test_devkit_detection_eval_scores_ground_truth(synth_nusc, tmp_path):
  """The devkit's DetectionEval (LIDAR_TOP ego poses, point filters, splits) runs on the dataset;
  the ground truth that some sensor sees, submitted as detections, scores AP 1 per class."""
  nusc = synth_nusc
  val = create_splits_scenes()['mini_val']
  results = {}
  for s in nusc.sample:
    if nusc.get('scene', s['scene_token'])['name'] not in val:
      continue
    results[s['token']] = []
    for tok in s['anns']:
      a = nusc.get('sample_annotation', tok)
      if a['num_lidar_pts'] + a['num_radar_pts'] == 0:
        continue
      attr = [nusc.get('attribute', t)['name'] for t in a['attribute_tokens']] or ['']
      results[s['token']].append(dict(
          sample_token=s['token'], translation=a['translation'], size=a['size'],
          rotation=a['rotation'],
          velocity=np.nan_to_num(nusc.box_velocity(tok)[:2]).tolist(),
          detection_name=category_to_detection_name(a['category_name']), detection_score=0.9,
          attribute_name=attr[0]))
  meta = dict(use_camera=True, use_lidar=False, use_radar=True, use_map=False, use_external=False)
  path = tmp_path / 'results.json'
  path.write_text(json.dumps(dict(meta=meta, results=results)))
  ev = DetectionEval(nusc, config_factory('detection_cvpr_2019'), str(path), 'mini_val',
                     str(tmp_path), verbose=False)
  metrics, _ = ev.evaluate()
  present = {b.detection_name for b in ev.gt_boxes.all}
  assert len(present) >= 5
  aps = metrics.serialize()['mean_dist_aps']
  assert all(aps[c] == pytest.approx(1.0) for c in present), aps


def test_radar_pcd_header_matches_real(synth_root, real_root):
  def header(path):
    lines = pathlib.Path(path).read_bytes().split(b'DATA binary\n')[0].decode().splitlines()
    keys = ('VERSION', 'FIELDS', 'SIZE', 'TYPE', 'COUNT', 'HEIGHT')
    return [ln for ln in lines if ln.split()[0] in keys]
  real = sorted((real_root / 'samples' / 'RADAR_FRONT').glob('*.pcd'))[0]
  ours = sorted((synth_root / 'samples' / 'RADAR_FRONT').glob('*.pcd'))[0]
  assert header(ours) == header(real)
  pts = RadarPointCloud.from_file(str(ours), **ALL_STATES).points
  assert set(np.unique(pts[3])) <= set(range(8)) and np.all(pts[2] == 0)
  assert np.mean(pts[11] == 3) > 0.8 and np.mean(pts[14] == 0) > 0.7


def test_near_plane_clipping():
  quad = np.array([[-1.0, 0.0, -2.0], [1.0, 0.0, -2.0], [1.0, 0.0, 4.0], [-1.0, 0.0, 4.0]])
  clipped = render._clip_near(quad)
  assert np.all(clipped[:, 2] >= render.Z_NEAR - 1e-12) and len(clipped) == 4
  np.testing.assert_allclose(sorted(set(clipped[:, 2].round(9))), [render.Z_NEAR, 4.0])
  assert len(render._clip_near(quad - [0, 0, 10])) == 0
  # An object beside the camera, half behind it, covers only the image side it is on.
  world = synth_world.build_world(0, 3, 0)
  cam = render.camera_from_record('CAM_FRONT', synth.camera_calibration('CAM_FRONT'))
  ego_xy, ego_yaw, _, _ = world.ego_at(0.0)
  fwd = np.array([np.cos(ego_yaw), np.sin(ego_yaw)])
  left = np.array([-fwd[1], fwd[0]])
  world.paths[1:] = world.paths[1:2]  # every agent: the same straight stretch, stopped
  world.profile[1:] = 0.0
  world.paths[1, :, :2] = ego_xy + 2.9 * fwd - 1.5 * left  # a car beside the lens, half behind it
  world.paths[1, :, 2] = ego_yaw
  world.paths[2:, :, :2] = ego_xy - 50 * fwd  # everything else far behind
  world.scenery = world.scenery[:0]
  img, visible, full = render.Renderer(world, [cam], 0, 0).render(cam, 0.0, 0)
  assert visible[0] > 0 and visible[0] == full[0] and visible[1:].sum() == 0
  empty, _, _ = render.Renderer(world, [cam], 0, 0).render(cam, 0.0, 0, objects=False)
  changed = np.abs(img.astype(int) - empty).sum(-1) > 60
  cols = np.flatnonzero(changed.any(0))
  assert cols.min() > cam.K[0, 2]  # a car on the right never wraps to the left half


def test_deterministic_and_cli(tmp_path):
  a, b = tmp_path / 'cli', tmp_path / 'api'
  env = dict(os.environ, PYTHONPATH=str(ROOT))
  cli = [sys.executable, '-m', 'cftrack_jax.cli', 'synth']
  res = subprocess.run(cli + ['--out', str(a), '--scenes', '2', '--samples-per-scene', '3'],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
  assert res.returncode == 0, res.stderr
  assert '2 scenes' in res.stdout and 'mini_val' in res.stdout and str(a) in res.stdout
  synth.write_dataset(b, scenes=2, samples_per_scene=3)
  for t in TABLES:
    table = pathlib.Path('v1.0-mini') / f'{t}.json'
    assert (a / table).read_bytes() == (b / table).read_bytes(), t
  files = sorted(p.relative_to(a) for p in a.rglob('*') if p.is_file())
  assert files == sorted(p.relative_to(b) for p in b.rglob('*') if p.is_file())
  for rel in files[::7]:
    assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
  assert json.loads((a / 'v1.0-mini' / 'scene.json').read_text())[0]['name'] == 'scene-0061'
  res = subprocess.run(cli + ['--out', str(tmp_path / 'x'), '--cameras', 'CAM_SIDEWAYS'],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
  assert res.returncode == 2 and 'CAM_SIDEWAYS' in res.stdout


def test_cli_parses_every_command_without_jax(tmp_path):
  """The command line's modules (cftrack_jax/cli/) import the work lazily: parsing `cftrack
  synth`, a study's or a train command line (from another folder) imports no JAX."""
  code = ('import sys\n'
          'from cftrack_jax import cli\n'
          "for argv in (['synth', '--out', 'x'], ['study', 'association', '--config.seeds=0'],\n"
          "             ['train', '--config', 'c.py', '--workdir', 'w', '--config.seed=1']):\n"
          '  cli.parse_args(argv)\n'
          "print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib')))\n")
  res = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, cwd=tmp_path,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=120)
  assert res.returncode == 0, res.stderr
  assert res.stdout.strip() == '[]', res.stdout


def test_other_cameras_render(tmp_path):
  world = synth_world.build_world(0, 3, 1)
  cams = [render.camera_from_record(c, synth.camera_calibration(c)) for c in synth.CAMERAS]
  renderer = render.Renderer(world, cams, 1, 0)
  seen = 0
  for cam in cams:
    img, visible, full = renderer.render(cam, 1.0, 2)
    assert img.shape == (900, 1600, 3)
    assert np.all(visible <= full * 1.05 + 64)
    seen += visible > 0
  assert np.all(seen <= len(cams)) and (seen > 0).sum() > 20  # the six views cover most agents


def test_demo_preset_is_nearer_sparser_with_a_radar_that_sees_more(tmp_path):
  """`preset='demo'`: agents within max_ahead, every class still present, fewer agents than the
  default world's same scene, more radar returns per object and less clutter; deterministic."""
  demo = synth_world.PRESETS['demo']
  assert synth_world.PRESETS['default'] == synth_world.Preset()   # the default world's settings
  with pytest.raises(ValueError, match='--preset'):
    synth_world.build_world(0, 3, 0, 'easy')
  samples, radar = 20, synth_radar.Radar('RADAR_FRONT', 0.0, np.array([3.4, 0.0, 0.5]))
  classes, counts = set(), {'default': [], 'demo': []}
  hits = {'default': [], 'demo': []}
  for i in range(4):
    times = 0.5 * np.arange(samples)
    for name in ('default', 'demo'):
      w = synth_world.build_world(i, samples, 0, name)
      assert w.preset == synth_world.PRESETS[name]
      counts[name].append(w.num_agents)
      sweeps = synth_radar.simulate(w, radar, times, np.random.default_rng(i))
      owners = np.concatenate([o for _, o in sweeps])
      ahead = synth_world.ahead_distance(w, times)   # [T,A]
      seen = (ahead > 5) & (ahead < 30)   # in front, in the radar's near scan
      per_obj = np.bincount(owners[owners >= 0], minlength=w.num_agents)
      hits[name].append((per_obj.sum() / max(seen.sum(), 1), np.mean(owners < 0)))
      if name == 'demo':
        assert ahead.max() < demo.max_ahead
        classes |= set(w.cls.tolist())
    w2 = synth_world.build_world(i, samples, 0, 'demo')
    np.testing.assert_array_equal(w2.paths, w.paths)
    np.testing.assert_array_equal(w2.cls, w.cls)
  assert classes == set(range(len(synth_world.CLASS_NAMES)))   # all 10 detection classes
  assert all(d < f for d, f in zip(counts['demo'], counts['default']))
  per_obj = {k: np.mean([h[0] for h in v]) for k, v in hits.items()}
  clutter = {k: np.mean([h[1] for h in v]) for k, v in hits.items()}
  assert per_obj['demo'] > 1.5 * per_obj['default']
  assert clutter['demo'] < 0.5 * clutter['default']
  # The CLI's --preset writes the same dataset as the API, and a different one from the default.
  assert cli_main(['synth', '--out', str(tmp_path / 'cli'), '--scenes', '2',
                   '--samples-per-scene', '3', '--preset', 'demo', '--split', 'heldout']) == 0
  # --split: every scene in one custom split (beyond 10 scenes the only way to select those
  # that mini_train and mini_val do not name); the dataset itself is the API's.
  splits = json.loads((tmp_path / 'cli' / 'v1.0-mini' / 'splits.json').read_text())
  assert splits == {'heldout': synth.scene_names(2)}
  assert pipeline.split_scenes('heldout', tmp_path / 'cli', 'v1.0-mini') == set(splits['heldout'])
  synth.write_dataset(tmp_path / 'api', scenes=2, samples_per_scene=3, preset='demo')
  synth.write_dataset(tmp_path / 'def', scenes=2, samples_per_scene=3)
  table = pathlib.Path('v1.0-mini') / 'sample_annotation.json'
  assert (tmp_path / 'cli' / table).read_bytes() == (tmp_path / 'api' / table).read_bytes()
  assert (tmp_path / 'def' / table).read_bytes() != (tmp_path / 'api' / table).read_bytes()


def test_dense_preset_fills_a_360_degree_pool(dense_root):
  """`preset='dense'`: a crowded street whose one scene of four samples holds more evaluated
  objects (num_lidar_pts + num_radar_pts > 0) across six cameras than the paper config's old
  128-slot pool, over 100 in one sample; the other presets do not depend on it."""
  from nuscenes.nuscenes import NuScenes  # pylint: disable=g-import-not-at-top
  nusc = NuScenes('v1.0-mini', str(dense_root), verbose=False)
  per_sample, per_scene = {}, {}
  for a in nusc.sample_annotation:
    if a['num_lidar_pts'] + a['num_radar_pts'] > 0:
      scene = nusc.get('sample', a['sample_token'])['scene_token']
      per_sample[a['sample_token']] = per_sample.get(a['sample_token'], 0) + 1
      per_scene.setdefault(scene, set()).add(a['instance_token'])
  assert min(per_sample.values()) > 100
  assert all(len(v) > 128 for v in per_scene.values())
  assert {nusc.get('sensor', c['sensor_token'])['channel'] for c in nusc.calibrated_sensor
          if c['camera_intrinsic']} == set(CAMERAS6)
  for i in range(2):   # at the same seed: far more agents than the default street
    dense, default = (synth_world.build_world(i, 4, 0, p) for p in ('dense', 'default'))
    assert dense.num_agents > 2 * default.num_agents
    assert set(dense.cls.tolist()) == set(range(len(synth_world.CLASS_NAMES)))
