"""The soft tracker and the clip loss: the scanned tracker, differentiable over whole clips.

The association loss (association_loss.py) scores one frame pair whose tracks are the previous
frame's ground truth. The tracker at test time associates against its own earlier decisions.
This module runs that tracker itself, made differentiable, over clips of T frames, and scores
every frame against the tracks the tracker really carries.

**The soft tracker step.** It uses the hard step's cost and gates (camera mode:
`association.pairwise_costs`; scene mode: `scene_tracking.scene_costs`, after the same
cross-camera merge). Each frame makes two decisions from these costs:

* *Bookkeeping, hard.* This is the hard tracker's `camera_tracking.lifecycle` on the hard matcher's
  result. The hard tracker here has the dustbin as a gate (`cfg.track.max_cost` = the soft
  dustbin cost u). It decides which slots live, coast, open or die, their ids and ages, and the
  ground-truth instance each slot follows. There is no gradient through it.
* *Values, soft.* The Sinkhorn plan P [K+1, M+1] (`association.sinkhorn_log_plan`) has both
  dustbins at cost u / 2 each, so a pair is worth matching exactly when its cost is below u, as
  in the gated hard matcher. A track's existence e_j enters as a prior: its cost minus
  temperature * log e_j. A slot that stays (matched or coasting) takes the expectation of the
  plan:

      x_j' = (1 - g) sum_i P[i,j] x_i + (1 - (1 - g) m_j) x_j^coast,    m_j = sum_i P[i,j],
      e_j' = m_j + (1 - m_j) e_j,

  with g the smoothing gain of scene mode's location and velocity (cfg.track.smooth_location
  / smooth_velocity: a matched track keeps the share g of its prediction; 0 in camera mode).
  A slot opened by detection i takes x_i, with existence P[i, dustbin] (the birth mass). The
  soft values are the ones the cost reads: camera mode's centre, box, depth, velocity and
  location; scene mode's world location and velocity. Class, score, size and heading follow the
  hard decision.

As the temperature goes to 0 the plan becomes the optimal gated assignment. Where that agrees
with the greedy matcher, the soft tracker's values, ids and outputs are the hard tracker's (at
cfg.track.max_cost = u; `tests/tracking/test_soft.py`). The scan is differentiable end to end
with respect to alpha, beta, delta, u, the temperature and the smoothing gains (`SoftWeights`),
and to every detection value the cost reads (the network's tracking, depth and velocity heads).

**Identity.** A slot's identity is the ground-truth instance of the detection it last took
(matched or opened with). This is the object it follows now, the one the devkit pairs it with,
so a switch counts once, when it happens.

**The clip loss** (`clip_terms`), at every frame, against the slots before the update:
* each valid detection's row of the plan against its target. The target is the live slot that
  follows the detection's instance, the most recently matched one if several do. It is the
  dustbin (a birth) when no live slot follows the instance or the gates forbid the pair. A
  false box (instance -1) always targets the dustbin.
* each live slot that no detection targets (its object was missed, left, or it follows a false
  box): its column against the tracks' dustbin, i.e. -log P[K, j], the death / miss term.

The loss is minus the mean log-probability over all of these terms of the clip. Fed by the
hard tracker's own bookkeeping, it sees coasting tracks, aged tracks, tracks opened on false
boxes, and every earlier mistake, which the pair loss cannot.

**The state terms** (scene mode, `state_terms`, `clip_loss(..., state_weight)`): what the
tracker reports is scored too, as DeepMOT's MOTP term scores it. Each live slot whose instance
has a true box in the frame adds the Huber loss of its ground-plane distance to that box's
noise-free centre. The assignment terms alone barely move the smoothing gains: a smoothed
track is matched about as surely, but it is reported nearer its object, and that is what the
devkit's 2 m matching of boxes to ground truth (and so its id switches) sees.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from flax import struct
import jax
import jax.numpy as jnp

from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.tracking import association
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import scene as scene_tracking
from cftrack_jax.tracking import tracker
from cftrack_jax.tracking import world

MIN_EXIST = 1e-6   # the existence floor inside log e (a slot opened with no birth mass)
# Camera mode's soft values (what the cost reads); the other TrackState fields follow the hard
# decision (camera_tracking.after).
CAMERA_SOFT = ('center', 'bbox', 'depth', 'velocity', 'location')


@struct.dataclass
class SoftWeights:
  """The soft tracker's differentiable parameters, []: alpha (px^-2), beta (m^-2), delta
  ((m/s)^-2), the dustbin cost u (cost units: a pair costlier than u is not worth matching;
  the hard tracker's cfg.track.max_cost), the temperature (cost units), and scene mode's
  smoothing gains in [0, 1) (cfg.track.smooth_location / smooth_velocity; camera mode has none
  and ignores them).

  straight_through (static): the slots carry the hard tracker's values forward and the plan's
  expectation's gradient backward (value = hard + soft - stop_gradient(soft)), so that every
  frame's cost sees exactly the tracks the hard tracker would hold; False carries the
  expectations themselves (module docstring)."""
  alpha: jax.Array
  beta: jax.Array
  delta: jax.Array
  unmatched_cost: jax.Array
  temperature: jax.Array
  smooth_location: jax.Array = 0.0
  smooth_velocity: jax.Array = 0.0
  straight_through: bool = struct.field(pytree_node=False, default=False)

  def hard(self, cfg: camera_tracking.TrackConfig) -> camera_tracking.TrackConfig:
    """cfg with these weights and the dustbin as its max_cost (the hard tracker they make)."""
    return cfg.replace(alpha=self.alpha, beta=self.beta, delta=self.delta,
                       max_cost=self.unmatched_cost, smooth_location=self.smooth_location,
                       smooth_velocity=self.smooth_velocity)


@struct.dataclass
class SoftState:
  """tracks: the hard tracker's state (types.TrackState in camera mode,
  scene_tracking.WorldTracks in scene mode) holding the soft values; exist: [M] each slot's
  existence mass in [0, 1]; inst: [M] i32 the ground-truth instance each slot follows (-1:
  none or a false box)."""
  tracks: Any
  exist: jax.Array
  inst: jax.Array


@struct.dataclass
class ClipTerms:
  """One frame's clip-loss terms (`clip_terms`): row_ll / col_ll: [] summed log-probabilities of
  the detections' and the unclaimed tracks' targets; rows / cols: [] how many. Scene mode with
  the true centres given (`state_terms`): state_err [] the summed ground-plane error (m,
  Huber) of the slots that follow an instance present in the frame, states [] how many (0
  otherwise)."""
  row_ll: jax.Array
  rows: jax.Array
  col_ll: jax.Array
  cols: jax.Array
  state_err: jax.Array = 0.0
  states: jax.Array = 0


def log_plan(costs: association.Costs, exist, sw: SoftWeights, num_iters: int) -> jax.Array:
  """[K+1, M+1] log Sinkhorn plan: the costs with the existence prior, each dustbin at u / 2."""
  cost = costs.cost - sw.temperature * jnp.log(jnp.maximum(exist, MIN_EXIST))[None, :]
  return association.sinkhorn_log_plan(costs._replace(cost=cost), sw.temperature,
                                       sw.unmatched_cost / 2, num_iters)


def clip_terms(lp, allowed, det_valid, det_inst, tracks_id, tracks_age, tracks_inst) -> ClipTerms:
  """The clip loss's terms of one frame (module docstring) against the slots before the update.

  lp: [K+1, M+1] log plan; allowed: [K,M] the gates; det_valid, det_inst: [K]; tracks_id,
  tracks_age, tracks_inst: [M].
  """
  k, m = allowed.shape
  live = tracks_id >= 0
  same = ((det_inst[:, None] == tracks_inst[None, :]) & live[None, :]
          & (det_inst[:, None] >= 0) & det_valid[:, None])
  pick = association.first_argmin(jnp.where(same, tracks_age[None, :], jnp.iinfo(jnp.int32).max),
                                   axis=1)
  has = same.any(1) & allowed[jnp.arange(k), pick]
  target = jnp.where(has, pick, m)
  row_ll = jnp.take_along_axis(lp[:k], target[:, None], axis=1)[:, 0]
  claimed = jnp.zeros((m + 1,), bool).at[jnp.where(det_valid & has, target, m)].set(True)[:m]
  unclaimed = live & ~claimed
  return ClipTerms(row_ll=jnp.sum(jnp.where(det_valid, row_ll, 0.0)), rows=jnp.sum(det_valid),
                   col_ll=jnp.sum(jnp.where(unclaimed, lp[k, :m], 0.0)), cols=jnp.sum(unclaimed))


def state_terms(location, live, inst, true_location, true_inst, huber_m: float = 1.0
                ) -> tuple[jax.Array, jax.Array]:
  """(summed error [], count []) of the slots' world locations against their instances' truth.

  location: [M,3] the slots after the update; live: [M] bool; inst: [M] i32 the instance each
  follows; true_location: [N,3] global noise-free centres of the frame's true boxes (missed ones
  included), true_inst: [N] i32 their instances (-1: none). A live slot whose instance has a
  true box in the frame scores the Huber loss (huber_m) of its ground-plane distance to it.
  """
  same = (inst[:, None] == true_inst[None, :]) & (true_inst >= 0)[None, :] & live[:, None]
  has = same.any(1)
  truth = true_location[jnp.argmax(same, axis=1)]
  d2 = jnp.sum(((location - truth) * jnp.asarray([1.0, 1.0, 0.0])) ** 2, -1)
  dist = jnp.sqrt(jnp.where(has, d2, 1.0) + 1e-12)
  huber = jnp.where(dist < huber_m, 0.5 * dist ** 2 / huber_m, dist - 0.5 * huber_m)
  return jnp.sum(jnp.where(has, huber, 0.0)), jnp.sum(has)


class _Plan(NamedTuple):
  """The plan's parts the values read: p [K,M] = P[i,j] of the real pairs, mass [M] = m_j (each
  slot's matched mass, clipped to [0, 1]), born [K] = P[i, dustbin]."""
  p: jax.Array
  mass: jax.Array
  born: jax.Array


def _plan(lp) -> _Plan:
  """_Plan of the log plan lp [K+1, M+1]."""
  k, m = lp.shape[0] - 1, lp.shape[1] - 1
  p = jnp.exp(lp[:k, :m])
  return _Plan(p=p, mass=jnp.clip(jnp.sum(p, 0), 0.0, 1.0), born=jnp.exp(lp[:k, m]))


def _blend(plan: _Plan, slots: camera_tracking.Slots, det_value, old_value, straight_through: bool,
           gain=0.0):
  """Each slot's soft value: the plan's expectation where it stays, detection src's where it
  opens, old_value elsewhere (straight_through: SoftWeights'). det_value [K,...], old_value
  [M,...]. gain []: a matched slot keeps this share of old_value (its prediction; the hard
  tracker's scene_tracking.smoothed), so the matched mass m_j brings (1 - gain) of the
  detections' expectation and the rest stays old_value's."""
  stays, opened, src = slots.matched | slots.coast, slots.opened, slots.src
  k, m = plan.p.shape
  shape = (m,) + (1,) * (old_value.ndim - 1)
  avg = ((1.0 - gain) * (plan.p.T @ det_value.reshape(k, -1)).reshape(old_value.shape)
         + (1.0 - (1.0 - gain) * plan.mass).reshape(shape) * old_value)
  soft = camera_tracking.take_where(opened, det_value[src],
                                    camera_tracking.take_where(stays, avg, old_value))
  if not straight_through:
    return soft
  taken = scene_tracking.smoothed(det_value[src], old_value, slots.matched, gain)
  hard = camera_tracking.take_where(slots.take, taken, old_value)
  return hard + (soft - jax.lax.stop_gradient(soft))


def _existence(plan: _Plan, exist, slots: camera_tracking.Slots):
  """[M] the existence after the frame (module docstring)."""
  stays = slots.matched | slots.coast
  return jnp.where(slots.opened, plan.born[slots.src],
                   jnp.where(stays, plan.mass + (1.0 - plan.mass) * exist, 0.0))


def _bookkeeping(st: SoftState, costs, dets, det_inst, cfg, lp):
  """The hard matcher and lifecycle on the same costs, the slots' instances, the loss terms.

  costs: without the dustbin gate, which only the hard matcher applies (in the plan the dustbin
  is soft: a hard gate there would make the loss jump where a pair's cost crosses u).
  """
  hard = costs._replace(allowed=costs.allowed & (costs.cost <= cfg.max_cost))
  r2c = association.match(jax.lax.stop_gradient(hard), cfg.matcher)
  c2r = association.col_to_row(r2c, st.inst.shape[0])
  slots = camera_tracking.lifecycle(st.tracks, dets, r2c, c2r, cfg)
  terms = clip_terms(lp, costs.allowed, dets.valid, det_inst, st.tracks.id, st.tracks.age,
                     st.inst)
  inst = jnp.where(slots.take, det_inst[slots.src],
                   jnp.where(slots.matched | slots.coast, st.inst, -1))
  return slots, inst, terms


# ----------------------------------------------------------------------------- camera mode
def camera_update(sw: SoftWeights, st: SoftState, dets: types.Detections, det_inst,
                  frame: types.Frame, cfg: camera_tracking.TrackConfig, num_iters: int):
  """One soft step of a (scene, camera) sequence: (SoftState, (FrameOutput, ClipTerms)).

  dets: K detections in descending score order, det_inst [K] i32 their instances (-1: false).
  The hard counterpart is camera_tracking.update at sw.hard(cfg), whose pieces it shares
  (`prepared`, `lifecycle`, `after`): the soft values are CAMERA_SOFT's.
  """
  cfg = sw.hard(cfg)
  state = st.tracks
  dets = _zero_padding(dets, jnp.broadcast_to(frame.valid, dets.valid.shape))
  dets, dt, old = camera_tracking.prepared(state, dets, frame, cfg)
  costs = association.pairwise_costs(dets, state, cfg.alpha, cfg.beta, cfg.delta, gate=cfg.gate,
                                     radius=cfg.radius, dt=dt)
  lp = log_plan(costs, st.exist, sw, num_iters)
  slots, inst, terms = _bookkeeping(st, costs, dets, det_inst, cfg, lp)
  plan = _plan(lp)
  soft = lambda name: _blend(plan, slots, getattr(dets, name), getattr(old, name),
                             sw.straight_through)
  new = camera_tracking.after(state, slots, dets, frame, old,
                              **{name: soft(name) for name in CAMERA_SOFT})
  new = SoftState(tracks=new, exist=_existence(plan, st.exist, slots), inst=inst)
  new = jax.tree.map(lambda a, b: jnp.where(frame.valid, a, b), new, st)
  terms = jax.tree.map(lambda x: jnp.where(frame.valid, x, jnp.zeros_like(x)), terms)
  lost = camera_tracking.Lost.of(slots, 0, frame.valid)
  return new, (camera_tracking.frame_output(new.tracks, frame.valid, cfg, lost), terms)


# ----------------------------------------------------------------------------- scene mode
def _zero_padding(dets: types.Detections, ok) -> types.Detections:
  """dets with every field 0 where ok (broadcast against the leading axes) is False."""
  return jax.tree.map(lambda x: jnp.where(ok.reshape(ok.shape + (1,) * (x.ndim - ok.ndim)), x,
                                          jnp.zeros_like(x)), dets)


def _finite_padding(frames: types.Frame) -> types.Frame:
  """frames [C] with an identity pose and a unit camera where a frame is padding: a padding
  frame's matrices and detections may be NaN, which the forward pass masks out but gradients
  do not (0 * NaN). The detections of a padding frame are zeroed likewise (scene_update)."""
  ok = frames.valid[:, None, None]
  unit = jnp.asarray([[1.0, 0, 1, 0], [0, 1, 1, 0], [0, 0, 1, 0]], frames.calib.dtype)
  eye = jnp.eye(4, dtype=frames.cam_to_ego.dtype)
  return frames.replace(cam_to_ego=jnp.where(ok, frames.cam_to_ego, eye),
                        ego_to_global=jnp.where(ok, frames.ego_to_global, eye),
                        calib=jnp.where(ok, frames.calib, unit))


def _views_before(tracks, calib) -> types.TrackState:
  """scene_tracking.camera_views of the tracks as each camera was at the previous sample, with
  gradients only through the centres, projected from points kept in front of the camera.

  The hard views' boxes and visibility only gate; a track behind a camera or near its plane
  projects to ~1e6 px with derivatives that overflow float32, and zero times inf is NaN in the
  backward pass even where the gates mask the pair out.
  """
  views = scene_tracking.camera_views(jax.lax.stop_gradient(tracks),
                                      jax.lax.stop_gradient(tracks.location),
                                      tracks.pre_cam_to_global, calib)
  zeros = jnp.zeros_like(tracks.yaw)
  loc = jax.vmap(lambda c2g: world.world_to_camera(tracks.location, zeros, tracks.velocity,
                                                   c2g)[0])(tracks.pre_cam_to_global)
  ahead = loc[..., 2:3] > 1.0
  safe = jnp.where(ahead, loc, jnp.asarray([0.0, 0.0, 1.0]))
  center = geometry.project_to_image(safe[..., None, :], calib[:, None])[..., 0, :]
  return views.replace(center=jnp.where(ahead, center, jax.lax.stop_gradient(views.center)))


def scene_update(sw: SoftWeights, st: SoftState, dets: types.Detections, det_inst,
                 frames: types.Frame, cfg: camera_tracking.TrackConfig, merge_rule: str,
                 num_iters: int, max_detections: int | None = None, det_truth=None):
  """One soft step of a scene (all C cameras): (SoftState, (WorldOutput, ClipTerms)).

  dets: Detections [C,K] of the sample's cameras, det_inst [C,K]; max_detections: keep the
  best-scoring N of the C*K merged detections (the plan is [N+1, M+1]); None keeps all.
  det_truth: None, or [C,K,3] the noise-free camera-frame centres of det_inst's boxes (missed
  ones included; gt_detections.detect_labelled's third output), for the state terms. The hard
  counterpart is scene_tracking.step at sw.hard(cfg).
  """
  cfg = sw.hard(cfg)
  tracks = st.tracks
  frames = _finite_padding(frames)
  before = _views_before(tracks, frames.calib)
  dets = _zero_padding(dets, frames.valid[:, None])
  to_global = world.cam_to_global(frames.cam_to_ego, frames.ego_to_global)
  wd, order, predicted, costs, beyond = scene_tracking.associated(
      tracks, scene_tracking.lift(dets, to_global), frames, to_global, before, cfg, merge_rule,
      max_detections)
  det_inst_all, det_inst = det_inst, det_inst.reshape(-1)[order]
  d = wd.dets
  lp = log_plan(costs, st.exist, sw, num_iters)
  slots, inst, terms = _bookkeeping(st, costs, d, det_inst, cfg, lp)
  plan = _plan(lp)
  soft = lambda det_value, old, gain: _blend(plan, slots, det_value, old, sw.straight_through,
                                             gain)
  new = scene_tracking.after(tracks, slots, wd, frames, to_global,
                             location=soft(wd.location, predicted, cfg.smooth_location),
                             velocity=soft(wd.velocity, tracks.velocity, cfg.smooth_velocity))
  valid = frames.valid[0]
  out = scene_tracking.world_output(new, valid, cfg, camera_tracking.Lost.of(slots, beyond, valid))
  if det_truth is not None:
    truth = geometry.transform_points(to_global, det_truth)                      # [C,K,3]
    flat_inst = jnp.where(frames.valid[:, None], det_inst_all, -1).reshape(-1)
    err, n = state_terms(new.location, new.id >= 0, inst, truth.reshape(-1, 3), flat_inst)
    terms = terms.replace(state_err=err, states=n)
  new = SoftState(tracks=new, exist=_existence(plan, st.exist, slots), inst=inst)
  new = jax.tree.map(lambda a, b: jnp.where(valid, a, b), new, st)
  terms = jax.tree.map(lambda x: jnp.where(valid, x, jnp.zeros_like(x)), terms)
  return new, (out, terms)


# ----------------------------------------------------------------------------- clips
def init_soft(mode: str, num_slots: int, frames: types.Frame) -> SoftState:
  """An empty soft tracker for one sequence; frames: its first frame (camera mode) or the C
  frames of its first sample (scene mode), for the image shapes."""
  if mode == 'camera':
    tracks = camera_tracking.init_state(num_slots, frames.image.shape[:2])
  else:
    tracks = scene_tracking.init_world(num_slots, frames.image.shape[0], frames.image.shape[1:3])
  return SoftState(tracks=tracks, exist=jnp.zeros((num_slots,)),
                   inst=jnp.full((num_slots,), -1, jnp.int32))


def track_clips(sw: SoftWeights, frames: types.Frame, dets: types.Detections, det_inst, reset,
                cfg: camera_tracking.TrackConfig, mode: str = 'camera',
                merge_rule: str = tracker.MERGE, num_iters: int = 20,
                max_detections: int | None = None, det_truth=None):
  """The soft tracker over one sequence as ONE lax.scan, restarted where `reset` [T] is True.

  Camera mode: frames [T,...], dets [T,K], det_inst [T,K]; scene mode: frames, dets and
  det_inst with leaves [T,C,...]. A clip of L frames is a run of the scan between resets
  (reset[t] = t % L == 0): every clip starts from an empty tracker. det_truth: None, or in
  scene mode [T,C,K,3] the true centres for the state terms (scene_update). Returns (outputs
  [T,M]: FrameOutput or WorldOutput, ClipTerms [T]).
  """
  if mode not in tracker.MODES:
    raise ValueError(f'soft tracker mode must be one of {tracker.MODES}, got {mode!r}')
  if det_truth is not None and mode != 'scene':
    raise ValueError('the state terms (det_truth) are scene mode\'s')
  init = init_soft(mode, cfg.num_slots, jax.tree.map(lambda x: x[0], frames))

  def body(st, xs):
    frame, d, inst, r, truth = xs
    st = jax.tree.map(lambda a, b: jnp.where(r, a, b), init, st)
    if mode == 'camera':
      return camera_update(sw, st, d, inst, frame, cfg, num_iters)
    return scene_update(sw, st, d, inst, frame, cfg, merge_rule, num_iters, max_detections,
                        truth)

  _, (out, terms) = jax.lax.scan(body, init, (frames, dets, det_inst, reset, det_truth))
  return out, terms


def clip_loss(terms: ClipTerms, state_weight: float = 0.0) -> jax.Array:
  """[] minus the mean log-probability of every row and column term in `terms` (any shape),
  plus state_weight times the mean state error (m, scene mode with det_truth)."""
  n = jnp.sum(terms.rows) + jnp.sum(terms.cols)
  ce = -(jnp.sum(terms.row_ll) + jnp.sum(terms.col_ll)) / jnp.maximum(n, 1)
  if not state_weight:
    return ce
  return ce + state_weight * jnp.sum(terms.state_err) / jnp.maximum(jnp.sum(terms.states), 1)


def clip_resets(num_frames: int, clip_frames: int) -> jax.Array:
  """[T] bool: True at the first frame of every clip of clip_frames frames."""
  return jnp.arange(num_frames) % clip_frames == 0


__all__ = ['CAMERA_SOFT', 'SoftWeights', 'SoftState', 'ClipTerms', 'log_plan', 'clip_terms',
           'state_terms', 'camera_update', 'scene_update', 'init_soft', 'track_clips',
           'clip_loss',
           'clip_resets']
