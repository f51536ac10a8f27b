"""Scene mode (cftrack_jax/tracking/scene.py): one world-frame tracker for all cameras.

* One camera, no ego motion: scene mode and camera mode make the same matches, ids and boxes
  (the world-frame projection of a track is the camera-mode track's own centre and box).
* Hand-built hand-offs: an object driving from one camera's view into the next keeps its id; an
  object in the overlap of two cameras is reported once per sample; a parked object passed by
  the ego keeps its id; an object crossing the gap between two cameras' views keeps its id; a
  parked object hidden for many samples whose velocity has a vertical part keeps its id (the
  coasting track moves in the ground plane only).
* Noise-free ground truth over all six cameras, on the real six-camera fixture and on a
  six-camera synthetic world, tracked by `cftrack track` in scene mode and scored by the devkit
  against its whole ground truth.
"""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import track as bench_track
from cftrack_jax.configs import synthetic_small
from cftrack_jax.core import geometry
from cftrack_jax.data import synth
from cftrack_jax.detections import file
from cftrack_jax.evaluation import evaluate
from cftrack_jax.evaluation import track as track_lib
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import defaults as tracker_defaults
from cftrack_jax.tracking import scene as scene_tracking
from cftrack_jax.tracking import split as split_lib
from cftrack_jax.tracking import tracker
from cftrack_jax.tracking import world
from tests.helpers.scene_cases import camera_detections
from tests.helpers.scene_cases import camera_frames
from tests.helpers.scene_cases import two_cameras
from tests.helpers.worlds import CAMERAS6


@pytest.fixture(scope='module')
def track_cfg():
  return camera_tracking.TrackConfig.from_config({}, num_slots=8, max_age=1, new_thresh=0.3,
                                          track_thresh=0.1)


def test_one_camera_no_ego_motion_agrees_with_camera_mode(track_cfg):
  rng = np.random.default_rng(0)
  t, n = 6, 5
  start = np.stack([rng.uniform(-8, 8, n), rng.uniform(12, 40, n), np.full(n, 0.75)], -1)
  step = np.stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n), np.zeros(n)], -1)
  # Ego axes = global axes (identity pose): a front camera looks along global x.
  location_g = (start[None] + np.arange(t)[:, None, None] * step[None])[..., [1, 0, 2]]
  cam = bench_track.level_camera_to_ego(0.0)
  frames = camera_frames(cam, t)
  dets = camera_detections(frames, location_g.astype(np.float32), rng.integers(0, 2, n),
                     rng.uniform(0.4, 1.0, n))
  assert dets.valid.sum() > 3 * t
  scene = camera_tracking.Scene(frames=frames, extra=dets, id_base=np.int32(0))
  _, cam_out = camera_tracking.track_scene_jit(file.replay, None, scene, track_cfg)
  many = jax.tree.map(lambda x: x[None], scene)                        # C = 1
  _, world_out = _run_full(many, track_cfg)
  to_global = np.asarray(world.cam_to_global(frames.cam_to_ego, frames.ego_to_global))
  for f in range(t):
    a = np.asarray(cam_out.valid[f])
    b = np.asarray(world_out.valid[f])
    ids_a = sorted(np.asarray(cam_out.id[f])[a])
    ids_b = sorted(np.asarray(world_out.id[f])[b])
    assert ids_a == ids_b, f
    loc_a = geometry.transform_points(to_global[f], np.asarray(cam_out.location[f])[a])
    by_id = dict(zip(np.asarray(world_out.id[f])[b], np.asarray(world_out.location[f])[b]))
    for i, loc in zip(np.asarray(cam_out.id[f])[a], loc_a):
      np.testing.assert_allclose(by_id[i], loc, atol=1e-3)


def _run_full(scene, track_cfg):
  """scene_tracking.track_scene of recorded detections (the paper config's merge rule)."""
  track = functools.partial(scene_tracking.track_scene, file.replay, merge_rule='ray')
  return jax.jit(track)(None, scene, track_cfg)


def _run(scene, track_cfg):
  return _run_full(scene, track_cfg)[1]


def test_object_driving_into_the_next_camera_keeps_its_id(track_cfg):
  t = 8
  # From straight ahead (bearing 0) to 60 degrees right at 15 m: through both views.
  bearing = np.deg2rad(np.linspace(0, -60, t))
  loc = np.stack([15 * np.cos(bearing), 15 * np.sin(bearing), np.full(t, 0.75)], -1)[:, None]
  scene = two_cameras(loc.astype(np.float32), t)
  seen = np.asarray(scene.extra.valid.any(-1))                          # [C,T]
  assert seen[0, 0] and not seen[0, -1] and seen[1, -1] and not seen[1, 0]
  out = _run(scene, track_cfg)
  reported = np.asarray(out.valid)
  assert reported.sum(1).tolist() == [1] * t                            # once per sample
  assert set(np.asarray(out.id)[reported].tolist()) == {1}              # one id throughout


def test_parked_object_passed_by_the_ego_keeps_its_id(track_cfg):
  t = 8
  ego_x = np.arange(t, dtype=np.float32) * 4.0                          # 8 m/s
  loc = np.tile(np.array([16.0, -8.0, 0.75], np.float32), (t, 1, 1))    # parked, front right
  scene = two_cameras(loc, t, ego_x=ego_x)
  seen = np.asarray(scene.extra.valid.any(-1))
  assert seen[0].any() and seen[1].any()
  out = _run(scene, track_cfg)
  reported = np.asarray(out.valid)
  frames_seen = seen.any(0)
  assert (reported.sum(1) == frames_seen).all()
  assert set(np.asarray(out.id)[reported].tolist()) == {1}


def test_object_crossing_a_gap_between_cameras_keeps_its_id(track_cfg):
  """Cameras 90 degrees apart see nothing between them (their views end at +-32 degrees): the
  coasting track moves with its world velocity and the ground-plane gate takes it over."""
  t = 10
  bearing = np.deg2rad(np.linspace(0, -90, t))
  loc = np.stack([15 * np.cos(bearing), 15 * np.sin(bearing), np.full(t, 0.75)], -1)
  vel = np.gradient(loc, 0.5, axis=0)
  scene = two_cameras(loc[:, None].astype(np.float32), t, yaws=(0.0, -90.0),
                       velocity_g=vel[:, None].astype(np.float32))
  seen = np.asarray(scene.extra.valid.any(-1)).any(0)
  assert seen[0] and seen[-1] and not seen.all()                         # a gap of unseen samples
  out = _run(scene, track_cfg.replace(max_age=3))
  reported = np.asarray(out.valid)
  assert (reported.sum(1) == seen).all()
  assert set(np.asarray(out.id)[reported].tolist()) == {1}


def _pre_hm_peak(params, frame, pre_hm, pre_image, extra):
  """file.replay, its last (padding) slot's rot_y carrying pre_hm's peak."""
  dets = file.replay(params, frame, pre_hm, pre_image, extra)
  return dets.replace(rot_y=dets.rot_y.at[-1].set(jnp.max(pre_hm)))


def test_next_cameras_pre_hm_holds_a_track_it_never_detected(track_cfg):
  """The hand-off starts at the network's input: camera 1 misses an object in the overlap at
  sample s, which camera 0 sees; at s + 1 camera 1's previous-detection heatmap holds it."""
  t = 8
  bearing = np.deg2rad(np.linspace(0, -60, t))
  loc = np.stack([15 * np.cos(bearing), 15 * np.sin(bearing), np.full(t, 0.75)], -1)[:, None]
  scene = two_cameras(loc.astype(np.float32), t)
  seen = np.asarray(scene.extra.valid.any(-1))                          # [C,T]
  s = int(np.argmax(seen[0] & seen[1]))                                 # first in the overlap
  assert seen[0, s] and seen[1, s] and not seen[1, :s].any()
  valid = np.asarray(scene.extra.valid).copy()
  valid[1, s] = False                                                   # camera 1 misses it
  scene = scene.replace(extra=scene.extra.replace(valid=valid))
  track = functools.partial(scene_tracking.track_scene, _pre_hm_peak, merge_rule='ray',
                            return_detections=True)
  _, (out, dets) = jax.jit(track)(None, scene, track_cfg)
  peak = np.asarray(dets.rot_y)[:, :, -1]                               # [T,C]
  assert peak[s + 1, 1] == pytest.approx(1.0) and peak[:s + 1, 1].max() == 0.0
  assert set(np.asarray(out.id)[np.asarray(out.valid)].tolist()) == {1}
  # Camera mode: camera 1's own tracker never had the object, so its heatmap is empty then.
  cam1 = jax.tree.map(lambda x: x[1], scene)
  _, (_, cam_dets) = camera_tracking.track_scene_jit(_pre_hm_peak, None, cam1, track_cfg,
                                              return_detections=True)
  assert np.asarray(cam_dets.rot_y)[s + 1, -1] == 0.0


def test_coasting_moves_in_the_ground_plane_only():
  location = jnp.asarray([[1.0, 2.0, 0.5], [3.0, 4.0, 1.0]])
  velocity = jnp.asarray([[0.5, -1.0, -0.6], [0.0, 0.0, 0.3]])
  np.testing.assert_allclose(scene_tracking.coast(location, velocity, 2.0),
                             [[2.0, 0.0, 0.5], [3.0, 4.0, 1.0]])


def test_parked_object_hidden_with_a_vertical_velocity_keeps_its_id(track_cfg):
  """A parked car whose velocity has a vertical part of -0.6 m/s (as the ground truth's of
  scene-0916's parked cars, -0.5 and -0.77 m/s: the jitter of the annotated heights), hidden for
  10 samples: coasting with it would sink the track 3 m under the road (~250 px at 15 m, past
  the area gate, ~160 px) by the time the car is seen again; in the ground plane it waits where
  it was."""
  t = 15
  loc = np.tile(np.array([15.0, 0.0, 0.75], np.float32), (t, 1, 1))
  vel = np.tile(np.array([0.0, 0.0, -0.6], np.float32), (t, 1, 1))
  scene = two_cameras(loc, t, yaws=(0.0,), velocity_g=vel)
  hidden = np.zeros(t, bool)
  hidden[3:13] = True
  scene = scene.replace(extra=scene.extra.replace(
      valid=np.asarray(scene.extra.valid) & ~hidden[None, :, None]))
  out = _run(scene, track_cfg.replace(max_age=12))
  reported = np.asarray(out.valid)
  assert (reported.sum(1) == ~hidden).all()
  assert set(np.asarray(out.id)[reported].tolist()) == {1}


# ----------------------------------------------------------------------------- six cameras
@pytest.fixture(scope='module')
def cache6(tmp_path_factory):
  """dataroot -> its six-camera cache folder, one per dataroot (converted on first use)."""
  return functools.cache(lambda root: str(tmp_path_factory.mktemp('cache6')))


def _gt_scene_mode(root, out, cache6, matcher: str = 'greedy', score: bool = True, **track):
  """`cftrack track --detections gt` in scene mode over six cameras, scored by `cftrack eval`
  against the devkit's whole (unrestricted) ground truth (score=False: tracked only, returns
  None); track: cfg.track overrides."""
  cfg = synthetic_small.get_config()
  cfg.dataroot, cfg.version = str(root), 'v1.0-mini'
  cfg.cache_dir = cache6(str(root))
  cfg.data.cameras = CAMERAS6
  cfg.track.mode = 'scene'
  cfg.track.merge = 'center'   # exact duplicates (no noise): the class-aware centre distance
  cfg.track.num_slots = 256
  # The devkit interpolates its ground truth over the samples where an object has no point; a
  # track coasts max_age samples at most: here longer than any such gap.
  cfg.track.max_age = 50
  cfg.track.matcher = matcher
  cfg.track.update(track)
  track_lib.track(cfg, out, detections='gt', split='mini_val')
  if score:
    return evaluate.evaluate(out, root, 'v1.0-mini', 'mini_val', render=False)['tracking']
  return None


def test_real_six_cameras_ground_truth_in_scene_mode(real6_root, tmp_path_factory, cache6):
  m = _gt_scene_mode(real6_root, tmp_path_factory.mktemp('real6'), cache6)
  # Camera mode on the same input: AMOTA 0.745, IDS 134 (README). Coasting in the ground plane
  # removed the 3 switches of two cars hidden 10 and 11 samples (their tracks had sunk 2.2 and
  # 3 m with the annotations' vertical velocity). The greedy matcher (detections in score
  # order) keeps 6, none a tracking error that a cost could fix at alpha 1, beta 0: three
  # parked cars in a row along a camera ray (16.6, 21.2 and 23.5 m deep, their centres 1-9 px
  # apart), two of them hidden one sample, where a higher-scored detection takes the
  # neighbour's track 1.9 px away before the neighbour's own detection (0.5 px) comes; a new
  # pedestrian taking a neighbour's track 1.8 m away through the ground-plane gate before that
  # neighbour's own detection (0 m); a pedestrian merged away at sample 0 by the 'center' rule
  # (0.6 m from one seen by two cameras) that then takes that one's track (30 px against 0 px).
  assert m['amota'] > 0.99 and m['ids'] <= 6 and m['recall'] > 0.99
  # The optimal assignment resolves all of them: no id switch.
  m = _gt_scene_mode(real6_root, tmp_path_factory.mktemp('real6_h'), cache6, 'hungarian')
  assert m['amota'] > 0.99 and m['ids'] == 0 and m['recall'] > 0.99


@pytest.mark.slow
def test_synthetic_six_cameras_ground_truth_in_scene_mode(tmp_path_factory, cache6):
  """The default world over six cameras (slow: it writes its own world; the same path, noise-free
  ground truth in scene mode scored by the devkit on a six-camera synthetic world, runs by default
  in test_the_paper_pool_holds_a_dense_360_degree_scene, and on the real fixture in
  test_real_six_cameras_ground_truth_in_scene_mode)."""
  root = synth.write_dataset(tmp_path_factory.mktemp('synth6'), scenes=4, samples_per_scene=6,
                             cameras=CAMERAS6)
  m = _gt_scene_mode(root, tmp_path_factory.mktemp('synth6_out'), cache6)
  assert m['amota'] > 0.93 and m['ids'] <= 1


def test_the_paper_pool_holds_a_dense_360_degree_scene(dense_root, tmp_path_factory, cache6,
                                                      capsys):
  """The dense world (over 128 evaluated objects in its scene, over 100 in each sample) tracked
  noise-free in scene mode with cftrack_jax/configs/paper_nuscenes.py's pool: nothing lost,
  AMOTA >= 0.99. The paper config's old pool of 128 slots for all six cameras loses births there,
  which run.json counts and one warning line reports."""
  paper = tracker_defaults.track_config()
  out = tmp_path_factory.mktemp('dense_paper')
  m = _gt_scene_mode(dense_root, out, cache6, num_slots=paper.num_slots,
                     max_age=paper.max_age)
  lost = json.loads((out / 'run.json').read_text())['lost']
  assert not any(lost.values()), lost
  assert m['amota'] >= 0.99, m
  boxes = lambda results: sum(map(len, json.loads(
      (results / 'tracking_results.json').read_text())['results'].values()))
  capsys.readouterr()
  small = tmp_path_factory.mktemp('dense_128')
  # Not scored (the devkit would take half the test): the objects without a slot are missing
  # from the export.
  _gt_scene_mode(dense_root, small, cache6, score=False, num_slots=128, max_age=paper.max_age)
  lost = json.loads((small / 'run.json').read_text())['lost']
  assert lost['births'] > 0 and boxes(small) < boxes(out)
  warning = [line for line in capsys.readouterr().err.splitlines() if 'track slot' in line]
  assert len(warning) == 1 and f"{lost['births']} detections" in warning[0]
  assert 'raise --config.track.num_slots (now 128)' in warning[0]


def test_network_in_scene_mode(small_cfg_factory, tmp_path):
  """The network as scene mode's detect_fn (vmapped over the cameras inside the scan), through
  track_split and the export: untrained, with the thresholds lowered so that it reports."""
  from cftrack_jax.model import inference  # pylint: disable=g-import-not-at-top
  from cftrack_jax.model import network  # pylint: disable=g-import-not-at-top
  cfg = small_cfg_factory()
  cfg.track.mode = 'scene'
  cfg.track.track_thresh = cfg.track.new_thresh = cfg.track.pre_thresh = 0.0
  seqs = split_lib.load_split(cfg, 'mini_val')
  variables = network.init_variables(cfg, jax.random.PRNGKey(0))
  # Untrained dims are <= 0, which decoding drops (CenterFusion's rule): start them at 2 m.
  dim = variables['params']['primary']['dim']['conv1']
  dim['bias'] = jnp.full_like(dim['bias'], 2.0)
  dim['kernel'] = jnp.zeros_like(dim['kernel'])
  results, _ = split_lib.track_split(cfg, seqs, inference.make_detect_fn(cfg), variables, 4)
  [(groups, out, dets)] = results
  assert isinstance(out, scene_tracking.WorldOutput) and out.valid.shape[:2] == (2, 7)
  for s, [seq] in enumerate(groups):
    assert not dets.valid[s, 0, seq.num_frames:].any()       # padding: nothing detected
    assert not out.valid[s, seq.num_frames:].any() and out.valid[s, :seq.num_frames].any()
  content = split_lib.results_dicts(results, seqs, ('tracking',))['tracking']['results']
  assert sum(map(len, content.values())) > 0


def test_smoothing_filters_a_parked_objects_location_and_velocity(track_cfg):
  """cfg.track.smooth_location / smooth_velocity: a matched track keeps that share of its
  prediction, against a NumPy exponential filter of the jittered detections; 0 reports them."""
  t, g, gv = 8, 0.6, 0.5
  jitter = np.where(np.arange(t) % 2 == 0, 1.0, -1.0)[:, None].astype(np.float32)
  loc = (np.array([16.0, 2.0, 0.75], np.float32) + jitter * [0.6, 0.2, 0.0])[:, None]
  vel = (jitter * [0.2, -0.1, 0.0]).astype(np.float32)[:, None]
  scene = two_cameras(loc, t, velocity_g=vel)
  assert np.asarray(scene.extra.valid[0, :, 0]).all()                  # front camera only
  assert not np.asarray(scene.extra.valid[1]).any()
  x, v, want = loc[0, 0], vel[0, 0], [loc[0, 0]]
  for f in range(1, t):
    pred = x + v * np.array([1.0, 1.0, 0.0]) * 0.5
    x, v = g * pred + (1 - g) * loc[f, 0], gv * v + (1 - gv) * vel[f, 0]
    want.append(x)
  f32 = jnp.float32
  out = _run(scene, track_cfg.replace(smooth_location=f32(g), smooth_velocity=f32(gv)))
  assert np.asarray(out.valid[:, 0]).all() and set(np.asarray(out.id[:, 0]).tolist()) == {1}
  np.testing.assert_allclose(np.asarray(out.location[:, 0]), np.stack(want), atol=1e-4)
  np.testing.assert_allclose(np.asarray(out.velocity[-1, 0]), v, atol=1e-5)
  plain = _run(scene, track_cfg)
  np.testing.assert_allclose(np.asarray(plain.location[:, 0]), loc[:, 0], atol=1e-4)


def test_smoothing_is_refused_where_it_cannot_apply():
  with pytest.raises(ValueError, match='smooth_location must be in'):
    camera_tracking.TrackConfig.from_config({'smooth_location': 1.0})
  cfg = synthetic_small.get_config()
  cfg.track.mode, cfg.track.smooth_velocity = 'camera', 0.5
  with pytest.raises(tracker.TrackError, match='smooth_velocity = 0.5 needs cfg.track.mode'):
    tracker.mode_of(cfg.track)
  cfg.track.mode = 'scene'
  assert tracker.mode_of(cfg.track) == 'scene'
