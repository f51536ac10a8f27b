"""The tracker: TrackState lifecycle and the per-scene `lax.scan` of detect -> associate -> update.

CenterTrack's tracker (docs/reference.md §7) with fixed shapes. A (scene, camera) sequence owns M
track slots (`types.TrackState`). Each frame:

1. `render_pre_hm` draws the previous-detection heatmap from the active tracks (peak 1, radius
   from the input-space box, docs/reference.md §7.1);
2. `detect_fn(params, frame, pre_hm, pre_image, extra) -> types.Detections` (the network +
   fusion + decode, or perturbed ground truth, `gt_detections.detect`), or (Detections, the
   number of detections its K slots could not hold) (`detected`);
3. `update`: detections with score <= track_thresh are ignored (CenterTrack's out_thresh), the
   rest are associated to the live tracks (`association.py`); a matched track takes the
   detection's values (age 1, active + 1); an unmatched detection with score > new_thresh opens
   a track with a fresh id, one with a lower score is dropped; an unmatched track coasts
   (age + 1, active 0) for at most `max_age` frames, either frozen (CenterTrack) or moved by its
   own velocity (`propagate`). When no slot is free a new track takes a coasting track's slot
   (`birth_order`), never a matched one's.

Nothing is lost without a count: each frame's output carries `Lost`, what its fixed-size
buffers could not hold (new tracks without a slot, coasting tracks evicted, detections beyond
K), which `cftrack track` sums per scene and reports with the config key to raise (CAPACITY).

Conventions that differ from the flags of CenterTrack's code:
* `max_age` counts the frames a track may stay unmatched: 0 = die at once (CenterTrack's
  default `--max_age -1`), n = coast n frames (CenterTrack's `--max_age n+1`).
* Propagation (cfg.track.propagate) moves a coasting track by its camera-frame velocity:
  location += v * dt, depth = location.z, the centre is re-projected with the frame's calib and
  the 2D box is shifted with it and scaled by old/new depth. The approximation: the camera is
  taken as static over dt (the ego motion between frames is not applied; radar velocities are
  ego-motion compensated, so v is the object's own motion expressed in camera axes).
* Ids are unique within a scene across cameras: camera c of a scene draws ids from its own block
  `c * ID_BLOCK + 1, c * ID_BLOCK + 2, ...` (`id_base = c * ID_BLOCK`). Disjoint blocks need no
  communication between the vmapped camera sequences, which a shared counter would.
* Reported per frame (`FrameOutput`): the tracks matched or opened this frame (age 1) with score
  > track_thresh; coasting tracks too if `report_lost` (CenterTrack returns them; with its
  default max_age there are none).

`track_scene` is one `lax.scan` over the (padded) frames of a scene; padded frames (frame.valid
False) leave the state untouched, detect nothing (`step` masks detect_fn's output) and report
nothing. `track_scenes` vmaps it over scenes and
cameras (tracker.track_scenes, the one entry point of both modes, runs it jitted);
`track_scene_loop` runs the same jitted `step` from Python, frame by frame.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.tracking import association
from cftrack_jax.tracking import defaults

ID_BLOCK = 1_000_000
DetectFn = Callable[..., types.Detections]


@struct.dataclass
class TrackConfig:
  """cfg.track as a pytree: the cost weights are traced (differentiable, no recompile when they
  change); everything that changes control flow or shapes is static. The fields have no
  defaults: `from_config` takes each missing key from defaults.py's
  `track_config()`, the one place of the tracker's defaults (and of what each key means)."""
  alpha: jax.Array
  beta: jax.Array
  delta: jax.Array
  max_cost: jax.Array
  smooth_location: jax.Array
  smooth_velocity: jax.Array
  num_slots: int = struct.field(pytree_node=False)
  gate: str = struct.field(pytree_node=False)
  radius: float = struct.field(pytree_node=False)
  matcher: str = struct.field(pytree_node=False)
  new_thresh: float = struct.field(pytree_node=False)
  track_thresh: float = struct.field(pytree_node=False)
  pre_thresh: float = struct.field(pytree_node=False)
  max_age: int = struct.field(pytree_node=False)
  propagate: bool = struct.field(pytree_node=False)
  report_lost: bool = struct.field(pytree_node=False)

  @classmethod
  def from_config(cls, t, **overrides) -> 'TrackConfig':
    """From cfg.track (an ml_collections.ConfigDict or a dict, possibly partial), with keyword
    overrides; a key that neither gives is `defaults.track_config()`'s. Keys that are
    not fields (cfg.track.learned_weights, read by cftrack_jax/evaluation/track.py) are ignored."""
    base = defaults.track_config()
    cast = {'jax.Array': jnp.float32, 'int': int, 'float': float, 'str': str, 'bool': bool}
    raw = {f.name: overrides.get(f.name, t.get(f.name, base[f.name]))
           for f in dataclasses.fields(cls)}
    for name in ('smooth_location', 'smooth_velocity'):
      if not 0.0 <= float(raw[name]) < 1.0:
        raise ValueError(f'cfg.track.{name} must be in [0, 1), got {float(raw[name])}')
    out = cls(**{f.name: cast[f.type](raw[f.name]) for f in dataclasses.fields(cls)})
    if out.gate not in association.GATES:
      raise ValueError(f'cfg.track.gate must be one of {association.GATES}, got {out.gate!r}')
    if out.matcher not in association.MATCHERS:
      raise ValueError(
          f'cfg.track.matcher must be one of {association.MATCHERS}, got {out.matcher!r}')
    if out.gate == 'radius' and out.radius <= 0:
      raise ValueError(f"cfg.track.radius must be > 0 with gate 'radius', got {out.radius}")
    if out.num_slots < 1 or out.max_age < 0:
      raise ValueError(f'cfg.track.num_slots must be >= 1 and max_age >= 0, got '
                       f'{out.num_slots} and {out.max_age}')
    return out


@struct.dataclass
class FrameOutput:
  """What the tracker reports for one frame, M slots (valid marks the reported ones).

  id: [M] i32; score: [M]; cls: [M] i32; location: [M,3] camera-frame box centre; dim: [M,3]
  (h, w, l); rot_y: [M]; velocity: [M,3] camera frame; attribute: [M] i32; center: [M,2] and
  bbox: [M,4] full-res px; age: [M] i32; valid: [M] bool; lost: Lost, what the frame's
  buffers could not hold.
  """
  id: jax.Array
  score: jax.Array
  cls: jax.Array
  location: jax.Array
  dim: jax.Array
  rot_y: jax.Array
  velocity: jax.Array
  attribute: jax.Array
  center: jax.Array
  bbox: jax.Array
  age: jax.Array
  valid: jax.Array
  lost: 'Lost'


@struct.dataclass
class Lost:
  """What one frame's fixed-size buffers could not hold, [] i32 each (camera mode: one camera's
  frame; scene mode: the sample's cameras together; 0 on padding frames). `cftrack track` sums
  them per scene into run.json and timing.json and warns, naming the key of CAPACITY.

  births: detections that would have opened a track and found no slot (each of the M slots
  held a track matched in this frame); evicted: coasting tracks ended before max_age to give
  their slot to a new track (`lifecycle`); detections: detections above track_thresh beyond
  the detector's K slots (a detect_fn's count, `detected`; in the soft scene tracker, the
  merged detections beyond its max_detections).
  """
  births: jax.Array
  evicted: jax.Array
  detections: jax.Array

  @classmethod
  def of(cls, slots: 'Slots', detections, valid) -> 'Lost':
    """The counts of a frame's lifecycle `slots` and the detector's `detections` count []; all
    0 unless `valid` [] (a padding frame)."""
    count = lambda x: jnp.where(valid, jnp.asarray(x, jnp.int32), 0)
    return cls(births=count(slots.births_lost), evicted=count(jnp.sum(slots.evicted)),
               detections=count(detections))

  @classmethod
  def zeros(cls, shape=()) -> 'Lost':
    z = jnp.zeros(shape, jnp.int32)
    return cls(births=z, evicted=z, detections=z)


# The config key that sizes each buffer of Lost (what a warning tells the user to raise).
CAPACITY = {'births': 'track.num_slots', 'evicted': 'track.num_slots',
            'detections': 'decode.K'}


def detected(result) -> tuple[types.Detections, jax.Array]:
  """(Detections, lost []) of a detect_fn's result: Detections, or (Detections, lost) from a
  detect_fn that counts the detections its K slots could not hold (inference.make_detect_fn)."""
  if isinstance(result, types.Detections):
    return result, jnp.zeros((), jnp.int32)
  dets, lost = result
  return dets, jnp.asarray(lost, jnp.int32)


@struct.dataclass
class Scene:
  """One padded (scene, camera) sequence for track_scene; T frames.

  frames: types.Frame with a leading [T] axis; extra: any pytree with a leading [T] axis handed
  to detect_fn frame by frame (ground-truth boxes for gt_detections, or None); id_base: [] i32.
  """
  frames: types.Frame
  extra: Any
  id_base: jax.Array


def init_state(num_slots: int, image_hw, id_base=0) -> types.TrackState:
  """An empty tracker: M = num_slots slots, pre_image zeros [H,W,3] (image_hw = input (H, W))."""
  m = num_slots
  f = lambda *s: jnp.zeros((m,) + s, jnp.float32)
  h, w = image_hw
  return types.TrackState(
      id=jnp.full((m,), -1, jnp.int32), cls=jnp.full((m,), -1, jnp.int32), center=f(2),
      bbox=f(4), depth=f(), velocity=f(3), score=f(), age=jnp.zeros((m,), jnp.int32),
      active=jnp.zeros((m,), jnp.int32), location=f(3), dim=f(3), rot_y=f(),
      attribute=jnp.full((m,), -1, jnp.int32),
      next_id=jnp.asarray(id_base, jnp.int32) + 1,
      pre_image=jnp.zeros((h, w, 3), jnp.uint8), time=jnp.float32(-1.0))


# ----------------------------------------------------------------------------- pre_hm
def render_pre_hm(state: types.TrackState, trans_input, input_hw,
                  pre_thresh: float) -> jax.Array:
  """CenterTrack's previous-detection heatmap at input resolution: [H,W,1] f32.

  Tracks with id >= 0, active > 0 and score >= pre_thresh; the full-res box is mapped by
  trans_input [2,3] and clipped to the input image; radius = int(gaussian_radius(ceil h,
  ceil w)) at the integer box centre, peak 1; drawn in windows (geometry.splat_gaussians).
  """
  h_in, w_in = input_hw
  m = state.id.shape[0]
  corners = state.bbox.reshape(m, 2, 2)
  box = geometry.affine_transform(corners, trans_input).reshape(m, 4)
  box = jnp.stack([jnp.clip(box[:, 0], 0, w_in - 1), jnp.clip(box[:, 1], 0, h_in - 1),
                   jnp.clip(box[:, 2], 0, w_in - 1), jnp.clip(box[:, 3], 0, h_in - 1)], -1)
  bh, bw = box[:, 3] - box[:, 1], box[:, 2] - box[:, 0]
  keep = (state.id >= 0) & (state.active > 0) & (state.score >= pre_thresh) & (bh > 0) & (bw > 0)
  radius = jnp.maximum(0.0, jnp.floor(geometry.gaussian_radius(jnp.ceil(bh), jnp.ceil(bw))))
  ct = jnp.floor(jnp.stack([(box[:, 0] + box[:, 2]) / 2, (box[:, 1] + box[:, 3]) / 2], -1))
  return geometry.splat_gaussians((h_in, w_in), ct, radius, jnp.ones_like(radius), keep)


# ----------------------------------------------------------------------------- update
def propagate(state: types.TrackState, calib, dt) -> types.TrackState:
  """Moves every slot by its velocity over dt (cfg.track.propagate: the camera assumed static;
  see the module docstring)."""
  loc = state.location + state.velocity * dt
  ok = loc[:, 2] > 0.5
  loc = jnp.where(ok[:, None], loc, state.location)
  center = geometry.project_to_image(loc[:, None, :], calib)[:, 0]
  scale = jnp.where(ok, state.location[:, 2] / jnp.maximum(loc[:, 2], 0.5), 1.0)
  half = 0.5 * (state.bbox[:, 2:] - state.bbox[:, :2]) * scale[:, None]
  mid = 0.5 * (state.bbox[:, 2:] + state.bbox[:, :2]) + (center - state.center)
  return state.replace(location=loc, depth=loc[:, 2], center=center,
                       bbox=jnp.concatenate([mid - half, mid + half], -1))


class Slots(NamedTuple):
  """What one frame does to each of the M track slots (`lifecycle`).

  matched: [M] bool the slot took detection c2r; coast: [M] bool it stays unmatched (age + 1);
  opened: [M] bool a new track opens in it; evicted: [M] bool the slot was coasting and a new
  track took it (opened too); take: matched | opened; src: [M] i32 the detection each taking slot
  copies (0 elsewhere); id, age, active: [M] i32 the slot's new values; next_id: [] i32;
  births_lost: [] i32 the new tracks that found no slot (every slot held a matched track).
  """
  matched: jax.Array
  coast: jax.Array
  opened: jax.Array
  evicted: jax.Array
  take: jax.Array
  src: jax.Array
  id: jax.Array
  age: jax.Array
  active: jax.Array
  next_id: jax.Array
  births_lost: jax.Array


def birth_order(free, coast, age, score) -> jax.Array:
  """[M] i32 each slot's rank in the order new tracks take slots: the free ones first (slot
  order, as CenterTrack fills its list), then the coasting ones, longest unseen first (largest
  age) and lowest score first among equals, then the matched ones (never taken)."""
  m = free.shape[0]
  group = jnp.where(free, 0, jnp.where(coast, 1, 2))
  order = jnp.lexsort((jnp.arange(m), score, -age, group))   # the last key sorts first
  return jnp.zeros((m,), jnp.int32).at[order].set(jnp.arange(m, dtype=jnp.int32))


def lifecycle(state, dets, r2c, c2r, cfg: TrackConfig) -> Slots:
  """CenterTrack's track lifecycle for one frame, with fixed shapes.

  state: any track state with id, age, active, score [M] and next_id []; dets: K detections
  (valid, score) in descending score order; r2c [K] / c2r [M]: the association (-1 = none). A
  matched track takes its detection (age 1, active + 1); an unmatched detection with score >
  new_thresh opens a track (in score order, ids next_id, next_id + 1, ...) in a free slot, or,
  when none is left, in the slot of a coasting track (`birth_order`: that track ends, counted
  in `evicted`); one that finds neither (every slot matched) is counted in `births_lost`. An
  unmatched track coasts while its age stays <= max_age + 1; the rest of the slots are emptied
  (id -1). While the pool has room this is exactly CenterTrack's.
  """
  m = state.id.shape[0]
  live = state.id >= 0
  matched = c2r >= 0
  coasting = live & ~matched & (state.age <= cfg.max_age)  # age after this frame <= max_age + 1
  # New tracks: unmatched confident detections take the slots in birth order, in score order.
  new_det = dets.valid & (r2c < 0) & (dets.score > cfg.new_thresh)
  slot_rank = birth_order(~(matched | coasting), coasting, state.age, state.score)  # [M]
  det_rank = jnp.cumsum(new_det) - 1                                            # [K]
  k = dets.score.shape[0]
  det_of_rank = jnp.full((m + 1,), -1, jnp.int32).at[
      jnp.where(new_det & (det_rank < m), det_rank, m)].set(jnp.arange(k, dtype=jnp.int32))
  slot_det = det_of_rank[slot_rank]                         # [M] the new detection per slot
  opened = ~matched & (slot_det >= 0)
  evicted = opened & coasting
  coast = coasting & ~opened
  src = jnp.where(matched, c2r, jnp.where(opened, slot_det, 0))
  take = matched | opened
  # A new track's id follows its detection's score rank (slot_rank is that rank where opened).
  new_id = jnp.where(matched | coast, state.id,
                     jnp.where(opened, state.next_id + slot_rank, -1)).astype(jnp.int32)
  births = jnp.sum(new_det).astype(jnp.int32)
  return Slots(
      matched=matched, coast=coast, opened=opened, evicted=evicted, take=take, src=src,
      id=new_id,
      age=jnp.where(take, 1, jnp.where(coast, state.age + 1, 0)).astype(jnp.int32),
      active=jnp.where(matched, state.active + 1, jnp.where(opened, 1, 0)).astype(jnp.int32),
      next_id=(state.next_id + jnp.sum(opened)).astype(jnp.int32),
      births_lost=births - jnp.sum(opened).astype(jnp.int32))


def elapsed(tracks, now) -> jax.Array:
  """[] seconds from the tracks' last update to `now` (0 before the first). tracks: any state
  with `time` (-1: never updated)."""
  return jnp.where(tracks.time < 0, 0.0, jnp.maximum(now - tracks.time, 0.0))


def take_where(take, new, old):
  """new where take [M] (broadcast over trailing axes), else old."""
  return jnp.where(take.reshape(take.shape + (1,) * (new.ndim - 1)), new, old)


def prepared(state: types.TrackState, dets: types.Detections, frame: types.Frame,
             cfg: TrackConfig) -> tuple[types.Detections, jax.Array, types.TrackState]:
  """What a frame's association and update read: (dets valid only above track_thresh
  (CenterTrack's out_thresh), dt [] seconds since the tracks' last update (`elapsed`), the
  tracks an unmatched slot keeps: moved to now by `propagate` with cfg.propagate, else as they
  are)."""
  dt = elapsed(state, frame.timestamp)
  dets = dets.replace(valid=dets.valid & (dets.score > cfg.track_thresh))
  return dets, dt, propagate(state, frame.calib, dt) if cfg.propagate else state


# The TrackState fields a taking slot copies from its detection (`after`).
TAKEN = ('cls', 'center', 'bbox', 'depth', 'velocity', 'score', 'location', 'dim', 'rot_y',
         'attribute')


def after(state: types.TrackState, slots: Slots, dets: types.Detections, frame: types.Frame,
          old: types.TrackState, **values) -> types.TrackState:
  """The tracks after a frame's lifecycle `slots`: each taking slot copies its detection's
  TAKEN fields, every other slot keeps `old`'s (`prepared`); `values` gives some of those fields
  [M,...] instead (the soft tracker's expectations). Ids, ages and the counter are the slots';
  pre_image and time the frame's."""
  from_det = jax.tree.map(lambda x: x[slots.src], dets)
  pick = lambda name: take_where(slots.take, getattr(from_det, name), getattr(old, name))
  return state.replace(
      id=slots.id, **{name: values[name] if name in values else pick(name) for name in TAKEN},
      age=slots.age, active=slots.active, next_id=slots.next_id,
      pre_image=frame.image, time=jnp.asarray(frame.timestamp, jnp.float32))


def update(state: types.TrackState, dets: types.Detections, frame: types.Frame,
           cfg: TrackConfig, dets_lost=0) -> tuple[types.TrackState, FrameOutput]:
  """One tracker step (CenterTrack's Tracker.step with fixed shapes).

  Args:
    state: M track slots. dets: K detections in descending score order. frame: the current
      frame (calib, image, timestamp, valid are read). cfg: TrackConfig. dets_lost: [] the
      detections the detector could not hold (Lost.detections).
  Returns: (new state, FrameOutput of this frame). A padded frame returns `state` unchanged.
  """
  dets, dt, old = prepared(state, dets, frame, cfg)
  r2c, c2r = association.associate(dets, state, cfg.alpha, cfg.beta, cfg.delta, gate=cfg.gate,
                                   radius=cfg.radius, matcher=cfg.matcher, dt=dt,
                                   max_cost=cfg.max_cost)
  slots = lifecycle(state, dets, r2c, c2r, cfg)
  new = after(state, slots, dets, frame, old)
  out = frame_output(new, frame.valid, cfg, Lost.of(slots, dets_lost, frame.valid))
  return jax.tree.map(lambda a, b: jnp.where(frame.valid, a, b), new, state), out


def reported(tracks, cfg: TrackConfig) -> jax.Array:
  """[M] bool the slots a frame reports: live, matched or opened now (age 1; coasting ones too
  with cfg.report_lost), score > track_thresh. tracks: any state with id, age, score."""
  return ((tracks.id >= 0) & ((tracks.age == 1) | cfg.report_lost)
          & (tracks.score > cfg.track_thresh))


def frame_output(new: types.TrackState, frame_valid, cfg: TrackConfig,
                 lost: Lost | None = None) -> FrameOutput:
  """The FrameOutput of the state after a frame (`reported` slots; none if not frame_valid);
  lost: the frame's Lost (default none)."""
  return FrameOutput(
      id=new.id, score=new.score, cls=new.cls, location=new.location, dim=new.dim,
      rot_y=new.rot_y, velocity=new.velocity, attribute=new.attribute, center=new.center,
      bbox=new.bbox, age=new.age, valid=reported(new, cfg) & frame_valid,
      lost=Lost.zeros() if lost is None else lost)


# ----------------------------------------------------------------------------- scenes
def step(detect_fn: DetectFn, params, state: types.TrackState, frame: types.Frame, extra,
         cfg: TrackConfig, return_detections: bool = False):
  """render pre_hm -> detect_fn -> associate + update, for one frame.

  Returns (state, FrameOutput), or (state, (FrameOutput, Detections)) with return_detections.
  """
  pre_hm = render_pre_hm(state, frame.trans_input, frame.image.shape[:2], cfg.pre_thresh)
  pre_image = jnp.where(state.time < 0, frame.image, state.pre_image)
  dets, dets_lost = detected(detect_fn(params, frame, pre_hm, pre_image, extra))
  if dets.score.ndim != 1:
    raise ValueError(f'detect_fn must return unbatched Detections [K], got score shape '
                     f'{dets.score.shape}')
  # A padding frame detects nothing, whatever detect_fn made of it (the network on a zero
  # image, false positives of perturbed ground truth, a file's boxes): masked here, once, so
  # that the recorded detections, the exports and the replays all see an empty frame.
  dets = dets.replace(valid=dets.valid & frame.valid)
  new, out = update(state, dets, frame, cfg, dets_lost)
  return (new, (out, dets)) if return_detections else (new, out)


def track_scene(detect_fn: DetectFn, params, scene: Scene, cfg: TrackConfig,
                return_detections: bool = False):
  """Tracks one (scene, camera) sequence as ONE lax.scan.

  Returns (final state, outputs [T,M]), or (final state, (outputs, Detections [T,K])) with
  return_detections (what the network saw each frame: export and the association ablation).
  """
  state0 = init_state(cfg.num_slots, scene.frames.image.shape[1:3], scene.id_base)

  def body(state, xs):
    frame, extra = xs
    return step(detect_fn, params, state, frame, extra, cfg, return_detections)

  return jax.lax.scan(body, state0, (scene.frames, scene.extra))


def track_scenes(detect_fn: DetectFn, params, scenes: Scene, cfg: TrackConfig,
                 return_detections: bool = False):
  """track_scene vmapped over scenes and cameras: Scene leaves [S,C,T,...] -> outputs [S,C,T,M]."""
  one = lambda s: track_scene(detect_fn, params, s, cfg, return_detections)
  return jax.vmap(jax.vmap(one))(scenes)


_STATIC = dict(static_argnums=0, static_argnames='return_detections')
track_scene_jit = jax.jit(track_scene, **_STATIC)
step_jit = jax.jit(step, **_STATIC)


def track_scene_loop(detect_fn: DetectFn, params, scene: Scene,
                     cfg: TrackConfig) -> tuple[types.TrackState, FrameOutput]:
  """The same as track_scene_jit, one jitted `step` per frame from Python (tests, benchmarks)."""
  state = init_state(cfg.num_slots, scene.frames.image.shape[1:3], scene.id_base)
  outs = []
  num_frames = scene.frames.valid.shape[0]
  for t in range(num_frames):
    frame, extra = jax.tree.map(lambda x, t=t: x[t], (scene.frames, scene.extra))
    state, out = step_jit(detect_fn, params, state, frame, extra, cfg)
    outs.append(out)
  return state, jax.tree.map(lambda *xs: jnp.stack(xs), *outs)


def camera_id_base(camera_index) -> np.ndarray:
  """The id block of camera `camera_index` within its scene (ids are id_base + 1, + 2, ...)."""
  return np.asarray(camera_index, np.int32) * ID_BLOCK


__all__ = ['ID_BLOCK', 'CAPACITY', 'TrackConfig', 'FrameOutput', 'Lost', 'detected', 'Scene',
           'init_state', 'render_pre_hm', 'propagate', 'Slots', 'birth_order', 'lifecycle',
           'elapsed', 'take_where', 'prepared', 'TAKEN', 'after', 'reported', 'frame_output',
           'update', 'step', 'track_scene', 'track_scenes', 'track_scene_loop', 'camera_id_base',
           'track_scene_jit', 'step_jit']
