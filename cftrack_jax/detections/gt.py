"""Perturbed ground truth as `types.Detections`: a detect_fn for the tracker without a network.

`detect(noise, frame, pre_hm, pre_image, extra)` has the detect_fn signature of
`camera_tracking.track_scene`, so the same scan, association and state code runs on ground truth
(`cftrack track --detections gt --noise k=v,...`). The true displacement of a box is its centre
where it was last seen (`GTInput.pre_boxes`: the previous frame, or up to `lookback` frames back
for an object that was hidden in between, matched by track_id) minus its centre now, so a frozen
coasting track is met exactly. An object never seen before gets the displacement NEW_SHIFT,
which points far outside every image: ground truth knows it is new, so it cannot take another
object's track (a network's displacement for a new object is arbitrary; with it, greedy
matching lets a new object near a parked row take a neighbour's track). Noise (`Noise` fields):

* center_px: std (full-res px) of the Gaussian added to the 2D centre (and the box with it) and,
  independently, to the displacement;
* depth_m: std of the depth noise (m); the 3D centre moves as the unprojection of the noisy
  centre and depth does, so that centre, depth and location stay consistent;
* velocity_mps: std of the velocity noise on the camera x and z axes (m/s);
* drop: the probability that a true box is missed;
* fp: the expected number of false boxes per frame (each of `num_fp_slots` slots fires with
  probability fp / num_fp_slots; the slots are sized from fp, `fp_slots`, so that none is
  ever short): a random position, the size and class of a random true box (a car's if there is
  none), depth 5..50 m, zero velocity and displacement;
* seed: the random stream; the key of a frame is fold_in(key(seed), extra.index) (threefry:
  the same draws whatever the scene batch, vmapped or not, unlike 'rbg').

True boxes score 0.9 + 0.1 u and false boxes 0.3 + 0.6 u (u uniform), so high-score detections
are mostly true; the slots are sorted by descending score as the decoder's are.

The ground truth replayed is what the devkit evaluates (`evaluated`): a box with no lidar and
no radar point (`Boxes.num_pts == 0`) is not fed, as filter_eval_boxes drops it from the devkit's
ground truth; the tracker coasts over such a gap and the devkit interpolates both sides alike.
"""

from __future__ import annotations

import math

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import split

NOISE_KEYS = ('center_px', 'depth_m', 'velocity_mps', 'drop', 'fp', 'seed')
NEW_SHIFT = -1e5   # full-res px: the displacement of an object with no earlier sighting
MIN_FP_SLOTS = 8   # false-box slots per frame at least (the draws of fp <= 4 depend on it)


def fp_slots(fp: float) -> int:
  """The false-box slots a frame needs for `fp` expected false boxes: MIN_FP_SLOTS, or 2 fp
  when that is more (each slot then fires with probability fp / slots <= 1/2)."""
  return max(MIN_FP_SLOTS, math.ceil(2.0 * fp))


@struct.dataclass
class Noise:
  """Perturbation of the ground truth (see the module docstring); scalars, traced."""
  center_px: jax.Array
  depth_m: jax.Array
  velocity_mps: jax.Array
  drop: jax.Array
  fp: jax.Array
  seed: jax.Array
  num_fp_slots: int = struct.field(pytree_node=False, default=MIN_FP_SLOTS)

  @classmethod
  def create(cls, num_fp_slots: int | None = None, **kw) -> 'Noise':
    """Noise from keyword values (missing keys are 0); unknown keys or values out of range
    raise ValueError. num_fp_slots: default `fp_slots(fp)`; fewer slots than fp is refused
    (they could not hold the false boxes asked for)."""
    _check_noise(kw)
    fp = float(kw.get('fp', 0.0))
    num_fp_slots = fp_slots(fp) if num_fp_slots is None else int(num_fp_slots)
    if fp > num_fp_slots:
      raise ValueError(f'noise fp={fp:g} false boxes per frame do not fit {num_fp_slots} '
                       'false-box slots')
    f = lambda k: jnp.float32(kw.get(k, 0.0))
    return cls(center_px=f('center_px'), depth_m=f('depth_m'),
               velocity_mps=f('velocity_mps'), drop=f('drop'), fp=f('fp'),
               seed=jnp.int32(int(kw.get('seed', 0))), num_fp_slots=num_fp_slots)

  @classmethod
  def parse(cls, text: str, num_fp_slots: int | None = None) -> 'Noise':
    """From the command line's 'k=v,k=v' (e.g. 'center_px=2,drop=0.1,seed=3')."""
    return cls.create(num_fp_slots=num_fp_slots, **cls.parse_values(text))

  @staticmethod
  def parse_values(text: str) -> dict[str, float]:
    """The command line's 'k=v,k=v' as {key: float value}, keys and values checked as `create`
    checks them (e.g. the association study keeps the values to vary them)."""
    kw = {}
    for item in filter(None, (s.strip() for s in text.split(','))):
      if '=' not in item:
        raise ValueError(f'--noise item {item!r} is not key=value')
      key, value = item.split('=', 1)
      try:
        kw[key.strip()] = float(value)
      except ValueError as e:
        raise ValueError(f'--noise {key.strip()}: {value!r} is not a number') from e
    _check_noise(kw)
    return kw


def _check_noise(kw) -> None:
  """ValueError unless kw holds known noise keys with values in range."""
  bad = sorted(set(kw) - set(NOISE_KEYS))
  if bad:
    raise ValueError(f'unknown noise key(s) {bad}; known: {list(NOISE_KEYS)}')
  for key, value in kw.items():
    if not math.isfinite(float(value)):
      raise ValueError(f'noise {key} must be a finite number, got {value}')
  seed = float(kw.get('seed', 0))
  if seed != int(seed) or not 0 <= seed < 2 ** 31:
    raise ValueError(f'noise seed must be an integer in [0, 2^31), got {kw["seed"]}')
  for key in ('center_px', 'depth_m', 'velocity_mps', 'fp'):
    if float(kw.get(key, 0.0)) < 0:
      raise ValueError(f'noise {key} must be >= 0, got {kw[key]}')
  if not 0.0 <= float(kw.get('drop', 0.0)) <= 1.0:
    raise ValueError(f"noise drop must be in [0, 1], got {kw['drop']}")


@struct.dataclass
class GTInput:
  """The per-frame `extra` of the gt detect_fn, O slots each.

  boxes: this frame's Boxes. pre_boxes: Boxes where the objects were last seen before this frame
  (any slot order; matched by track_id; see `last_seen`). index: [] i32 unique per
  (scene, camera, frame), keys the noise.
  """
  boxes: types.Boxes
  pre_boxes: types.Boxes
  index: jax.Array


def true_displacement(boxes: types.Boxes, pre_boxes: types.Boxes) -> jax.Array:
  """[O,2] last-seen centre minus current centre by track_id (NEW_SHIFT where never seen)."""
  same = ((boxes.track_id[:, None] == pre_boxes.track_id[None, :])
          & boxes.mask[:, None] & pre_boxes.mask[None, :] & (boxes.track_id[:, None] >= 0))
  found = jnp.any(same, axis=1)
  prev = pre_boxes.center[jnp.argmax(same, axis=1)]
  return jnp.where(found[:, None], prev - boxes.center, NEW_SHIFT)


def detect(noise: Noise, frame: types.Frame, pre_hm, pre_image, extra: GTInput) -> types.Detections:
  """Perturbed ground truth of one frame: Detections with K = O + noise.num_fp_slots slots."""
  return detect_labelled(noise, frame, pre_hm, pre_image, extra)[0]


def detect_labelled(noise: Noise, frame: types.Frame, pre_hm, pre_image, extra: GTInput
                    ) -> tuple[types.Detections, jax.Array, jax.Array]:
  """`detect`, the true identity and the true centre of each detection: (Detections [K],
  track_id [K] i32, true_location [K,3] camera frame).

  track_id is the box's `Boxes.track_id` (the scene's instance index) for a true box, missed
  ones included (valid False), and -1 for a false box or padding; true_location is the box's
  noise-free centre (0 where track_id is -1). The labels of the clip loss
  (cftrack_jax/tracking/soft.py).
  """
  del pre_hm, pre_image
  b = extra.boxes
  o, f = b.mask.shape[0], noise.num_fp_slots
  # One uniform draw for everything, normals by Box-Muller: on CPU each random op compiles its
  # own generator kernel, and the scene scan is compiled once per shape anyway.
  key = jax.random.fold_in(jax.random.key(noise.seed, impl='threefry2x32'), extra.index)
  uni = jax.random.uniform(key, (2 * o + 7 * f + 8 * o,), minval=1e-7, maxval=1.0)
  u1, u2 = uni[2 * o + 7 * f:].reshape(2, 4 * o)
  radius = jnp.sqrt(-2.0 * jnp.log(u1))
  nrm = jnp.concatenate([radius * jnp.cos(2 * jnp.pi * u2),
                         radius * jnp.sin(2 * jnp.pi * u2)]).reshape(8, o)
  u_keep, u_score = uni[:o], uni[o:2 * o]
  u_fp = uni[2 * o:2 * o + 7 * f].reshape(7, f)
  # True boxes.
  d_center = nrm[0:2].T * noise.center_px
  center = b.center + d_center
  tracking = true_displacement(b, extra.pre_boxes) + nrm[2:4].T * noise.center_px
  depth = b.depth + nrm[4] * noise.depth_m
  # The 3D centre moves with the noisy centre and depth; written as a difference so that zero
  # noise returns the true location exactly (centres of truncated boxes can be far outside
  # the image, where re-unprojecting in float32 would not).
  location = b.location + (geometry.unproject_2d_to_3d(center, depth, frame.calib)
                           - geometry.unproject_2d_to_3d(b.center, b.depth, frame.calib))
  velocity = b.velocity + jnp.stack(
      [nrm[5] * noise.velocity_mps, jnp.zeros(o), nrm[6] * noise.velocity_mps], -1)
  keep = b.mask & (u_keep >= noise.drop)
  true = types.Detections(
      score=0.9 + 0.1 * u_score, cls=b.cls, center=center,
      bbox=b.bbox + jnp.tile(d_center, (1, 2)), tracking=tracking, depth=depth, dim=b.dim,
      rot_y=b.rot_y, velocity=velocity, attribute=b.attribute, location=location, valid=keep)
  # False boxes: the class and size of a random true box, anywhere in the image.
  img_wh = 2.0 * frame.calib[:2, 2]
  n_true = jnp.sum(b.mask)
  has = n_true > 0
  pick = jnp.floor(u_fp[0] * n_true)                                  # which true box, [f]
  donor = jnp.argmax((jnp.cumsum(b.mask)[None, :] > pick[:, None]) & b.mask[None, :], axis=1)
  wh = jnp.where(has, b.bbox[donor, 2:] - b.bbox[donor, :2], 100.0)
  wh = jnp.maximum(wh, 8.0)
  fp_center = u_fp[1:3].T * img_wh
  fp_depth = 5.0 + 45.0 * u_fp[3]
  fires = u_fp[4] < noise.fp / f
  false = types.Detections(
      score=0.3 + 0.6 * u_fp[5],
      cls=jnp.where(has, b.cls[donor], 0).astype(jnp.int32), center=fp_center,
      bbox=jnp.concatenate([fp_center - wh / 2, fp_center + wh / 2], -1),
      tracking=jnp.zeros((f, 2)), depth=fp_depth,
      dim=jnp.where(has, b.dim[donor], jnp.asarray([1.5, 1.8, 4.5])),
      rot_y=jnp.zeros((f,)), velocity=jnp.zeros((f, 3)),
      attribute=jnp.where(has, b.attribute[donor], -1).astype(jnp.int32),
      location=geometry.unproject_2d_to_3d(fp_center, fp_depth, frame.calib), valid=fires)
  dets = jax.tree.map(lambda a, c: jnp.concatenate([a, c]).astype(a.dtype), true, false)
  track_id = jnp.concatenate([jnp.where(b.mask, b.track_id, -1).astype(jnp.int32),
                               jnp.full((f,), -1, jnp.int32)])
  truth = jnp.concatenate([jnp.where(b.mask[:, None], b.location, 0.0), jnp.zeros((f, 3))])
  order = jnp.argsort(jnp.where(dets.valid, -dets.score, jnp.inf), stable=True)
  return jax.tree.map(lambda x: x[order], dets), track_id[order], truth[order]


# ----------------------------------------------------------------------------- host side
def evaluated(boxes: types.Boxes) -> types.Boxes:
  """Boxes (NumPy, any leading axes) masked to those the devkit evaluates: num_pts != 0
  (num_pts None: all kept, nothing is known about the points)."""
  if boxes.num_pts is None:
    return boxes
  return boxes.replace(mask=np.asarray(boxes.mask) & (np.asarray(boxes.num_pts) != 0))


def blank_frame(calib, cam_to_ego, ego_to_global, timestamp: float, image_wh, input_hw,
                down_ratio: int = 4, valid: bool = True) -> types.Frame:
  """A types.Frame without pixels or radar (NumPy leaves) for tracking ground truth.

  The images are zeros at input size input_hw = (H, W) and the affine maps are CenterNet's
  centred, aspect-preserving ones from the full-res image_wh = (W, H): the pre_hm rendered by
  the tracker then lives at the network's input resolution, as it would with a network.
  """
  h, w = input_hw
  full_w, full_h = image_wh
  c = np.array([full_w / 2.0, full_h / 2.0], np.float32)
  s = float(max(full_w, full_h))
  return types.Frame(
      image=np.zeros((h, w, 3), np.uint8), pre_image=np.zeros((h, w, 3), np.uint8),
      calib=np.asarray(calib, np.float32),
      trans_input=geometry.get_affine_transform(c, s, (w, h)),
      trans_output=geometry.get_affine_transform(c, s, (w // down_ratio, h // down_ratio)),
      radar=np.zeros((1, types.NUM_RADAR_FEATURES), np.float32), radar_mask=np.zeros((1,), bool),
      pc_dep=np.zeros((h // down_ratio, w // down_ratio, 3), np.float32),
      cam_to_ego=np.asarray(cam_to_ego, np.float32),
      ego_to_global=np.asarray(ego_to_global, np.float32),
      timestamp=np.float32(timestamp), valid=np.bool_(valid))


def last_seen(boxes_seq, lookback: int = 3) -> list[types.Boxes]:
  """For each frame f, the Boxes (NumPy) of its objects as last seen in frames f-lookback..f-1.

  Slot i of the result is the latest earlier sighting of the object in slot i of frame f
  (mask False where there is none, e.g. on the first frame).
  """
  out = []
  for f, cur in enumerate(boxes_seq):
    prev = jax.tree.map(np.copy, cur)
    found = np.zeros_like(cur.mask)
    for g in range(f - 1, max(f - lookback, 0) - 1, -1):
      b = boxes_seq[g]
      where = {int(tid): j for j, tid in enumerate(b.track_id) if b.mask[j]}
      for i, tid in enumerate(cur.track_id):
        j = where.get(int(tid))
        if cur.mask[i] and not found[i] and j is not None:
          for name in ('bbox', 'center', 'location', 'depth', 'dim', 'rot_y', 'alpha', 'velocity'):
            getattr(prev, name)[i] = getattr(b, name)[j]
          found[i] = True
    out.append(prev.replace(mask=found))
  return out


def scene_last_seen(boxes_seqs, cam_to_global, calib, lookback: int = 3, sightings=None
                    ) -> list[list[types.Boxes]]:
  """last_seen for scene mode: where each camera's objects were at the previous sample, in
  that camera's previous image, wherever in the scene they were last seen.

  A perfect displacement head in camera c predicts the object's centre in c's previous image,
  also for an object that another camera saw then (it enters c's view). So slot i of frame f of
  camera c holds the object's latest sighting in frames f-lookback..f-1 by ANY camera, its
  global centre projected into camera c as it was at frame f-1 (`center`; far outside the
  image when behind the camera, where scene mode gates by ground distance anyway).

  Args:
    boxes_seqs: [C] lists of T Boxes (NumPy, camera frames) of one scene's cameras.
    cam_to_global: [C,T,4,4] each camera's pose; calib: [C,3,4] intrinsics.
    sightings: [C] lists of T Boxes where the objects are known to be (default boxes_seqs):
      e.g. every annotation in view, also those not fed to the tracker, so that the
      displacement of an object fed earlier but hidden at f-1 points to where it was then, as a
      perfect head's. An object never fed within the look-back keeps NEW_SHIFT.
  Returns: [C] lists of T Boxes, mask True where a sighting was found.
  """
  to_global = np.asarray(cam_to_global, np.float64)
  c_n, t = len(boxes_seqs), len(boxes_seqs[0])

  def where(seqs) -> list[dict[int, np.ndarray]]:
    """Per frame, {track_id: global centre} over every camera."""
    out = []
    for f in range(t):
      seen = {}
      for c in range(c_n):
        b = seqs[c][f]
        loc = geometry.transform_points(to_global[c, f], np.asarray(b.location, np.float64))
        seen.update({int(tid): loc[j] for j, tid in enumerate(b.track_id) if b.mask[j]})
      out.append(seen)
    return out

  fed = where(boxes_seqs)
  known = fed if sightings is None else where(sightings)
  out = []
  for c in range(c_n):
    rows = []
    for f, cur in enumerate(boxes_seqs[c]):
      prev = jax.tree.map(np.copy, cur)
      found = np.zeros_like(cur.mask)
      if f > 0 and cur.mask.any():   # (padding frames hold no box, and no pose)
        to_cam = np.linalg.inv(to_global[c, f - 1])
        window = range(f - 1, max(f - lookback, 0) - 1, -1)
        for i, tid in enumerate(cur.track_id):
          tid = int(tid)
          # Only an object fed in the window has a track to point to (else NEW_SHIFT: new).
          hit = next((fed[g][tid] for g in window if tid in fed[g]), None)
          if cur.mask[i] and hit is not None:
            hit = known[f - 1].get(tid, hit)        # where it was at f-1, if known
            p = geometry.transform_points(to_cam, hit[None])[0]
            prev.center[i] = (geometry.project_to_image(p[None], np.asarray(calib[c]))[0]
                              if p[2] > 0.5 else NEW_SHIFT)
            found[i] = True
      rows.append(prev.replace(mask=found))
    out.append(rows)
  return out


def scene_inputs(group, index_base: int, lookback: int = 3,
                 scene_mode: bool = False) -> list[GTInput]:
  """The gt detector's per-frame inputs [T,...] of each camera of one scene (its `evaluated`
  boxes); camera c's noise indices start at index_base + c * T.

  group: the scene's pipeline.SequenceData, one per camera (padded to T frames); lookback: how
  many frames back an object's last sighting is looked for (the tracker's max_age + 1: a track
  that coasts max_age frames is met again where it was last seen); scene_mode: the sighting by
  any camera of the scene (`scene_last_seen`), else by the same camera (`last_seen`).
  """
  t = group[0].frames.valid.shape[0]
  per_frame = lambda b: [jax.tree.map(lambda x, f=f: np.asarray(x[f]), b) for f in range(t)]
  boxes = [evaluated(seq.boxes) for seq in group]
  frames = [per_frame(b) for b in boxes]
  if scene_mode:
    poses = np.stack([np.asarray(s.frames.ego_to_global, np.float64)
                      @ np.asarray(s.frames.cam_to_ego, np.float64) for s in group])
    seen = scene_last_seen(frames, poses, np.stack([s.frames.calib[0] for s in group]), lookback,
                           sightings=[per_frame(s.boxes) for s in group])
  else:
    seen = [last_seen(f, lookback) for f in frames]
  return [GTInput(boxes=b, pre_boxes=split.stack(p),
                  index=np.arange(index_base + c * t, index_base + (c + 1) * t, dtype=np.int32))
          for c, (b, p) in enumerate(zip(boxes, seen))]


def split_extras(lookback: int = 3, scene_mode: bool = False) -> split.Extras:
  """The gt detector's inputs as split.track_split's extras: (scene groups, first) -> GTInput
  [S,C,T,...] (`scene_inputs`), scene s's noise indices starting at (first + s) * C * T, so that
  every (scene, camera, frame) of a split keys its own noise draws, whatever the batch.

  lookback, scene_mode: scene_inputs'; for a tracker of max_age in mode m, max_age + 1 and
  m == 'scene'.
  """
  def extras(groups, first: int):
    return split.stack([
        split.stack(scene_inputs(group, (first + g) * len(group) * group[0].frames.valid.shape[0],
                                 lookback, scene_mode))
        for g, group in enumerate(groups)])
  return extras


def gt_scene(records, input_hw, num_frames: int | None = None, id_base: int = 0,
             index_base: int = 0, down_ratio: int = 4, lookback: int = 3):
  """camera_tracking.Scene of one (scene, camera) sequence of ground truth, padded to num_frames.

  Args:
    records: the sequence's samples in time order, objects with the fields of
      data.nuscenes_reader.SampleRecord (boxes, calib, cam_to_ego, ego_to_global, timestamp in
      microseconds, image_size); only the `evaluated` boxes are fed.
    input_hw: (H, W) of the (blank) input images; num_frames: T >= len(records) (default: len).
    id_base: the camera's id block (camera_tracking.camera_id_base); index_base: added to the frame
      index to key the noise (make it unique per sequence).
  Returns: camera_tracking.Scene with NumPy leaves [T,...]; padding frames repeat the last frame
    with valid False.
  """
  n = len(records)
  t = n if num_frames is None else num_frames
  if n == 0 or t < n:
    raise ValueError(f'gt_scene: {n} records do not fit num_frames={num_frames}')
  t0 = records[0].timestamp
  boxes = [evaluated(r.boxes) for r in records]
  seen = last_seen(boxes, lookback)
  frames, extras = [], []
  for f in range(t):
    r = records[min(f, n - 1)]
    frames.append(blank_frame(r.calib, r.cam_to_ego, r.ego_to_global, (r.timestamp - t0) * 1e-6,
                              r.image_size, input_hw, down_ratio, valid=f < n))
    extras.append(GTInput(boxes=boxes[min(f, n - 1)], pre_boxes=seen[min(f, n - 1)],
                          index=np.int32(index_base + f)))
  return camera_tracking.Scene(frames=split.stack(frames), extra=split.stack(extras),
                               id_base=np.int32(id_base))
