"""Scene mode: one world-frame track state for all C cameras of a scene, one scan per scene.

`cfg.track.mode = 'scene'`. Where camera mode (camera_tracking.py) follows each (scene, camera)
sequence alone in that camera's image, scene mode keeps M track slots per scene in the nuScenes
global frame (`WorldTracks`) and runs every camera of a sample in one step:

1. pre_hm: each camera draws the tracks projected into it as it was at the previous sample
   (its previous pose, the tracks' last positions: the frame of its pre_image), so a track seen
   by one camera is already in the next camera's previous-detection heatmap.
2. detect_fn on all C frames (vmapped), detections lifted to the global frame with each
   camera's own pose (world.camera_to_world).
3. Cross-camera duplicates merged (world.merge_duplicates): one detection per object.
4. Association with CFTrack's cost, ego-motion compensated, for a detection seen in camera c
   (`scene_costs`): the pixel term compares its centre plus its displacement with the track's
   last world position projected into camera c as it was at the previous sample (the
   displacement head predicts image motion, ego motion included); the depth term compares its
   depth with the track's position predicted to now by its own velocity (`coast`), in camera
   c's frame now; the velocity term compares global velocities. A track that does not project into
   camera c's previous image is gated by its ground-plane distance instead (`GROUND_GATE_M`),
   the distance scaled to pixels at the detection's depth (f / z) so that both kinds of pair
   rank in the same units. The matchers are association.match's.
5. The lifecycle is camera mode's (camera_tracking.lifecycle); coasting tracks move with their world
   velocity in the ground plane (`coast`). A matched track takes its detection's world location
   and velocity, or with cfg.track.smooth_location / smooth_velocity = g > 0 keeps the share g
   of its prediction (`smoothed`: an exponential filter of each; 0 is CenterTrack's update).

Ids are unique per scene with no camera blocks (one counter). The outputs (`WorldOutput`) are
global boxes, one per object per sample, exported as they are (split.results_dicts).
"""

from __future__ import annotations

from flax import struct
import jax
import jax.numpy as jnp

from cftrack_jax.core import types
from cftrack_jax.tracking import association
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import world

GROUND_GATE_M = 2.0   # m: ground-plane gate of a track outside the detection's camera view
MIN_DEPTH = 1.0       # m: the depth floor of the ground gate's metres-to-pixels scale


@struct.dataclass
class WorldTracks:
  """The scene-mode tracker's memory: M slots in the global frame, C cameras.

  id: [M] i32 (-1 empty); cls, attribute: [M] i32; score: [M]; age, active: [M] i32 (as
  types.TrackState); location: [M,3] global box centre (m); velocity: [M,3] global (m/s);
  dim: [M,3] (h, w, l) m; yaw: [M] heading about global z (rad); next_id: [] i32;
  time: [] f32 s of the last update (-1: none yet); pre_image: [C,H,W,3] uint8 each camera's
  previous input image; pre_cam_to_global: [C,4,4] each camera's pose at the last update.
  """
  id: jax.Array
  cls: jax.Array
  score: jax.Array
  age: jax.Array
  active: jax.Array
  attribute: jax.Array
  location: jax.Array
  velocity: jax.Array
  dim: jax.Array
  yaw: jax.Array
  next_id: jax.Array
  time: jax.Array
  pre_image: jax.Array
  pre_cam_to_global: jax.Array


@struct.dataclass
class WorldOutput:
  """What scene mode reports for one sample, M slots (valid marks the reported ones).

  id: [M] i32 unique in the scene; score: [M]; cls, attribute: [M] i32; location: [M,3]
  global (m); dim: [M,3] (h, w, l); yaw: [M] global heading (rad); velocity: [M,3] global
  (m/s); age: [M] i32; valid: [M] bool; lost: camera_tracking.Lost, what the sample's buffers
  could not hold (all its cameras together).
  """
  id: jax.Array
  score: jax.Array
  cls: jax.Array
  attribute: jax.Array
  location: jax.Array
  dim: jax.Array
  yaw: jax.Array
  velocity: jax.Array
  age: jax.Array
  valid: jax.Array
  lost: camera_tracking.Lost


@struct.dataclass
class WorldDetections:
  """One sample's detections of all cameras, flattened [N = C*K], lifted to the global frame.

  dets: types.Detections [N] (camera-frame fields as decoded, valid after the merge);
  camera: [N] i32 the camera of each; location, velocity: [N,3] global; yaw: [N] global.
  """
  dets: types.Detections
  camera: jax.Array
  location: jax.Array
  velocity: jax.Array
  yaw: jax.Array


def init_world(num_slots: int, num_cameras: int, image_hw) -> WorldTracks:
  """An empty scene tracker: M slots, C cameras, pre_image zeros [C,H,W,3]."""
  m, c = num_slots, num_cameras
  f = lambda *s: jnp.zeros((m,) + s, jnp.float32)
  i = lambda v: jnp.full((m,), v, jnp.int32)
  return WorldTracks(
      id=i(-1), cls=i(-1), score=f(), age=i(0), active=i(0), attribute=i(-1), location=f(3),
      velocity=f(3), dim=f(3), yaw=f(), next_id=jnp.int32(1), time=jnp.float32(-1.0),
      pre_image=jnp.zeros((c,) + tuple(image_hw) + (3,), jnp.uint8),
      pre_cam_to_global=jnp.tile(jnp.eye(4, dtype=jnp.float32), (c, 1, 1)))


def coast(location, velocity, dt) -> jax.Array:
  """[M,3] global centres `location` [M,3] moved dt seconds by the ground-plane part of their
  global velocity [M,3] (global x, y). Objects move on the ground: a vertical velocity (in
  ground truth mostly the jitter of the annotated box heights, in a network's velocity head its
  error) sinks or lifts a box that coasts many samples off the road (2.2 and 3 m over 10 and
  11 samples for two parked cars of scene-0916); what it loses is the true climb of a car on a
  slope over the few samples a track coasts."""
  return location + velocity * jnp.asarray([1.0, 1.0, 0.0], location.dtype) * dt


def smoothed(taken, prior, matched, gain) -> jax.Array:
  """[M,...] each slot's new value: where `matched` [M], gain * prior + (1 - gain) * taken (the
  detection's value [M,...] blended with the track's prediction); elsewhere `taken` (a slot
  opened, coasting or empty: its own rule). gain [] in [0, 1): 0 takes the detection's."""
  return camera_tracking.take_where(matched, gain * prior + (1.0 - gain) * taken, taken)


def image_wh(calib) -> jax.Array:
  """[...,2] the full-res image size (W, H) implied by a centred principal point (nuScenes)."""
  return 2.0 * calib[..., :2, 2]


def camera_view(tracks: WorldTracks, location, cam_to_global, calib) -> types.TrackState:
  """The tracks at world positions `location` [M,3] as camera-mode slots of one camera.

  Centre, box, depth, location, rot_y and velocity in that camera's frame and image
  (world.world_to_camera, world.project_boxes); id is -1 for a track that is not visible
  (behind the camera or outside its image), so render_pre_hm and the image gates skip it.
  """
  loc, rot_y, vel = world.world_to_camera(location, tracks.yaw, tracks.velocity, cam_to_global)
  proj = world.project_boxes(loc, tracks.dim, rot_y, calib, image_wh(calib),
                             rotation=world.world_box_rotation(tracks.yaw, cam_to_global))
  return types.TrackState(
      id=jnp.where(proj.visible, tracks.id, -1), cls=tracks.cls, center=proj.center,
      bbox=proj.bbox, depth=proj.depth, velocity=vel, score=tracks.score, age=tracks.age,
      active=tracks.active, location=loc, dim=tracks.dim, rot_y=rot_y,
      attribute=tracks.attribute, next_id=tracks.next_id, pre_image=tracks.pre_image[0],
      time=tracks.time)


# camera_view of every camera: (tracks, location [M,3], cam_to_global [C,4,4], calib [C,3,4])
# -> types.TrackState with leaves [C,M,...].
camera_views = jax.vmap(camera_view, (None, None, 0, 0))


def lift(dets: types.Detections, to_global) -> WorldDetections:
  """Detections [C,K] of C cameras (camera frames; to_global [C,4,4] their poses) ->
  WorldDetections [C*K]."""
  c, k = dets.score.shape
  loc, yaw, vel = jax.vmap(world.camera_to_world)(dets.location, dets.rot_y, dets.velocity,
                                                  to_global)
  flat = lambda x: x.reshape((c * k,) + x.shape[2:])
  camera = jnp.repeat(jnp.arange(c, dtype=jnp.int32), k)
  return WorldDetections(dets=jax.tree.map(flat, dets), camera=camera, location=flat(loc),
                         velocity=flat(vel), yaw=flat(yaw))


def scene_costs(wd: WorldDetections, tracks: WorldTracks, before: types.TrackState, predicted,
                to_global, calib, cfg: camera_tracking.TrackConfig) -> association.Costs:
  """CFTrack's cost, ego-motion compensated, between N lifted detections and M world tracks.

  See the module docstring (step 4). before: camera_views of the tracks at the previous sample
  [C,M]; predicted: [M,3] the tracks moved to now by their velocity (coast); to_global
  [C,4,4], calib [C,3,4]: the cameras now. Returns Costs [N,M]. One definition of the cost
  (association.pair_costs) in two spaces: image pixels where the track projects into the
  detection's camera as it was at the previous sample, and the ground plane (metres scaled to
  pixels by f / z at the detection's depth) where it does not.
  """
  now = camera_views(tracks, predicted, to_global, calib)
  cam = wd.camera
  gather = lambda x: x[cam]                                                     # [C,M] -> [N,M]
  d = wd.dets
  det = association.detection_inputs(d.replace(velocity=wd.velocity))
  trk = association.track_inputs(before)                                          # [C,M]
  v = tracks.velocity
  trk = trk._replace(depth=now.depth, vx=jnp.broadcast_to(v[:, 0], trk.vx.shape),
                     vy=jnp.broadcast_to(v[:, 1], trk.vy.shape),
                     vz=jnp.broadcast_to(v[:, 2], trk.vz.shape),
                     valid=jnp.broadcast_to(tracks.id >= 0, trk.valid.shape))
  trk = jax.tree.map(gather, trk)
  det = jax.tree.map(lambda x: x[:, None], det)
  in_view = gather(before.id >= 0)                                               # [N,M]
  image = association.pair_costs(det, trk, cfg.alpha, cfg.beta, cfg.delta, gate=cfg.gate,
                                 radius=cfg.radius, max_cost=cfg.max_cost)
  # The ground plane: positions in metres scaled to the detection's pixels (f / z).
  focal = calib[cam, 0, 0]
  scale = (focal / jnp.maximum(d.depth, MIN_DEPTH))[:, None]                    # [N,1] px/m
  area = (scale * GROUND_GATE_M) ** 2
  ground = association.pair_costs(
      det._replace(x=scale * wd.location[:, None, 0], y=scale * wd.location[:, None, 1],
                   area=area),
      trk._replace(x=scale * predicted[None, :, 0], y=scale * predicted[None, :, 1],
                   area=area),
      cfg.alpha, cfg.beta, cfg.delta, gate='area', max_cost=cfg.max_cost)
  pick = lambda a, b: jnp.where(in_view, a, b)
  return association.Costs(cost=pick(image.cost, ground.cost),
                           allowed=pick(image.allowed, ground.allowed),
                           pixel=pick(image.pixel, ground.pixel))


def update(tracks: WorldTracks, wd: WorldDetections, frames: types.Frame, to_global,
           before: types.TrackState, cfg: camera_tracking.TrackConfig, merge_rule: str, dets_lost=0
           ) -> tuple[WorldTracks, WorldOutput]:
  """One scene-mode step after detection: merge, associate, lifecycle, report.

  frames: the sample's C frames, to_global [C,4,4] their poses; a sample whose first camera is
  padding (valid False) leaves the state unchanged and reports nothing. before: camera_views of
  the tracks at the previous sample (step's, for its pre_hm). merge_rule:
  world.merge_duplicates' rule (cfg.track.merge). Detections must be sorted by descending score
  within each camera; they are ranked by score across cameras here. dets_lost: [] the
  detections the cameras' K slots could not hold (camera_tracking.Lost.detections).
  """
  valid_sample = frames.valid[0]
  wd, _, predicted, costs, _ = associated(tracks, wd, frames, to_global, before, cfg,
                                          merge_rule)
  d = wd.dets
  r2c = association.match(costs, cfg.matcher)
  c2r = association.col_to_row(r2c, tracks.id.shape[0])
  slots = camera_tracking.lifecycle(tracks, d, r2c, c2r, cfg)
  def pick(det_value, old, gain):
    return camera_tracking.take_where(slots.take, smoothed(det_value[slots.src], old, slots.matched,
                                                    gain), old)
  new = after(tracks, slots, wd, frames, to_global,
              location=pick(wd.location, predicted, cfg.smooth_location),
              velocity=pick(wd.velocity, tracks.velocity, cfg.smooth_velocity))
  out = world_output(new, valid_sample, cfg,
                     camera_tracking.Lost.of(slots, dets_lost, valid_sample))
  return jax.tree.map(lambda a, b: jnp.where(valid_sample, a, b), new, tracks), out


def associated(tracks: WorldTracks, wd: WorldDetections, frames: types.Frame, to_global,
               before: types.TrackState, cfg: camera_tracking.TrackConfig, merge_rule: str,
               max_detections: int | None = None):
  """What a sample's association reads: (wd merged (`merged`), the order [N] that sorted it,
  predicted [M,3] the tracks moved to now by their velocity (`coast`, also where a coasting
  track goes), Costs [N,M] (`scene_costs`), beyond [] i32 the merged detections that
  max_detections could not hold)."""
  wd, order, beyond = merged(wd, to_global, cfg, merge_rule, max_detections)
  predicted = coast(tracks.location, tracks.velocity,
                    camera_tracking.elapsed(tracks, frames.timestamp[0]))
  costs = scene_costs(wd, tracks, before, predicted, to_global, frames.calib, cfg)
  return wd, order, predicted, costs, beyond


def after(tracks: WorldTracks, slots: camera_tracking.Slots, wd: WorldDetections,
          frames: types.Frame, to_global, location, velocity) -> WorldTracks:
  """The tracks after a sample's lifecycle `slots` (camera_tracking.lifecycle over the merged `wd`):
  each taking slot copies its detection's class, score, attribute, size and heading; location
  and velocity [M,3] are given (the hard step's picks, the soft tracker's expectations)."""
  d = wd.dets
  pick = lambda det_value, old: camera_tracking.take_where(slots.take, det_value[slots.src], old)
  return tracks.replace(
      id=slots.id, cls=pick(d.cls, tracks.cls), score=pick(d.score, tracks.score),
      age=slots.age, active=slots.active, attribute=pick(d.attribute, tracks.attribute),
      location=location, velocity=velocity, dim=pick(d.dim, tracks.dim),
      yaw=pick(wd.yaw, tracks.yaw), next_id=slots.next_id,
      time=jnp.asarray(frames.timestamp[0], jnp.float32), pre_image=frames.image,
      pre_cam_to_global=to_global)


def merged(wd: WorldDetections, to_global, cfg: camera_tracking.TrackConfig, merge_rule: str,
           max_detections: int | None = None
           ) -> tuple[WorldDetections, jax.Array, jax.Array]:
  """(wd with cross-camera duplicates and detections at or below track_thresh invalid, in
  descending score order, the order [N] i32 that sorted it, beyond [] i32 the valid merged
  detections cut by max_detections); max_detections: keep the first N only (None: all)."""
  d = wd.dets
  keep = world.merge_duplicates(
      wd.location, d.dim, wd.yaw, d.cls, d.score, wd.camera,
      d.valid & (d.score > cfg.track_thresh), rule=merge_rule, cam_to_global_mat=to_global)
  order = jnp.argsort(jnp.where(keep, -d.score, jnp.inf), stable=True)[:max_detections]
  beyond = (jnp.sum(keep) - jnp.sum(keep[order])).astype(jnp.int32)
  return (jax.tree.map(lambda x: x[order], wd.replace(dets=d.replace(valid=keep))), order,
          beyond)


def world_output(new: WorldTracks, sample_valid, cfg: camera_tracking.TrackConfig,
                 lost: camera_tracking.Lost | None = None) -> WorldOutput:
  """The WorldOutput of the tracks after a sample (camera_tracking.reported slots; none if not
  sample_valid); lost: the sample's camera_tracking.Lost (default none)."""
  return WorldOutput(id=new.id, score=new.score, cls=new.cls, attribute=new.attribute,
                     location=new.location, dim=new.dim, yaw=new.yaw, velocity=new.velocity,
                     age=new.age, valid=camera_tracking.reported(new, cfg) & sample_valid,
                     lost=camera_tracking.Lost.zeros() if lost is None else lost)


def step(detect_fn: camera_tracking.DetectFn, params, tracks: WorldTracks, frames: types.Frame,
         extra, cfg: camera_tracking.TrackConfig, merge_rule: str,
         return_detections: bool = False):
  """pre_hm per camera -> detect_fn on all C cameras -> lift -> update, for one sample.

  frames, extra: leaves [C,...]. Returns (tracks, WorldOutput), or (tracks, (WorldOutput,
  Detections [C,K])) with return_detections (the per-camera detections, padding masked).
  """
  before = camera_views(tracks, tracks.location, tracks.pre_cam_to_global, frames.calib)
  input_hw = frames.image.shape[1:3]
  pre_hm = jax.vmap(lambda v, t: camera_tracking.render_pre_hm(v, t, input_hw, cfg.pre_thresh))(
      before, frames.trans_input)
  pre_image = jnp.where(tracks.time < 0, frames.image, tracks.pre_image)
  dets, lost = camera_tracking.detected(
      jax.vmap(detect_fn, (None, 0, 0, 0, 0))(params, frames, pre_hm, pre_image, extra))
  dets = dets.replace(valid=dets.valid & frames.valid[:, None])
  lost = jnp.sum(jnp.where(frames.valid, lost, 0))
  to_global = world.cam_to_global(frames.cam_to_ego, frames.ego_to_global)      # [C,4,4]
  new, out = update(tracks, lift(dets, to_global), frames, to_global, before, cfg, merge_rule,
                    lost)
  return (new, (out, dets)) if return_detections else (new, out)


def track_scene(detect_fn: camera_tracking.DetectFn, params, scene: camera_tracking.Scene,
                cfg: camera_tracking.TrackConfig, merge_rule: str, return_detections: bool = False):
  """Tracks one scene (all C cameras) as ONE lax.scan over its samples.

  scene: camera_tracking.Scene with leaves [C,T,...] (split.scene_batch's layout; id_base unused).
  Returns (final WorldTracks, WorldOutput [T,M]) or (..., (WorldOutput [T,M], Detections
  [T,C,K])) with return_detections.
  """
  frames = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), scene.frames)      # [T,C,...]
  extra = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), scene.extra)
  c = frames.valid.shape[1]
  tracks0 = init_world(cfg.num_slots, c, frames.image.shape[2:4])

  def body(tracks, xs):
    return step(detect_fn, params, tracks, xs[0], xs[1], cfg, merge_rule, return_detections)

  return jax.lax.scan(body, tracks0, (frames, extra))


def track_scenes(detect_fn: camera_tracking.DetectFn, params, scenes: camera_tracking.Scene,
                 cfg: camera_tracking.TrackConfig, merge_rule: str,
                 return_detections: bool = False):
  """track_scene vmapped over scenes: Scene leaves [S,C,T,...] -> WorldOutput [S,T,M]
  (tracker.track_scenes, the one entry point of both modes, runs it jitted)."""
  one = lambda s: track_scene(detect_fn, params, s, cfg, merge_rule, return_detections)
  return jax.vmap(one)(scenes)

