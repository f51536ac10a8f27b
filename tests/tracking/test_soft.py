"""The soft tracker and the clip loss (cftrack_jax/tracking/soft.py).

* At a low temperature the soft tracker is the hard one (camera mode on perturbed ground truth
  with misses and false boxes; scene mode on a hand-off between two cameras with a miss).
* Gradients of the clip loss equal finite differences, for the five parameters and a
  detection input (the network's tracking head).
* The clip loss's targets on a hand-built frame: the most recent follower of an instance, the
  dustbin for false boxes and for gated pairs, the deaths of unclaimed tracks.
* The dustbin gate (cfg.track.max_cost) of every hard matcher; inf changes nothing.
(The study's fit on clips: tests/studies/test_clip_association.py.)
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from cftrack_jax.detections import file
from cftrack_jax.detections import gt
from cftrack_jax.tracking import association
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import scene as scene_tracking
from cftrack_jax.tracking import soft as soft_tracking
from cftrack_jax.tracking import world
from tests.helpers import camera_cases
from tests.helpers import scene_cases

NOISE = gt.Noise.create(center_px=1.0, depth_m=0.2, velocity_mps=0.1, drop=0.2, fp=1,
                                   seed=2, num_fp_slots=4)
STUDY_NOISE = gt.Noise.create(center_px=8.0, depth_m=1.5, velocity_mps=0.5, drop=0.1,
                                         fp=1, seed=2, num_fp_slots=4)


def _weights(alpha=1.0, beta=0.5, delta=1.0, u=2000.0, temperature=1e-2, smooth=(0.0, 0.0)):
  f = jnp.float32
  return soft_tracking.SoftWeights(alpha=f(alpha), beta=f(beta), delta=f(delta),
                                   unmatched_cost=f(u), temperature=f(temperature),
                                   smooth_location=f(smooth[0]), smooth_velocity=f(smooth[1]))


_track_clips = jax.jit(soft_tracking.track_clips,
                       static_argnames=('mode', 'merge_rule', 'num_iters', 'max_detections'))


@functools.lru_cache(maxsize=None)
def _camera_case(noisy: bool = False):
  """Perturbed ground truth of camera_cases' scene: (Scene, Detections [T,K], inst [T,K]);
  light noise, or the association study's (noisy)."""
  noise = STUDY_NOISE if noisy else NOISE
  scene = camera_cases.scene_of(3)
  label = lambda f, e: gt.detect_labelled(noise, f, None, None, e)
  dets, inst, _ = jax.vmap(label)(scene.frames, scene.extra)
  return scene, dets, inst


def test_low_temperature_is_the_hard_tracker_in_camera_mode():
  scene, dets, inst = _camera_case()
  sw = _weights()
  _, hard = camera_tracking.track_scene_jit(gt.detect, NOISE, scene, sw.hard(camera_cases.CFG))
  soft, _ = _track_clips(sw, scene.frames, dets, inst,
                         soft_tracking.clip_resets(camera_cases.T, 100), camera_cases.CFG)
  valid = np.asarray(hard.valid)
  assert valid.sum() > 2 * camera_cases.T and np.array_equal(valid, np.asarray(soft.valid))
  assert np.array_equal(np.asarray(hard.id), np.asarray(soft.id))
  for name in ('center', 'bbox', 'location', 'velocity'):
    np.testing.assert_allclose(np.asarray(getattr(soft, name))[valid],
                               np.asarray(getattr(hard, name))[valid], atol=1e-3)
  # The ids change as objects come and go: births, coasting and deaths all happened.
  assert len(set(np.asarray(hard.id)[valid].tolist())) > 5


def test_straight_through_carries_the_hard_tracks_at_any_temperature():
  scene, dets, inst = _camera_case(noisy=True)
  sw = _weights(alpha=0.01, beta=0.1, delta=1.0, u=20.0, temperature=1.0)
  sw = sw.replace(straight_through=True)
  _, hard = camera_tracking.track_scene_jit(gt.detect, STUDY_NOISE, scene,
                                     sw.hard(camera_cases.CFG))
  soft, _ = _track_clips(sw, scene.frames, dets, inst,
                         soft_tracking.clip_resets(camera_cases.T, 100), camera_cases.CFG)
  valid = np.asarray(hard.valid)
  assert np.array_equal(valid, np.asarray(soft.valid))
  assert np.array_equal(np.asarray(hard.id), np.asarray(soft.id))
  for name in ('center', 'bbox', 'location', 'velocity'):
    np.testing.assert_allclose(np.asarray(getattr(soft, name))[valid],
                               np.asarray(getattr(hard, name))[valid], atol=1e-3)
  # ... where the expectations themselves drift from them.
  blended, _ = _track_clips(sw.replace(straight_through=False), scene.frames, dets, inst,
                            soft_tracking.clip_resets(camera_cases.T, 100), camera_cases.CFG)
  assert np.abs(np.asarray(blended.center) - np.asarray(hard.center))[valid].max() > 1.0


def _two_camera_case():
  """An object driving from the front camera into the right one, missed at sample 3, beside a
  parked one: Scene [C=2,T], instances [C,T,K]."""
  t = 8
  bearing = np.deg2rad(np.linspace(0, -60, t))
  moving = np.stack([15 * np.cos(bearing), 15 * np.sin(bearing), np.full(t, 0.75)], -1)
  parked = np.tile([22.0, 4.0, 0.75], (t, 1))
  loc = np.stack([moving, parked], 1).astype(np.float32)                   # [T,N=2,3]
  vel = np.gradient(loc, 0.5, axis=0).astype(np.float32)
  scene = scene_cases.two_cameras(loc, t, velocity_g=vel)
  dets = scene.extra
  # Instances: the helper fills each camera's slots with its visible objects by score, which
  # falls with the object index; object 0 is missed at sample 3.
  to_global = np.asarray(world.cam_to_global(scene.frames.cam_to_ego, scene.frames.ego_to_global))
  det_g = np.einsum('ctij,ctkj->ctki', to_global[..., :3, :3],
                    np.asarray(dets.location)) + to_global[:, :, None, :3, 3]
  dist = np.linalg.norm(det_g[:, :, :, None] - loc[None, :, None], axis=-1)   # [C,T,K,N]
  inst = np.where(np.asarray(dets.valid), np.argmin(dist, -1), -1).astype(np.int32)
  valid = np.asarray(dets.valid) & ~((inst == 0) & (np.arange(t)[None, :, None] == 3))
  dets = dets.replace(valid=valid)
  return scene.replace(extra=dets), dets, np.where(valid, inst, -1).astype(np.int32)


def test_low_temperature_is_the_hard_tracker_in_scene_mode():
  scene, dets, inst = _two_camera_case()
  cfg = camera_tracking.TrackConfig.from_config({}, num_slots=8, max_age=2, new_thresh=0.3,
                                         track_thresh=0.1)
  sw = _weights(beta=0.1, delta=1.0, u=1e3, smooth=(0.4, 0.3))   # and the smoothing gains
  track = functools.partial(scene_tracking.track_scene, file.replay,
                            merge_rule='ray')
  _, hard = jax.jit(track)(None, scene, sw.hard(cfg))
  swap = lambda x: jnp.swapaxes(x, 0, 1)                                 # [C,T] -> [T,C]
  soft, terms = _track_clips(sw, jax.tree.map(swap, scene.frames), jax.tree.map(swap, dets),
                             swap(inst), soft_tracking.clip_resets(8, 100), cfg, mode='scene')
  valid = np.asarray(hard.valid)
  assert np.array_equal(valid, np.asarray(soft.valid))
  assert np.array_equal(np.asarray(hard.id), np.asarray(soft.id))
  assert set(np.asarray(hard.id)[valid].tolist()) == {1, 2}              # ids held throughout
  np.testing.assert_allclose(np.asarray(soft.location)[valid], np.asarray(hard.location)[valid],
                             atol=1e-3)
  # The miss: the moving object's track has no detection at sample 3, a death/miss term.
  assert int(np.asarray(terms.cols)[3]) == 1 and int(np.asarray(terms.cols)[:3].sum()) == 0
  assert float(soft_tracking.clip_loss(terms)) < 0.05


def _camera_loss(theta, dets):
  """The clip loss of _camera_case at (log alpha, log beta, log delta, u, log temperature)."""
  scene, _, inst = _camera_case(noisy=True)
  e = jnp.exp(theta)
  sw = soft_tracking.SoftWeights(alpha=e[0], beta=e[1], delta=e[2], unmatched_cost=theta[3],
                                 temperature=e[4])
  _, terms = soft_tracking.track_clips(sw, scene.frames, dets, inst,
                                       soft_tracking.clip_resets(camera_cases.T, 100),
                                       camera_cases.CFG)
  return soft_tracking.clip_loss(terms)


def test_gradients_equal_finite_differences():
  _, dets, _ = _camera_case(noisy=True)
  theta = jnp.asarray([np.log(0.01), np.log(0.1), 0.0, 8.0, 0.0], jnp.float32)
  loss = jax.jit(_camera_loss)
  grad = np.asarray(jax.jit(jax.grad(_camera_loss))(theta, dets))
  eps = 1e-3
  for i in range(5):
    e = np.eye(5, dtype=np.float32)[i] * eps
    fd = float(loss(theta + e, dets) - loss(theta - e, dets)) / (2 * eps)
    assert abs(grad[i]) > 1e-2, i                                        # every one matters
    np.testing.assert_allclose(grad[i], fd, rtol=3e-2, err_msg=f'parameter {i}')

  # A detection input: the displacement (the network's tracking head), scaled by 1 + s.
  scaled = lambda s: _camera_loss(theta, dets.replace(tracking=dets.tracking * (1 + s)))
  g = float(jax.jit(jax.grad(scaled))(0.0))
  fd = float(jax.jit(scaled)(eps) - jax.jit(scaled)(-eps)) / (2 * eps)
  assert abs(g) > 1e-2
  np.testing.assert_allclose(g, fd, rtol=3e-2)
  names = ('tracking', 'depth', 'velocity')
  of_heads = lambda v: _camera_loss(theta, dets.replace(**dict(zip(names, v))))
  heads = jax.jit(jax.grad(of_heads))(tuple(getattr(dets, n) for n in names))
  for name, g in zip(names, heads):
    assert np.isfinite(np.asarray(g)).all() and np.abs(np.asarray(g)).max() > 0, name


def _scene_losses(gains, reset):
  """[2] the clip loss of _two_camera_case without and with the state terms (weight 1), its
  detections 0.3 m off their truth in a fixed pattern, at smoothing gains [2], clips restarted
  where reset [T]."""
  scene, dets, inst = _two_camera_case()
  swap = lambda x: jnp.swapaxes(jnp.asarray(x), 0, 1)                    # [C,T] -> [T,C]
  truth = swap(dets.location)
  sign = np.where((np.arange(8)[:, None, None] + np.arange(8)[None, None, :]) % 2, 1.0, -1.0)
  off = jnp.asarray(sign[..., None] * np.asarray([0.3, 0.0, 0.2]), jnp.float32)   # [T,1,K,3]
  noisy = jax.tree.map(swap, dets)
  noisy = noisy.replace(location=noisy.location + off, velocity=noisy.velocity + off)
  cfg = camera_tracking.TrackConfig.from_config({}, num_slots=8, max_age=2, new_thresh=0.3,
                                         track_thresh=0.1)
  sw = _weights(alpha=0.01, beta=0.5, delta=1.0, u=10.0, temperature=1.0)
  sw = sw.replace(smooth_location=gains[0], smooth_velocity=gains[1])
  _, terms = soft_tracking.track_clips(sw, jax.tree.map(swap, scene.frames), noisy, swap(inst),
                                       reset, cfg, mode='scene', det_truth=truth)
  return jnp.stack([soft_tracking.clip_loss(terms), soft_tracking.clip_loss(terms, 1.0)])


def test_smoothing_gains_gradients_and_what_pairs_cannot_see():
  """The gains' gradients equal finite differences (assignment and state terms); on pairs
  (clips of 2) the assignment terms give them none, and the velocity gain none at all: a gain
  acts only on a track matched before, and on pairs that frame is the last one scored."""
  gains = jnp.asarray([0.3, 0.2], jnp.float32)
  jac, loss = jax.jit(jax.jacrev(_scene_losses)), jax.jit(_scene_losses)
  clips, pairs = soft_tracking.clip_resets(8, 100), soft_tracking.clip_resets(8, 2)
  g = np.asarray(jac(gains, clips))                                      # [loss, gain]
  eps = 1e-3
  for i in range(2):
    e = np.eye(2, dtype=np.float32)[i] * eps
    fd = np.asarray(loss(gains + e, clips) - loss(gains - e, clips)) / (2 * eps)
    assert np.all(np.abs(g[:, i]) > 1e-4), i
    np.testing.assert_allclose(g[:, i], fd, rtol=5e-2, atol=1e-5, err_msg=f'gain {i}')
  on_pairs = np.asarray(jac(gains, pairs))
  assert np.all(on_pairs[0] == 0.0)
  assert on_pairs[1, 0] != 0.0 and on_pairs[1, 1] == 0.0


def test_clip_terms_targets():
  """Four detections, four slots: det 0 follows instance 5, which slots 0 and 2 follow (slot 2
  most recently); det 1 is a false box; det 2's instance 7 has slot 1, through a gate; det 3 is
  not valid. Slot 3 follows instance 9, seen by no detection."""
  k = m = 4
  lp = jnp.log(jnp.full((k + 1, m + 1), 0.5)).at[0, 2].set(-0.1).at[1, m].set(-0.2)
  lp = lp.at[2, m].set(-0.3).at[k, 0].set(-0.4).at[k, 1].set(-0.5).at[k, 3].set(-0.6)
  allowed = jnp.ones((k, m), bool).at[2, 1].set(False)
  terms = soft_tracking.clip_terms(
      lp, allowed, det_valid=jnp.asarray([True, True, True, False]),
      det_inst=jnp.asarray([5, -1, 7, 9]), tracks_id=jnp.asarray([1, 2, 3, 4]),
      tracks_age=jnp.asarray([3, 1, 1, 1]), tracks_inst=jnp.asarray([5, 7, 5, 9]))
  # Rows: det 0 -> slot 2, det 1 -> dustbin, det 2 -> dustbin (gated); det 3 does not count.
  assert int(terms.rows) == 3
  np.testing.assert_allclose(float(terms.row_ll), -0.1 - 0.2 - 0.3, rtol=1e-6)
  # Columns: slots 0, 1 and 3 are claimed by no row: their dustbin entries.
  assert int(terms.cols) == 3
  np.testing.assert_allclose(float(terms.col_ll), -0.4 - 0.5 - 0.6, rtol=1e-6)


def test_max_cost_gates_every_hard_matcher():
  scene, dets, _ = _camera_case()
  at = lambda tree, t: jax.tree.map(lambda x: x[t], tree)
  state = camera_tracking.init_state(camera_cases.M, camera_cases.HW)
  update = jax.jit(camera_tracking.update)
  for t in range(4):
    state, _ = update(state, at(dets, t), at(scene.frames, t), camera_cases.CFG)
  d = at(dets, 4)
  costs = association.pairwise_costs(d, state, 1.0, 0.0, 0.0, max_cost=jnp.inf)
  free = association.pairwise_costs(d, state, 1.0, 0.0, 0.0)
  assert np.array_equal(np.asarray(costs.allowed), np.asarray(free.allowed))
  r2c = np.asarray(association.greedy_match(free))
  matched = r2c >= 0
  assert matched.sum() >= 3
  cost = np.asarray(free.cost)[np.arange(len(r2c))[matched], r2c[matched]]
  cap = float(np.median(cost))        # about half of today's matches cost more than this
  want = np.asarray(association.greedy_match(free._replace(
      allowed=free.allowed & (free.cost <= cap))))
  for name, got in (
      ('rounds', association.greedy_match(association.pairwise_costs(
          d, state, 1.0, 0.0, 0.0, max_cost=cap), 'rounds')),
      ('sequential', association.greedy_match(association.pairwise_costs(
          d, state, 1.0, 0.0, 0.0, max_cost=cap), 'sequential')),
      ('streamed', association.greedy_associate(d, state, 1.0, 0.0, 0.0, max_cost=cap)),
      ('streamed, traced cap', jax.jit(
          lambda c: association.greedy_associate(d, state, 1.0, 0.0, 0.0, max_cost=c))(cap))):
    np.testing.assert_array_equal(np.asarray(got), want, err_msg=name)
  got = np.asarray(association.hungarian_match(association.pairwise_costs(
      d, state, 1.0, 0.0, 0.0, max_cost=cap)))
  sel = got >= 0
  assert (np.asarray(free.cost)[np.arange(len(got))[sel], got[sel]] <= cap).all()
  assert 0 < (want >= 0).sum() < matched.sum()
