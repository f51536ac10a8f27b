"""`cftrack bench track`: the association and the scene scan against their references.

Figures (flat, docs/design.md §12: a ratio against a reference measured in the same run is
`<what>_speedup` = reference time / our time):

* association_ms: the vmapped, jitted greedy association (costs + matching) of `frames` frames of
  K = 100 detection slots (40 valid) and M = 128 track slots (50 live), all frames in one call;
  association_numpy_ms: CenterTrack's Tracker.step distance/gating + greedy_assignment loop in
  NumPy on the same, unpadded inputs, frame after frame; association_speedup.
  association_ms is `association.associate`, what the tracker runs ('auto': the streamed row
  loop on CPU, the rounds on accelerators). The exact greedy implementations one by one:
  association_streamed_ms (`greedy_associate`: row costs computed inside the row loop),
  association_sequential_ms (the row loop over a precomputed [K,M] matrix) and
  association_rounds_ms (parallel rounds over the matrix).
* track_scene_ms: `camera_tracking.track_scene_jit` (one lax.scan) over a `scene_frames`-frame
  scene; track_loop_ms: the Python loop of the jitted step over the same scene; track_scene_speedup.
  track_ms_per_frame. With a network detect_fn: detect_ms_per_frame and detect_share (the
  network's part of the scan's time, from the detect_fn jitted alone over the same frames).
* Scene mode on six-camera samples (`bench_six_cameras`): the scene scan against the six
  camera-mode scans with the small config's network, and scene mode's own work (lift, merge,
  association, update, pre_hm) as a share of the network's time.
Times are medians over `repeats` runs after a warm-up (compilation excluded).
"""

from __future__ import annotations

import types as pytypes

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import reference
from benchmarks import suite
from cftrack_jax.core import types
from cftrack_jax.detections import gt as gt_detections
from cftrack_jax.tracking import association
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import defaults as tracker_defaults


def random_frames(frames: int = 64, k: int = 100, n_det: int = 40, m: int = 128, n_trk: int = 50,
                  seed: int = 0):
  """Padded Detections [F,K] / TrackState [F,M] and the unpadded NumPy cases of each frame."""
  rng = np.random.default_rng(seed)
  dets, trks, cases = [], [], []
  for _ in range(frames):
    tr_ct = rng.uniform([0, 300], [1600, 600], (n_trk, 2))
    tr_wh = rng.uniform(20, 200, (n_trk, 2))
    tr_cls = rng.integers(0, 4, n_trk)
    src = rng.choice(n_trk, n_det, replace=False)
    ct = tr_ct[src] + rng.normal(0, 15, (n_det, 2))
    wh = tr_wh[src] * rng.uniform(0.9, 1.1, (n_det, 2))
    tracking_off = tr_ct[src] - ct + rng.normal(0, 5, (n_det, 2))
    cls = tr_cls[src]
    cases.append((ct, tracking_off, np.concatenate([ct - wh / 2, ct + wh / 2], 1), cls, tr_ct,
                  np.concatenate([tr_ct - tr_wh / 2, tr_ct + tr_wh / 2], 1), tr_cls))
    pad = lambda x, size, fill=0: np.concatenate(
        [x, np.full((size - len(x),) + x.shape[1:], fill, x.dtype)]).astype(
            np.float32 if x.dtype.kind == 'f' else np.int32)
    dets.append(types.Detections(
        score=pad(np.sort(rng.uniform(0.3, 1, n_det))[::-1], k), cls=pad(cls, k, -1),
        center=pad(ct, k), bbox=pad(cases[-1][2], k), tracking=pad(tracking_off, k),
        depth=pad(rng.uniform(5, 50, n_det), k), dim=np.ones((k, 3), np.float32),
        rot_y=np.zeros(k, np.float32), velocity=np.zeros((k, 3), np.float32),
        attribute=np.full(k, -1, np.int32), location=np.zeros((k, 3), np.float32),
        valid=np.arange(k) < n_det))
    state = camera_tracking.init_state(m, (1, 1))
    trks.append(jax.device_get(state.replace(
        id=jnp.asarray(pad(np.arange(n_trk), m, -1)), cls=jnp.asarray(pad(tr_cls, m, -1)),
        center=jnp.asarray(pad(tr_ct, m)), bbox=jnp.asarray(pad(cases[-1][5], m)),
        depth=jnp.asarray(pad(rng.uniform(5, 50, n_trk), m)))))
  stack = lambda xs: jax.tree.map(lambda *a: np.stack(a), *xs)
  return stack(dets), stack(trks), cases


def bench_association(frames: int = 64, repeats: int = 20) -> dict:
  dets, trks, cases = random_frames(frames)
  dets, trks = jax.device_put((dets, trks))

  def run(one):
    return jax.jit(jax.vmap(one))

  def on_matrix(method):
    return run(lambda d, t: association.greedy_match(
        association.pairwise_costs(d, t, 1.0, 0.0, 0.0, gate='area'), method))

  variants = {
      'association_ms': run(lambda d, t: association.associate(d, t, 1.0, 0.0, 0.0)[0]),
      'association_streamed_ms': run(
          lambda d, t: association.greedy_associate(d, t, 1.0, 0.0, 0.0)),
      'association_sequential_ms': on_matrix('sequential'),
      'association_rounds_ms': on_matrix('rounds'),
  }
  out = {name: suite.median_ms(lambda: fn(dets, trks), repeats) for name, fn in variants.items()}
  ref = suite.median_ms(lambda: [reference.centertrack_greedy(*c) for c in cases],
                        max(3, repeats // 4))
  # The benchmark compares equal work: check that every variant gives the reference's matches.
  for name, fn in variants.items():
    got = np.asarray(fn(dets, trks))
    for f, c in enumerate(cases):
      want = reference.centertrack_greedy(*c)
      pairs = [(i, int(j)) for i, j in enumerate(got[f]) if j >= 0]
      assert pairs == [(i, int(j)) for i, j in want], (name, f)
  return {**out, 'association_numpy_ms': ref, 'association_speedup': ref / out['association_ms'],
          'association_frames': frames}


def synthetic_scene(frames: int = 40, objects: int = 48, input_hw=(448, 800), seed: int = 0):
  """A gt Scene of `objects` moving cars (one class: every pair is a candidate) in front of a
  static camera with nuScenes CAM_FRONT-like intrinsics."""
  rng = np.random.default_rng(seed)
  calib = np.array([[1266.0, 0, 816, 0], [0, 1266, 491, 0], [0, 0, 1, 0]], np.float32)
  loc0 = np.stack([rng.uniform(-20, 20, objects), rng.uniform(0, 2, objects),
                   rng.uniform(8, 60, objects)], 1)
  vel = np.stack([rng.normal(0, 1.5, objects), np.zeros(objects), rng.normal(0, 3, objects)], 1)
  born = rng.integers(0, frames // 2, objects)
  life = rng.integers(4, frames + 1, objects)
  records = []
  for f in range(frames):
    loc = loc0 + vel * 0.5 * f
    loc[:, 2] = np.maximum(loc[:, 2], 3.0)
    center = (calib[:, :3] @ loc.T).T
    center = center[:, :2] / center[:, 2:]
    half = 1266.0 * np.array([2.0, 0.8]) / loc[:, 2:3]
    boxes = types.Boxes(
        bbox=np.concatenate([center - half, center + half], 1).astype(np.float32),
        center=center.astype(np.float32), location=loc.astype(np.float32),
        depth=loc[:, 2].astype(np.float32), dim=np.tile(np.float32([1.5, 1.8, 4.5]), (objects, 1)),
        rot_y=np.zeros(objects, np.float32), alpha=np.zeros(objects, np.float32),
        velocity=vel.astype(np.float32), velocity_mask=np.ones(objects, bool),
        cls=np.zeros(objects, np.int32), attribute=np.full(objects, -1, np.int32),
        track_id=np.arange(objects, dtype=np.int32), mask=(f >= born) & (f < born + life))
    records.append(pytypes.SimpleNamespace(
        boxes=boxes, calib=calib, cam_to_ego=np.eye(4), ego_to_global=np.eye(4),
        timestamp=int(f * 500_000), image_size=(1600, 900)))
  return gt_detections.gt_scene(records, input_hw)


def bench_scene(frames: int = 40, repeats: int = 5, detect_fn=None, params=None,
                num_slots: int = 128, input_hw=(448, 800)) -> dict:
  scene = jax.device_put(synthetic_scene(frames, input_hw=input_hw))
  if detect_fn is None:
    detect_fn = gt_detections.detect
    params = gt_detections.Noise.create(center_px=2.0, drop=0.05, fp=1.0)
  cfg = camera_tracking.TrackConfig.from_config({}, num_slots=num_slots, max_age=2)
  scan = suite.median_ms(lambda: camera_tracking.track_scene_jit(detect_fn, params, scene, cfg),
                         repeats)
  loop = suite.median_ms(lambda: camera_tracking.track_scene_loop(detect_fn, params, scene, cfg),
                    max(2, repeats // 2))
  out = {'track_scene_ms': scan, 'track_loop_ms': loop, 'track_scene_speedup': loop / scan,
         'track_ms_per_frame': scan / frames, 'track_frames': frames,
         'track_input_hw': list(input_hw)}
  if detect_fn is not gt_detections.detect:
    state = camera_tracking.init_state(num_slots, input_hw)
    pre_hm = jnp.zeros(tuple(input_hw) + (1,), jnp.float32)
    det_all = jax.jit(jax.vmap(lambda f, e: detect_fn(params, f, pre_hm, state.pre_image, e)))
    det_ms = suite.median_ms(lambda: det_all(scene.frames, scene.extra), repeats)
    out.update(detect_ms_per_frame=det_ms / frames, detect_share=det_ms / scan)
  return out


# The six nuScenes cameras' headings (deg, left positive) of the scene-mode benchmark's rig.
POOL_SLOTS = (128, 256, 512)   # the six-camera rows' track pools M (scene_association_*_mM)
RIG_YAWS = (0.0, -55.0, -110.0, 180.0, 110.0, 55.0)


def level_camera_to_ego(yaw_deg: float, height: float = 1.5) -> np.ndarray:
  """[4,4] f32 cam_to_ego of a level camera `height` m up, looking along ego heading yaw_deg
  (ego x forward, z up; camera x right, y down, z forward)."""
  yaw = np.deg2rad(yaw_deg)
  m = np.eye(4)
  m[:3, :3] = np.stack([[np.sin(yaw), -np.cos(yaw), 0.0], [0.0, 0.0, -1.0],
                        [np.cos(yaw), np.sin(yaw), 0.0]], 1)   # columns: camera x, y, z
  m[2, 3] = height
  return m.astype(np.float32)


def _rig(scene: camera_tracking.Scene, yaws=RIG_YAWS) -> camera_tracking.Scene:
  """One camera's Scene [T] as C level cameras at headings `yaws` [C,T] (the same images and
  ground truth: the timing, not the geometry, is measured)."""
  t = scene.frames.valid.shape[0]
  cams = [scene.replace(frames=scene.frames.replace(
      cam_to_ego=np.tile(level_camera_to_ego(yaw), (t, 1, 1)))) for yaw in yaws]
  return jax.tree.map(lambda *a: np.stack(a), *cams)


def bench_six_cameras(frames: int = 8, repeats: int = 3, config=None,
                      scene_only: bool = False) -> dict:
  """Scene mode against camera mode on six-camera samples, with the small config's network
  (or `config`'s, at its resolution; scene_only: scene_mode_ms_per_sample alone).

  scene_mode_ms_per_sample: scene_tracking.track_scene (network on the six images, lift, merge,
  association, update) per sample; camera_mode_ms_per_sample: the six (scene, camera) scans
  of camera_tracking.track_scenes on the same frames; network_ms_per_sample: the network (+ decode)
  alone on the six frames; scene_association_ms_per_sample: scene mode replaying the recorded
  detections (no network: lift + merge + association + update + pre_hm) and its share of the
  network's time, scene_association_share.
  """
  from cftrack_jax.configs import synthetic_small  # pylint: disable=g-import-not-at-top
  from cftrack_jax.detections import file as file_detections  # pylint: disable=g-import-not-at-top
  from cftrack_jax.model import inference  # pylint: disable=g-import-not-at-top
  from cftrack_jax.model import network  # pylint: disable=g-import-not-at-top
  from cftrack_jax.tracking import scene as scene_tracking  # pylint: disable=g-import-not-at-top
  cfg = config or synthetic_small.get_config()
  hw = (cfg.data.input_h, cfg.data.input_w)
  rig = _rig(synthetic_scene(frames, input_hw=hw))
  rig = rig.replace(extra=None)
  variables = network.init_variables(cfg, jax.random.PRNGKey(0))
  head = variables['params']['primary']['dim']['conv1']   # dims > 0: decoding keeps the boxes
  head['bias'] = jnp.full_like(head['bias'], 2.0)
  detect = inference.make_detect_fn(cfg)
  track_cfg = camera_tracking.TrackConfig.from_config(cfg.track, track_thresh=0.0, new_thresh=0.0)
  rig = jax.device_put(rig)
  merge = str(cfg.track.merge)
  scene_fn = jax.jit(lambda v, s: scene_tracking.track_scene(detect, v, s, track_cfg, merge,
                                                             return_detections=True))
  _, (_, dets) = scene_fn(variables, rig)
  if scene_only:
    return {'six_cameras_frames': frames, 'six_cameras_input': f'{hw[1]}x{hw[0]}',
            'scene_mode_ms_per_sample': suite.median_ms(lambda: scene_fn(variables, rig),
                                                        repeats) / frames}
  camera_fn = jax.jit(lambda v, s: camera_tracking.track_scenes(detect, v, s, track_cfg))
  net_fn = jax.jit(jax.vmap(jax.vmap(
      lambda f: detect(variables, f, jnp.zeros(hw + (1,)), f.image, None))))
  replay = rig.replace(extra=jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), dets))  # [C,T,K]
  replay_fn = jax.jit(lambda s, c: scene_tracking.track_scene(file_detections.replay, None, s,
                                                              c, merge))
  per = lambda ms: ms / frames
  scene_ms = suite.median_ms(lambda: scene_fn(variables, rig), repeats)
  camera_ms = suite.median_ms(lambda: camera_fn(variables, jax.tree.map(lambda x: x[None], rig)),
                              repeats)
  net_ms = suite.median_ms(lambda: net_fn(rig.frames), repeats)
  assoc_ms = suite.median_ms(lambda: replay_fn(replay, track_cfg), repeats)
  out = {'six_cameras_frames': frames, 'scene_mode_ms_per_sample': per(scene_ms),
         'camera_mode_ms_per_sample': per(camera_ms), 'network_ms_per_sample': per(net_ms),
         'scene_association_ms_per_sample': per(assoc_ms),
         'scene_association_share': assoc_ms / net_ms,
         'scene_association_slots': int(track_cfg.num_slots)}
  # The same at the pool sizes of `cftrack study capacity` and the paper config's default.
  for m in sorted({*POOL_SLOTS, int(tracker_defaults.track_config().num_slots)}):
    ms = suite.median_ms(lambda m=m: replay_fn(replay, track_cfg.replace(num_slots=m)), repeats)
    out[f'scene_association_ms_per_sample_m{m}'] = per(ms)
    out[f'scene_association_share_m{m}'] = ms / net_ms
  return out


def bench_track(frames: int = 64, scene_frames: int = 40, repeats: int = 20, detect_fn=None,
                params=None, six_cameras: bool = True) -> dict:
  """All figures of `cftrack bench track` (see the module docstring)."""
  out = {'device': jax.devices()[0].platform}
  out.update(bench_association(frames, repeats))
  out.update(bench_scene(scene_frames, max(3, repeats // 4), detect_fn, params))
  if six_cameras:
    out.update(bench_six_cameras(repeats=max(3, repeats // 4)))
  return out
