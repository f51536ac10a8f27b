"""Tracker lifecycle, the scene scan and its invariants (small shapes, shared compilations)."""

from __future__ import annotations

from hypothesis import given
from hypothesis import settings
from hypothesis import strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.detections import gt
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import tracker
from tests.helpers.camera_cases import CALIB
from tests.helpers.camera_cases import CFG
from tests.helpers.camera_cases import HW
from tests.helpers.camera_cases import M
from tests.helpers.camera_cases import scene_of
from tests.helpers.camera_cases import T

NOISY = gt.Noise.create(center_px=3.0, depth_m=0.5, velocity_mps=0.3, drop=0.2, fp=2,
                                   seed=1, num_fp_slots=4)


def tree_equal(a, b):
  return all(np.array_equal(np.asarray(x), np.asarray(y))
             for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_scan_equals_python_loop():
  scene = scene_of(3)
  s_scan, o_scan = camera_tracking.track_scene_jit(gt.detect, NOISY, scene, CFG)
  s_loop, o_loop = camera_tracking.track_scene_loop(gt.detect, NOISY, scene, CFG)
  assert tree_equal(o_scan, o_loop)
  assert tree_equal(s_scan, s_loop)
  assert int(np.asarray(o_scan.valid).sum()) > T  # something was tracked


def _stack_cameras(*scenes):
  return jax.tree.map(lambda *x: np.stack(x)[None], *scenes)        # [S=1, C, ...]


def test_padded_frames_are_no_ops_and_no_recompilation():
  fn = tracker.track_scenes_jit
  padded = scene_of(5, num_frames=T, n_frames=T - 3)    # 3 padding frames at the end
  before = fn._cache_size()
  state_p, out_p = fn(gt.detect, NOISY, _stack_cameras(padded, scene_of(6)), CFG, 'camera')
  fn(gt.detect, NOISY, _stack_cameras(scene_of(7), scene_of(8)), CFG, 'camera')
  assert fn._cache_size() == before + 1                  # one compile for both batches
  assert not np.asarray(out_p.valid)[0, 0, T - 3:].any()
  # The padded scene's final state is the state after its last real frame (python loop).
  state = camera_tracking.init_state(M, HW, padded.id_base)
  for t in range(T - 3):
    frame, extra = jax.tree.map(lambda x, t=t: x[t], (padded.frames, padded.extra))
    state, out = camera_tracking.step_jit(gt.detect, NOISY, state, frame, extra, CFG)
    assert tree_equal(jax.tree.map(lambda x, t=t: x[0, 0, t], out_p), out)
  assert tree_equal(jax.tree.map(lambda x: x[0, 0], state_p), state)


def test_cameras_draw_disjoint_ids():
  scenes = [scene_of(9, id_base=int(camera_tracking.camera_id_base(c))) for c in range(2)]
  _, out = tracker.track_scenes_jit(gt.detect, NOISY, _stack_cameras(*scenes), CFG, 'camera')
  ids = [set(np.asarray(out.id)[0, c][np.asarray(out.valid)[0, c]].tolist()) for c in range(2)]
  assert ids[0] and ids[1] and not ids[0] & ids[1]
  assert all(1 <= i < camera_tracking.ID_BLOCK for i in ids[0])
  assert all(camera_tracking.ID_BLOCK < i < 2 * camera_tracking.ID_BLOCK for i in ids[1])


@jax.jit
def _random_run(key):
  """The tracker on fully random detections, T frames of K = 10 slots."""
  k = 10
  def frame_dets(key):
    ks = jax.random.split(key, 6)
    center = jax.random.uniform(ks[0], (k, 2)) * 200
    wh = 5 + jax.random.uniform(ks[1], (k, 2)) * 60
    return types.Detections(
        score=jnp.sort(jax.random.uniform(ks[2], (k,)))[::-1],
        cls=jax.random.randint(ks[3], (k,), 0, 2), center=center,
        bbox=jnp.concatenate([center - wh / 2, center + wh / 2], -1),
        tracking=jax.random.normal(ks[4], (k, 2)) * 10, depth=jnp.full((k,), 10.0),
        dim=jnp.ones((k, 3)), rot_y=jnp.zeros(k), velocity=jnp.zeros((k, 3)),
        attribute=jnp.full((k,), -1), location=jnp.ones((k, 3)),
        valid=jax.random.uniform(ks[5], (k,)) < 0.8)
  frame = gt.blank_frame(CALIB, np.eye(4), np.eye(4), 0.0, (1600, 900), HW)
  frame = jax.tree.map(jnp.asarray, frame)
  def body(state, key):
    return camera_tracking.update(state, frame_dets(key), frame, CFG)
  return jax.lax.scan(body, camera_tracking.init_state(M, HW), jax.random.split(key, T))


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1))
def test_ids_unique_and_never_reused(seed):
  state, out = jax.device_get(_random_run(jax.random.PRNGKey(seed)))
  seen_dead = set()
  prev = set()
  for f in range(T):
    live = out.id[f][out.id[f] >= 0]
    assert len(np.unique(live)) == len(live)              # one slot per id
    assert not set(live.tolist()) & seen_dead             # a dead id never comes back
    seen_dead |= prev - set(live.tolist())
    prev = set(live.tolist())
  assert state.next_id == 1 + len(seen_dead | prev)


def _one_det(center, score, cls=0, wh=40.0, depth=20.0, velocity=(0.0, 0.0, 0.0), k=3):
  """Detections with one valid slot."""
  c = np.zeros((k, 2), np.float32)
  c[0] = center
  valid = np.zeros(k, bool)
  valid[0] = True
  s = np.zeros(k, np.float32)
  s[0] = score
  v = np.zeros((k, 3), np.float32)
  v[0] = velocity
  loc = np.zeros((k, 3), np.float32)
  loc[0] = geometry.unproject_2d_to_3d(np.asarray(center, np.float32), np.float32(depth), CALIB)
  return types.Detections(
      score=s, cls=np.full(k, cls, np.int32), center=c,
      bbox=np.concatenate([c - wh / 2, c + wh / 2], 1), tracking=np.zeros((k, 2), np.float32),
      depth=np.full(k, depth, np.float32), dim=np.ones((k, 3), np.float32),
      rot_y=np.zeros(k, np.float32), velocity=v, attribute=np.full(k, -1, np.int32),
      location=loc, valid=valid)


_update = jax.jit(camera_tracking.update)
HAND_CFG = camera_tracking.TrackConfig.from_config({}, num_slots=4, max_age=2, new_thresh=0.5,
                                            track_thresh=0.1, propagate=True)


def _frame(t, valid=True):
  return gt.blank_frame(CALIB, np.eye(4), np.eye(4), t, (1600, 900), HW, valid=valid)


def test_lifecycle_hand_case():
  cfg = HAND_CFG.replace(propagate=False)
  s = camera_tracking.init_state(4, HW, id_base=0)
  # A low-score detection opens nothing; a confident one opens id 1.
  s, out = _update(s, _one_det((800, 450), 0.3), _frame(0.0), cfg)
  assert not np.asarray(out.valid).any() and int(s.next_id) == 1
  s, out = _update(s, _one_det((800, 450), 0.9), _frame(0.5), cfg)
  assert np.asarray(out.id)[np.asarray(out.valid)].tolist() == [1]
  # A weak detection (track_thresh < score <= new_thresh) continues the track.
  s, out = _update(s, _one_det((805, 452), 0.2), _frame(1.0), cfg)
  j = int(np.argmax(np.asarray(out.valid)))
  assert int(out.id[j]) == 1 and int(s.active[j]) == 2 and int(s.age[j]) == 1
  # Unmatched: coasts max_age = 2 frames (not reported), then dies; a padded frame changes nothing.
  far = _one_det((100, 100), 0.9, cls=1)
  s, out = _update(s, far, _frame(1.5), cfg)
  assert int(s.age[j]) == 2 and int(s.active[j]) == 0 and int(s.id[j]) == 1
  assert np.asarray(out.id)[np.asarray(out.valid)].tolist() == [2]
  s2, out2 = _update(s, _one_det((500, 500), 0.9), _frame(1.75, valid=False), cfg)
  assert tree_equal(s2, s) and not np.asarray(out2.valid).any()
  s, _ = _update(s, far, _frame(2.0), cfg)
  assert int(s.id[j]) == 1 and int(s.age[j]) == 3
  s, _ = _update(s, far, _frame(2.5), cfg)
  assert int(s.id[j]) == -1                              # died after 2 unmatched frames


def test_propagation_moves_coasting_tracks():
  cfg = HAND_CFG
  s = camera_tracking.init_state(4, HW)
  s, _ = _update(s, _one_det((800, 450), 0.9, velocity=(2.0, 0.0, -4.0)), _frame(0.0), cfg)
  j = int(np.argmax(np.asarray(s.id) >= 0))
  loc0 = np.asarray(s.location[j])
  s, _ = _update(s, _one_det((100, 100), 0.9, cls=1), _frame(0.5), cfg)
  np.testing.assert_allclose(np.asarray(s.location[j]), loc0 + 0.5 * np.array([2.0, 0, -4.0]),
                             rtol=1e-6)
  uv = geometry.project_to_image(np.asarray(s.location[j])[None], CALIB)[0]
  np.testing.assert_allclose(np.asarray(s.center[j]), uv, rtol=1e-5)
  assert float(s.depth[j]) == pytest.approx(float(loc0[2]) - 2.0)


def test_render_pre_hm_matches_centertrack_drawing():
  s = camera_tracking.init_state(4, HW)
  s = s.replace(id=jnp.asarray([1, 2, 3, -1]), active=jnp.asarray([1, 0, 1, 0]),
                score=jnp.asarray([0.9, 0.9, 0.05, 0.9]),
                bbox=jnp.asarray([[410.0, 310, 905, 712], [0, 0, 100, 100],
                                  [1000, 100, 1200, 300], [0, 0, 50, 50]]))
  frame = _frame(0.0)
  hm = np.asarray(camera_tracking.render_pre_hm(s, frame.trans_input, HW, 0.1))[..., 0]
  # NumPy reference (CenterTrack _get_additional_inputs + draw_umich_gaussian) for track 0 only
  # (the box is chosen away from integer centres and sizes, where float rounding would decide).
  corners = geometry.affine_transform(np.array([[410.0, 310], [905, 712]]), frame.trans_input)
  x1, y1 = np.clip(corners[0], 0, [HW[1] - 1, HW[0] - 1])
  x2, y2 = np.clip(corners[1], 0, [HW[1] - 1, HW[0] - 1])
  h, w = y2 - y1, x2 - x1
  r = max(0, int(geometry.gaussian_radius(np.ceil(h), np.ceil(w))))
  cx, cy = int((x1 + x2) / 2), int((y1 + y2) / 2)
  sigma = (2 * r + 1) / 6
  want = np.zeros(HW)
  for y in range(max(0, cy - r), min(HW[0], cy + r + 1)):
    for x in range(max(0, cx - r), min(HW[1], cx + r + 1)):
      g = np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma * sigma))
      want[y, x] = g if g >= np.finfo(np.float32).eps else 0
  np.testing.assert_allclose(hm, want, atol=1e-6)
  assert hm[cy, cx] == 1.0


def test_bad_config_is_refused():
  with pytest.raises(ValueError, match='gate'):
    camera_tracking.TrackConfig.from_config({'gate': 'iou'})
  with pytest.raises(ValueError, match='radius'):
    camera_tracking.TrackConfig.from_config({'gate': 'radius'})
  with pytest.raises(ValueError, match='unknown noise'):
    gt.Noise.parse('center=3')


# ----------------------------------------------------------------------------- a full pool
def _dets(centers_scores, k=5, wh=40.0):
  """Detections of class 0 at the given (centre, score)s, in descending score order."""
  one = [_one_det(c, s, wh=wh, k=1) for c, s in sorted(centers_scores, key=lambda x: -x[1])]
  pad = _one_det((0, 0), 0.0, k=k - len(one))
  pad = pad.replace(valid=np.zeros(k - len(one), bool))
  return jax.tree.map(lambda *a: np.concatenate(a), *one, pad)


A, B, C, D, E, F = ((200 + 200 * i, 450) for i in range(6))


def test_births_take_the_longest_unseen_coasting_slot_and_are_counted():
  cfg = HAND_CFG.replace(num_slots=3, max_age=10, propagate=False)
  s = camera_tracking.init_state(3, HW)
  ids_at = lambda s, *where: [int(np.asarray(s.id)[np.argmin(np.abs(np.asarray(s.center)[:, 0]
                                                                    - w[0]))]) for w in where]
  lost = lambda out: (int(out.lost.births), int(out.lost.evicted))
  s, out = _update(s, _dets([(A, 0.9), (B, 0.8), (C, 0.7)]), _frame(0.0), cfg)
  assert sorted(np.asarray(s.id).tolist()) == [1, 2, 3] and lost(out) == (0, 0)
  # B and C coast, unseen as long: the new D takes the slot of the lower-scored C.
  s, out = _update(s, _dets([(A, 0.9)]), _frame(0.5), cfg)
  s, out = _update(s, _dets([(A, 0.9), (D, 0.95)]), _frame(1.0), cfg)
  assert lost(out) == (0, 1)
  assert ids_at(s, A, B, D) == [1, 2, 4] and 3 not in np.asarray(s.id).tolist()
  assert np.asarray(out.id)[np.asarray(out.valid)].tolist().count(4) == 1   # D is reported
  # E takes B's slot (unseen 3 frames) and never the matched A's or D's.
  s, out = _update(s, _dets([(A, 0.9), (D, 0.95), (E, 0.85)]), _frame(1.5), cfg)
  assert lost(out) == (0, 1) and ids_at(s, A, D, E) == [1, 4, 5]
  # Every slot matched: F finds none and is counted; nothing is evicted.
  s, out = _update(s, _dets([(A, 0.9), (D, 0.95), (E, 0.85), (F, 0.99)]), _frame(2.0), cfg)
  assert lost(out) == (1, 0) and sorted(np.asarray(s.id).tolist()) == [1, 4, 5]
  assert int(s.next_id) == 6
  # A padding frame counts nothing.
  _, out = _update(s, _dets([(F, 0.99)]), _frame(2.5, valid=False), cfg)
  assert lost(out) == (0, 0)


def test_a_pool_with_room_evicts_nothing():
  """The scan on the moving objects with a pool larger than they need: no count, and the
  outputs equal those of a pool twice as large (the free slots are filled in the same order)."""
  scene = scene_of(5)
  _, out = camera_tracking.track_scene_jit(gt.detect, NOISY, scene, CFG)
  _, big = camera_tracking.track_scene_jit(gt.detect, NOISY, scene,
                                    CFG.replace(num_slots=2 * M))
  assert not np.asarray(out.lost.births).any() and not np.asarray(out.lost.evicted).any()
  for name in ('id', 'score', 'location'):
    a, b = np.asarray(getattr(out, name)), np.asarray(getattr(big, name))[:, :M]
    valid = np.asarray(out.valid)
    np.testing.assert_array_equal(a[valid], b[valid])
  assert not np.asarray(big.valid)[:, M:].any()


def _overflowing(noise, frame, pre_hm, pre_image, extra):
  """gt.detect, saying that 3 more detections did not fit its K slots."""
  return gt.detect(noise, frame, pre_hm, pre_image, extra), jnp.int32(3)


def test_a_detectors_overflow_is_counted_on_every_real_frame():
  padded = scene_of(5, num_frames=T, n_frames=T - 3)    # 3 padding frames at the end
  _, out = camera_tracking.track_scene_jit(_overflowing, NOISY, padded, CFG)
  np.testing.assert_array_equal(np.asarray(out.lost.detections), [3] * (T - 3) + [0] * 3)
  # The rest is the plain detector's camera_tracking.
  _, plain = camera_tracking.track_scene_jit(gt.detect, NOISY, padded, CFG)
  assert tree_equal(out.replace(lost=plain.lost), plain)
