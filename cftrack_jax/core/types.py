"""The fixed-size pytrees that flow through cftrack-jax.

Every array has a fixed shape; lists of objects are padded and carry a mask. Leading batch
dimensions (batch, frames, scenes, cameras) are added by stacking or by `vmap` and are not
written below. Conventions (see docs/design.md §4):

* Image axes are NHWC; pixel coordinates are (x, y) = (column, row).
* "full-res" pixels are the original camera image (nuScenes: 1600x900). The network input is the
  image warped by `trans_input` (full-res -> input, 2x3); its outputs live on the map given by
  `trans_output` (full-res -> output = input / down_ratio).
* The camera frame is x right, y down, z forward (metres). `location` is the 3D box *centre*
  (not CenterNet's bottom centre); `dim` is (h, w, l); `rot_y` is the yaw about the camera y axis
  with rot_y = 0 for a box whose length axis is the camera x axis, and
  `alpha = rot_y - atan2(u - cx, fx)` the observation angle.
* Classes are 0..9 in `DETECTION_CLASSES` order; attributes 0..7 in `ATTRIBUTES` order, -1 = none.
* Radar point features (`RADAR_FEATURES`): camera-frame x, y, z, the ego-motion-compensated radial
  velocity rotated into the camera frame (vx, vz), radar cross-section, and the full-res pixel
  (u, v) of the projection.
"""

from __future__ import annotations

from flax import struct
import jax
import jax.numpy as jnp

DETECTION_CLASSES = (
    'car', 'truck', 'bus', 'trailer', 'construction_vehicle', 'pedestrian', 'motorcycle',
    'bicycle', 'traffic_cone', 'barrier')
TRACKING_CLASSES = ('car', 'truck', 'bus', 'trailer', 'pedestrian', 'motorcycle', 'bicycle')
ATTRIBUTES = (
    'cycle.with_rider', 'cycle.without_rider', 'pedestrian.moving', 'pedestrian.standing',
    'pedestrian.sitting_lying_down', 'vehicle.moving', 'vehicle.parked', 'vehicle.stopped')
# Range [lo, hi) of the attributes that belong to each class (CenterFusion's nuscenes_att_range).
ATTRIBUTE_RANGE = {
    'car': (5, 8), 'truck': (5, 8), 'bus': (5, 8), 'trailer': (5, 8),
    'construction_vehicle': (5, 8), 'pedestrian': (2, 5), 'motorcycle': (0, 2),
    'bicycle': (0, 2), 'traffic_cone': (0, 0), 'barrier': (0, 0)}
RADAR_FEATURES = ('x', 'y', 'z', 'vx', 'vz', 'rcs', 'u', 'v')
NUM_RADAR_FEATURES = len(RADAR_FEATURES)
RADAR_FIELD = {name: i for i, name in enumerate(RADAR_FEATURES)}


@struct.dataclass
class Boxes:
  """Ground-truth objects of one camera image, padded to max_objs O.

  bbox: [O,4] f32 full-res (x1, y1, x2, y2), clipped to the image.
  center: [O,2] f32 full-res projection of the 3D centre (CenterTrack's amodal centre).
  location: [O,3] f32 camera-frame 3D box centre (m).
  depth: [O] f32 camera z of the centre (m).
  dim: [O,3] f32 (h, w, l) (m).
  rot_y: [O] f32; alpha: [O] f32 (see the module docstring).
  velocity: [O,3] f32 camera-frame velocity (m/s); velocity_mask: [O] bool (known velocity).
  cls: [O] i32 in 0..9; attribute: [O] i32 in 0..7 or -1; track_id: [O] i32 (-1 padding),
    unique per scene (the instance's index in the scene).
  mask: [O] bool, True for real objects.
  num_pts: [O] i32 lidar + radar points inside the annotation (the devkit evaluates only boxes
    with some), -1 on padding; None for boxes that do not come from nuScenes annotations.
  """
  bbox: jax.Array
  center: jax.Array
  location: jax.Array
  depth: jax.Array
  dim: jax.Array
  rot_y: jax.Array
  alpha: jax.Array
  velocity: jax.Array
  velocity_mask: jax.Array
  cls: jax.Array
  attribute: jax.Array
  track_id: jax.Array
  mask: jax.Array
  num_pts: jax.Array | None = None


@struct.dataclass
class Frame:
  """One camera image with its radar, at network input resolution.

  image: [H,W,3] uint8 BGR, the full-res image warped by trans_input (H,W = input size).
  pre_image: [H,W,3] uint8, the previous frame warped likewise (== image on a first frame).
  calib: [3,4] f32 full-res intrinsics [K|0].
  trans_input: [2,3] f32 full-res -> input pixels; trans_output: [2,3] full-res -> output.
  radar: [N,F] f32 points, F = NUM_RADAR_FEATURES (RADAR_FEATURES order); radar_mask: [N] bool.
  pc_dep: [Ho,Wo,3] f32 pillar map (depth m, vx, vz; 0 = empty), CenterFusion's pc_dep.
  cam_to_ego: [4,4] f32 camera -> ego; ego_to_global: [4,4] f32 ego -> global (export recomputes
    the global frame in float64 on the host from the same matrices).
  timestamp: [] f32 seconds since the first frame of its (scene, camera) sequence.
  valid: [] bool, False for padding frames.
  """
  image: jax.Array
  pre_image: jax.Array
  calib: jax.Array
  trans_input: jax.Array
  trans_output: jax.Array
  radar: jax.Array
  radar_mask: jax.Array
  pc_dep: jax.Array
  cam_to_ego: jax.Array
  ego_to_global: jax.Array
  timestamp: jax.Array
  valid: jax.Array


@struct.dataclass
class Batch:
  """A training example: the frame, its objects and the previous frame's objects.

  frame: Frame; boxes: Boxes of this frame; pre_boxes: Boxes of the frame that pre_image shows
  (the same camera, a frame within +-2), used to render pre_hm and the tracking targets.
  aug_scale: [] f32 the scale augmentation factor (depth target = depth * aug_scale).
  pre_dt: [] f32 seconds from the frame of pre_boxes to this one (0 when it is this frame);
    None where unknown.
  """
  frame: Frame
  boxes: Boxes
  pre_boxes: Boxes
  aug_scale: jax.Array
  pre_dt: jax.Array | None = None


@struct.dataclass
class Targets:
  """Training targets on the output map (CenterNet / CenterFusion conventions), O = max_objs.

  hm: [Ho,Wo,C] f32 Gaussian heatmaps; ind: [O] i32 flat index y*Wo + x; cls: [O] i32;
  mask: [O] f32. reg: [O,2]; wh: [O,2] (output px); dep: [O,1] (m, times aug_scale); dim: [O,3];
  amodel_offset: [O,2]; rotbin: [O,2] i32; rotres: [O,2]; tracking: [O,2] and tracking_mask [O];
  velocity: [O,3] and velocity_mask [O]; nuscenes_att: [O,8] and nuscenes_att_mask [O,8].
  """
  hm: jax.Array
  ind: jax.Array
  cls: jax.Array
  mask: jax.Array
  reg: jax.Array
  wh: jax.Array
  dep: jax.Array
  dim: jax.Array
  amodel_offset: jax.Array
  rotbin: jax.Array
  rotres: jax.Array
  tracking: jax.Array
  tracking_mask: jax.Array
  velocity: jax.Array
  velocity_mask: jax.Array
  nuscenes_att: jax.Array
  nuscenes_att_mask: jax.Array


@struct.dataclass
class Detections:
  """Decoded detections of one image, K slots in descending score order.

  score: [K]; cls: [K] i32; center: [K,2] amodal centre (full-res px); bbox: [K,4] full-res;
  tracking: [K,2] predicted displacement to the previous frame (full-res px, CenterTrack's
  `tracking`: previous centre ~= center + tracking); depth: [K] (m); dim: [K,3] (h, w, l);
  rot_y: [K]; velocity: [K,3] camera frame (m/s); attribute: [K] i32 (-1 none);
  location: [K,3] camera-frame box centre; valid: [K] bool.
  """
  score: jax.Array
  cls: jax.Array
  center: jax.Array
  bbox: jax.Array
  tracking: jax.Array
  depth: jax.Array
  dim: jax.Array
  rot_y: jax.Array
  velocity: jax.Array
  attribute: jax.Array
  location: jax.Array
  valid: jax.Array

  @property
  def num_slots(self) -> int:
    return self.score.shape[-1]


@struct.dataclass
class TrackState:
  """The tracker's memory for one (scene, camera) sequence, M track slots.

  id: [M] i32 (-1 = empty slot); cls: [M] i32; center: [M,2] full-res px; bbox: [M,4];
  depth: [M]; velocity: [M,3] camera frame; score: [M]; age: [M] i32 frames since last matched
  (1 = matched this frame); active: [M] i32 consecutive matched frames (0 = not seen this frame);
  location: [M,3]; dim: [M,3]; rot_y: [M]; attribute: [M] i32.
  next_id: [] i32 the next free id; ids are unique within a scene across its cameras (each
    camera draws from its own disjoint block, see tracking.py).
  pre_image: [H,W,3] uint8 the previous input image.
  time: [] f32 timestamp of the last update (s), for velocity propagation.
  """
  id: jax.Array
  cls: jax.Array
  center: jax.Array
  bbox: jax.Array
  depth: jax.Array
  velocity: jax.Array
  score: jax.Array
  age: jax.Array
  active: jax.Array
  location: jax.Array
  dim: jax.Array
  rot_y: jax.Array
  attribute: jax.Array
  next_id: jax.Array
  pre_image: jax.Array
  time: jax.Array


def empty_boxes(max_objs: int) -> Boxes:
  """All-padding Boxes with O = max_objs (numpy-compatible jnp zeros)."""
  f = lambda *s: jnp.zeros(s, jnp.float32)
  i = lambda *s: jnp.full(s, -1, jnp.int32)
  o = max_objs
  return Boxes(
      bbox=f(o, 4), center=f(o, 2), location=f(o, 3), depth=f(o), dim=f(o, 3), rot_y=f(o),
      alpha=f(o), velocity=f(o, 3), velocity_mask=jnp.zeros((o,), bool), cls=i(o),
      attribute=i(o), track_id=i(o), mask=jnp.zeros((o,), bool), num_pts=i(o))
