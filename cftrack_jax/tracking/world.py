"""World-frame geometry of the 360-degree scene mode, and cross-camera duplicate merging.

Scene mode keeps one track state per scene in the nuScenes *global* frame (x east-ish, y
north-ish, z up, metres) for all six cameras. This module moves boxes between a camera frame
(types.py: x right, y down, z forward; `rot_y` the yaw about camera y, `dim` = (h, w, l)) and the
global frame (centre, heading `yaw_g` about global z, velocity), projects camera-frame boxes into
an image, and merges the detections that two cameras make of one object.

Every geometry function works on NumPy (host side, returns NumPy, float64 when given float64)
and on jax arrays (inside jit / vmap, returns jax) through geometry._xp, batched over leading
axes. merge_duplicates and the functions it uses are jnp only (fixed shapes, no Python loops
over objects).

Heading. A box's heading is the direction of its length axis (its own x axis, nuScenes'
convention). In the camera frame a box with yaw rot_y has heading (cos rot_y, 0, -sin rot_y)
(geometry.box_corners, geometry.camera_boxes_to_global); in the global frame an upright box has
heading (cos yaw_g, sin yaw_g, 0). yaw_g of a rotation quaternion q is the azimuth of its x
axis, the devkit's `nuscenes.eval.common.utils.quaternion_yaw(q)` (what its evaluation
compares); for upright boxes (every nuScenes annotation) that is also pyquaternion's
`Quaternion(q).yaw_pitch_roll[0]`, which for slightly pitched ones (camera_boxes_to_global of a
tilted camera's rot_y) is a Tait-Bryan angle that differs from it by O(pitch * roll).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cftrack_jax.core import geometry
from cftrack_jax.core import types

_xp = geometry._xp  # pylint: disable=protected-access

# nuScenes box axes (x length, y width to the left, z up) -> box_corners' local axes (x length,
# y height pointing down, z width); the same matrix as geometry.camera_boxes_to_global's.
_BOX_TO_LOCAL = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)


# ----------------------------------------------------------------------------- frames
def cam_to_global(cam_to_ego, ego_to_global):
  """Camera -> nuScenes global transform.

  Args:
    cam_to_ego: [...,4,4] camera -> ego (calibrated sensor). ego_to_global: [...,4,4] ego ->
      global (ego pose), broadcast against each other.
  Returns: [...,4,4] ego_to_global @ cam_to_ego.
  """
  return ego_to_global @ cam_to_ego


def _cols(rot):
  """The columns of [...,3,3] rotations: the camera x, y, z axes in the global frame."""
  return rot[..., :, 0], rot[..., :, 1], rot[..., :, 2]


def camera_to_world(location, rot_y, velocity, cam_to_global_mat):
  """Camera-frame boxes -> the global frame.

  Args:
    location: [...,3] box centres, camera frame (m). rot_y: [...] yaw about camera y (rad).
    velocity: [...,3] camera-frame velocity (m/s). cam_to_global_mat: [...,4,4] camera ->
      global (cam_to_global), broadcast against the leading axes of the boxes.
  Returns:
    location_g [...,3] global centre (m); yaw_g [...] heading about global z (rad, in
    (-pi, pi]), the azimuth of the camera-frame heading (cos rot_y, 0, -sin rot_y) rotated into
    the global frame: for any camera, quaternion_yaw of geometry.camera_boxes_to_global's
    quaternion;
    velocity_g [...,3] global velocity (m/s, all three components of the rotated vector).
  """
  xp = _xp(location, rot_y, velocity, cam_to_global_mat)
  rot = cam_to_global_mat[..., :3, :3]
  ex, _, ez = _cols(rot)
  location_g = xp.einsum('...ij,...j->...i', rot, location) + cam_to_global_mat[..., :3, 3]
  velocity_g = xp.einsum('...ij,...j->...i', rot, velocity)
  c, s = xp.cos(rot_y)[..., None], xp.sin(rot_y)[..., None]
  heading = c * ex - s * ez                                                # [...,3] global
  yaw_g = xp.arctan2(heading[..., 1], heading[..., 0])
  return location_g, yaw_g, velocity_g


def world_to_camera(location_g, yaw_g, velocity_g, cam_to_global_mat):
  """Global-frame boxes -> one camera's frame (the inverse of camera_to_world).

  The global heading h = (cos yaw_g, sin yaw_g, 0) is rotated into the camera frame and
  rot_y = atan2(-h_z, h_x) is the angle of its projection on the camera x-z plane: the rot_y
  that the data layer gives an upright annotation (geometry.rot_y_from_rotation_matrix of the
  box rotation in the camera frame), hence the rot_y the network is trained to predict.

  Exact inverse for a level camera (camera y axis = global -z). For a camera tilted by a small
  angle e from level (nuScenes: 0.4 to 1.6 degrees, ego pitch and roll included), the camera
  y-component of h (of order e) is dropped by the projection, so camera_to_world(world_to_camera)
  returns the heading up to an error of at most atan(sin(e)^2 / (2 cos e)) ~ e^2 / 2 (4e-4 rad
  at 1.6 degrees, 4.7e-3 rad at 5.5 degrees, the largest tilt on scene-0916's slopes; measured
  there: median 2e-4, max 3.7e-3 rad); location and velocity are exact (rigid inverse, no matrix
  inversion). Boxes projected from this rot_y (project_boxes without `rotation`) carry the same
  approximation: use world_box_rotation for exact corners.

  Args:
    location_g: [...,3] global centres (m). yaw_g: [...] global heading (rad). velocity_g:
      [...,3] global velocity (m/s; give vz = 0 for nuScenes' (vx, vy)). cam_to_global_mat:
      [...,4,4] camera -> global, broadcast against the boxes.
  Returns:
    location [...,3] camera-frame centre (m); rot_y [...] yaw about camera y (rad, in
    (-pi, pi]); velocity [...,3] camera-frame velocity (m/s).
  """
  xp = _xp(location_g, yaw_g, velocity_g, cam_to_global_mat)
  rot = cam_to_global_mat[..., :3, :3]
  # R^T (x - t): subtract first so that float32 global coordinates (~1e3 m) lose no more than
  # their own rounding.
  rel = location_g - cam_to_global_mat[..., :3, 3]
  location = xp.einsum('...ji,...j->...i', rot, rel)
  velocity = xp.einsum('...ji,...j->...i', rot, velocity_g)
  ex, _, ez = _cols(rot)
  c, s = xp.cos(yaw_g), xp.sin(yaw_g)
  hx = c * ex[..., 0] + s * ex[..., 1]                                     # h . camera x
  hz = c * ez[..., 0] + s * ez[..., 1]                                     # h . camera z
  rot_y = xp.arctan2(-hz, hx)
  return location, rot_y, velocity


def world_box_rotation(yaw_g, cam_to_global_mat):
  """Exact camera-frame rotation of upright global boxes, for project_boxes(rotation=...).

  Args:
    yaw_g: [...] global heading (rad). cam_to_global_mat: [...,4,4] camera -> global.
  Returns: [...,3,3] the rotation taking box_corners' local axes (x length, y height pointing
    down, z width) to the camera frame: R_cam^T @ Rz(yaw_g) @ B^T, B the nuScenes-box -> local
    permutation. Equals R_y(world_to_camera's rot_y) for a level camera; for a tilted one it
    also carries the box's small pitch and roll in the camera frame, which rot_y cannot.
  """
  xp = _xp(yaw_g, cam_to_global_mat)
  c, s = xp.cos(yaw_g), xp.sin(yaw_g)
  zero, one = xp.zeros_like(c), xp.ones_like(c)
  rz = xp.stack([xp.stack([c, -s, zero], -1), xp.stack([s, c, zero], -1),
                 xp.stack([zero, zero, one], -1)], -2)
  rot_t = xp.swapaxes(cam_to_global_mat[..., :3, :3], -1, -2)
  return rot_t @ rz @ xp.asarray(_BOX_TO_LOCAL.T, dtype=c.dtype)


# ----------------------------------------------------------------------------- projection
class Projection(NamedTuple):
  """Image-plane view of camera-frame boxes (project_boxes).

  center: [...,2] full-res px, the projection of the 3D centre (CenterTrack's amodal centre;
    meaningless where not in_front).
  bbox: [...,4] full-res (x1, y1, x2, y2): the bounds of the projected corners that lie in front
    of the near plane, clipped to [0, W] x [0, H] (meaningful where visible).
  depth: [...] camera z of the centre (m).
  in_front: [...] bool, depth > near.
  visible: [...] bool, in_front and the clipped bbox at least 1 px wide and high.
  """
  center: jax.Array
  bbox: jax.Array
  depth: jax.Array
  in_front: jax.Array
  visible: jax.Array


def project_boxes(location, dim, rot_y, calib, image_wh, near: float = 0.5, rotation=None):
  """Projects camera-frame 3D boxes into the image (file_detections.frame_detections, batched).

  As frame_detections does for its 2D boxes, only the corners with camera z > near are
  projected (a box straddling the near plane gets the bounds of its corners in front), and the
  bounds are clipped to the image.

  Args:
    location: [...,3] camera-frame centres (m). dim: [...,3] (h, w, l) (m). rot_y: [...] yaw
      about camera y (rad). calib: [...,3,4] full-res intrinsics [K|t], its leading axes
      broadcast against the boxes' (pass calib[:, None] for [C] cameras of [C,K] boxes).
    image_wh: [...,2] or (W, H) full-res image size (px). near: near plane (m).
    rotation: optional [...,3,3] local -> camera rotation of the boxes (world_box_rotation),
      used instead of R_y(rot_y) for the corners: exact for upright global boxes seen by a
      tilted camera.
  Returns: Projection (see its docstring), float dtype of the inputs.
  """
  xp = _xp(location, dim, rot_y, calib)
  dtype = xp.result_type(location, dim, rot_y, calib)
  location = xp.asarray(location, dtype)
  calib = xp.asarray(calib, dtype)
  image_wh = xp.asarray(image_wh, dtype)
  depth = location[..., 2]
  in_front = depth > near
  if rotation is None:
    corners = geometry.box_corners(xp.asarray(dim, dtype), location, xp.asarray(rot_y, dtype))
  else:
    local = geometry.box_corners(xp.asarray(dim, dtype), xp.zeros_like(location),
                                 xp.zeros_like(depth))
    corners = (xp.einsum('...ij,...pj->...pi', xp.asarray(rotation, dtype), local)
               + location[..., None, :])
  center = _project(location[..., None, :], calib)[..., 0, :]
  uv = _project(corners, calib)
  front = (corners[..., 2] > near)[..., None]                              # [...,8,1]
  big = xp.asarray(np.finfo(np.float32).max, dtype)
  lo = xp.min(xp.where(front, uv, big), axis=-2)
  hi = xp.max(xp.where(front, uv, -big), axis=-2)
  zero = xp.zeros((), dtype)
  lo = xp.minimum(xp.maximum(lo, zero), image_wh)
  hi = xp.minimum(xp.maximum(hi, zero), image_wh)
  bbox = xp.concatenate([lo, hi], axis=-1)
  size = hi - lo
  visible = in_front & (size[..., 0] >= 1) & (size[..., 1] >= 1)
  return Projection(center=center, bbox=bbox, depth=depth, in_front=in_front, visible=visible)


def _project(points, calib):
  """geometry.project_to_image with the homogeneous w kept away from 0 (no inf / NaN)."""
  xp = _xp(points, calib)
  uvw = xp.einsum('...ij,...pj->...pi', calib[..., :3], points) + calib[..., None, :, 3]
  w = uvw[..., 2:3]
  tiny = xp.asarray(1e-6, w.dtype)
  w = xp.where(xp.abs(w) < tiny, xp.where(w < 0, -tiny, tiny), w)
  return uvw[..., :2] / w


# ----------------------------------------------------------------------------- BEV overlap
def bev_corners(center, length, width, yaw):
  """Counter-clockwise corners [...,4,2] of yawed BEV rectangles.

  Args: center [...,2] (m, any planar frame); length [...] along the heading, width [...]
    across it (m); yaw [...] heading (rad, counter-clockwise from the frame's x axis).
  """
  xp = _xp(center, length, width, yaw)
  sl = xp.asarray([0.5, -0.5, -0.5, 0.5], np.float32) * length[..., None]
  sw = xp.asarray([0.5, 0.5, -0.5, -0.5], np.float32) * width[..., None]
  c, s = xp.cos(yaw)[..., None], xp.sin(yaw)[..., None]
  return xp.stack([c * sl - s * sw, s * sl + c * sw], -1) + center[..., None, :]


def _cross(a, b):
  return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _boundary_inside(p, q, strict_ties: bool):
  """Sum over the edges of polygon p of cross(vertex, edge) x (fraction of the edge inside q).

  p, q: [...,4,2] counter-clockwise convex quadrilaterals. Each edge P + t d, t in [0, 1], is
  clipped to q's four half-planes n.(x - V) <= 0 (Cyrus-Beck, n outward). An edge lying on one
  of q's edge lines counts as inside when it runs the same way as that edge and strict_ties is
  False, else as outside, so that a boundary shared by both polygons is counted exactly once.
  Returns [...]: twice the Green's-theorem area contribution of p's boundary inside q.
  """
  xp = _xp(p, q)
  d = xp.roll(p, -1, axis=-2) - p                                          # [...,4,2] p edges
  e = xp.roll(q, -1, axis=-2) - q                                          # [...,4,2] q edges
  n = xp.stack([e[..., 1], -e[..., 0]], -1)                                # outward normals
  # [...,4 (p edge), 4 (q half-plane)]
  s0 = xp.einsum('...kc,...ikc->...ik', n, p[..., :, None, :] - q[..., None, :, :])
  sd = xp.einsum('...kc,...ic->...ik', n, d)
  parallel = sd == 0
  safe = xp.where(parallel, xp.ones_like(sd), sd)
  t = -s0 / safe
  t_lo = xp.max(xp.where(sd < 0, t, 0.0), axis=-1).clip(0.0, None)
  t_hi = xp.min(xp.where(sd > 0, t, 1.0), axis=-1).clip(None, 1.0)
  if strict_ties:
    par_out = parallel & (s0 >= 0)
  else:
    same_way = xp.einsum('...ic,...kc->...ik', d, e) > 0
    par_out = parallel & ((s0 > 0) | ((s0 == 0) & ~same_way))
  frac = xp.where(xp.any(par_out, axis=-1), 0.0, xp.maximum(t_hi - t_lo, 0.0))
  return xp.sum(frac * _cross(p, d), axis=-1)


def bev_iou(center_a, size_a, yaw_a, center_b, size_b, yaw_b):
  """Exact IoU of yawed BEV rectangles a and b (broadcast against each other).

  The intersection of two convex polygons is bounded by the parts of each one's edges that lie
  inside the other; its area is Green's theorem, 1/2 * sum of cross(P, d) * (inside fraction)
  over those edges (exact, no sampling; a shared edge is counted once). Coordinates are taken
  relative to a's centre, so float32 global coordinates lose no precision.

  Args:
    center_a, center_b: [...,2] BEV centres (m). size_a, size_b: [...,2] (length, width) (m).
    yaw_a, yaw_b: [...] headings (rad).
  Returns: [...] IoU in [0, 1] (0 where both areas are 0).
  """
  xp = _xp(center_a, size_a, yaw_a, center_b, size_b, yaw_b)
  rel_b = center_b - center_a
  pa = bev_corners(xp.zeros_like(center_a), size_a[..., 0], size_a[..., 1], yaw_a)
  pb = bev_corners(rel_b, size_b[..., 0], size_b[..., 1], yaw_b)
  pa, pb = xp.broadcast_arrays(pa, pb)
  inter = 0.5 * (_boundary_inside(pa, pb, strict_ties=False)
                 + _boundary_inside(pb, pa, strict_ties=True))
  area_a = size_a[..., 0] * size_a[..., 1]
  area_b = size_b[..., 0] * size_b[..., 1]
  inter = xp.clip(inter, 0.0, xp.minimum(area_a, area_b))
  union = area_a + area_b - inter
  return xp.where(union > 0, inter / xp.where(union > 0, union, 1.0), 0.0)


# ----------------------------------------------------------------------------- duplicates
# 'center' rule: default BEV centre-distance thresholds (m), by class: about the centre distance
# of two such objects standing side by side (a typical width plus a margin), so that no pair of
# real, separate objects is merged; duplicates farther apart than that stay unmerged.
CENTER_THRESHOLD = {
    'car': 2.5, 'truck': 3.0, 'bus': 3.5, 'trailer': 3.0, 'construction_vehicle': 3.0,
    'pedestrian': 1.0, 'motorcycle': 1.2, 'bicycle': 1.2, 'traffic_cone': 0.8, 'barrier': 1.0}
IOU_THRESHOLD = 0.1       # 'bev_iou' rule: merge above this BEV IoU
RAY_GATE = 6.0            # 'ray' rule: merge below this squared Mahalanobis distance
# 'ray' rule: (depth std, centre std) of a detection (m): the measurement's noise model below;
# set them to the detector's errors (sigma may be [N] arrays, e.g. growing with depth).
RAY_SIGMA = (1.5, 0.5)
NEAR = 0.5                # m: depths are floored here in the 'ray' rule's depth Jacobian


def _class_table(values, cls):
  table = jnp.asarray([values[c] for c in types.DETECTION_CLASSES], jnp.float32)
  return table[jnp.clip(cls, 0, len(types.DETECTION_CLASSES) - 1)]


def bev_covariance(location_g, camera, cam_to_global_mat, sigma=RAY_SIGMA):
  """BEV position covariance [N,2,2] (m^2) of camera detections, depth error along the ray.

  A monocular (or radar-refined) detection is the unprojection of its image centre at its
  depth, so a depth error dz moves it by dz * p / p_z along its viewing ray (p the camera-frame
  centre): covariance sigma_depth^2 J J^T + sigma_center^2 I, J = (R p / max(p_z, NEAR))_xy.

  Args:
    location_g: [N,3] global centres (m). camera: [N] i32 index into cam_to_global_mat.
    cam_to_global_mat: [C,4,4] camera -> global of the cameras. sigma: (depth std, centre std)
      (m), scalars or [N] arrays.
  """
  mats = jnp.asarray(cam_to_global_mat)[camera]                             # [N,4,4]
  rot = mats[:, :3, :3]
  p = jnp.einsum('nji,nj->ni', rot, location_g - mats[:, :3, 3])           # camera frame
  jac = jnp.einsum('nij,nj->ni', rot, p / jnp.maximum(p[:, 2:3], NEAR))[:, :2]
  s_depth = jnp.asarray(sigma[0], jnp.float32)[..., None, None]
  s_center = jnp.asarray(sigma[1], jnp.float32)[..., None, None]
  return s_depth ** 2 * jac[:, :, None] * jac[:, None, :] + s_center ** 2 * jnp.eye(2)


def duplicate_pairs(location_g, dim, yaw_g, cls, camera, valid, rule: str = 'ray',
                    threshold=None, cam_to_global_mat=None, sigma=RAY_SIGMA):
  """Symmetric [N,N] bool: the pairs that the merging rule calls one object.

  Only valid pairs of the same class seen by different cameras can pair (the detector's NMS
  handled same-camera duplicates); the diagonal is False. The rules (static `rule`):

  * 'ray': the BEV centre difference d of the pair, gated by its Mahalanobis distance
    d^T (S_i + S_j)^-1 d < threshold (default RAY_GATE ~ the 95% point of chi^2 with 2
    degrees of freedom), S the bev_covariance of each detection (depth error along its own
    camera ray): two sightings of one object differ mostly along the ray, two objects side by
    side across it. Needs cam_to_global_mat.
  * 'center': BEV centre distance < the class's threshold (default CENTER_THRESHOLD, m).
  * 'bev_iou': exact rotated BEV IoU (bev_iou) of the two boxes > threshold (default
    IOU_THRESHOLD). O(N^2 x 32) edge clips: ~0.7 s for N = 768 on 2 CPU cores (the others
    ~10 ms).

  Measured (tests/tracking/test_world.py::test_merge_rules_on_real_duplicates) on scene-0916's 41
  samples: every annotation the devkit finds in a camera (BoxVisibility.ANY) is a detection of
  that camera, centre + N(0, 0.5^2 m^2) per axis and moved along its ray by a depth error
  N(0, 1.5^2 m^2), random score (seed 0; 3022 detections of 2406 objects (per sample), 616
  of them seen by two cameras; 1300 distinct same-class cross-camera pairs within 5 m,
  'nearby'). Pairs: the share of true
  duplicate / nearby distinct pairs the rule fires on; objects: after greedy merging, the share
  of twice-seen objects left with one detection, and of all / nearby objects left with none:

    rule (default)      dup pairs   nearby pairs   objects merged   lost (all / nearby)
    'ray' (6.0)         95.1%       34.7%          94.0%            2.1% / 6.4%
    'center' (table)    57.8%       12.2%          64.1%            0.8% / 2.5%
    'center' (5 m)      93.7%       74.2%          91.7%            5.4% / 15.0%
    'bev_iou' (0.1)     46.4%        6.8%          53.2%            0.6% / 1.8%

  Over seeds 0-4 'ray' merges 93-95% of the objects and loses 1.8-2.3% (5.6-6.8% nearby). With
  1.5 m depth noise, no rule can both merge >= 90% of the duplicates and fire on < 2% of the
  nearby distinct pairs: a sighting of one object is often closer to its neighbour's sighting
  than to its own from the other camera. 'ray' is the best trade-off measured: at equal merging
  it loses 2.5x fewer objects than a centre distance.

  Args:
    location_g: [N,3] global centres (m). dim: [N,3] (h, w, l) (m). yaw_g: [N] global heading
      (rad). cls: [N] i32 DETECTION_CLASSES index. camera: [N] i32 camera index. valid: [N] bool.
    rule: 'ray', 'center' or 'bev_iou'.
    threshold: None for the rule's default, or a scalar, or for 'center' a [10] per-class
      array (m).
    cam_to_global_mat: [C,4,4] camera -> global of the C cameras that `camera` indexes ('ray').
    sigma: (depth std, centre std) (m) of the detections ('ray'; see bev_covariance).
  """
  location_g = jnp.asarray(location_g)
  n = location_g.shape[0]
  xy = location_g[:, :2]
  cand = ((cls[:, None] == cls[None, :]) & (camera[:, None] != camera[None, :])
          & valid[:, None] & valid[None, :] & ~jnp.eye(n, dtype=bool))
  diff = xy[:, None, :] - xy[None, :, :]                                    # [N,N,2]
  if rule == 'ray':
    if cam_to_global_mat is None:
      raise ValueError("rule 'ray' needs cam_to_global_mat [C,4,4] (the cameras' camera -> "
                       "global transforms); or use rule='center'")
    cov = bev_covariance(location_g, camera, cam_to_global_mat, sigma)
    s = cov[:, None] + cov[None, :]                                         # [N,N,2,2]
    a, b, c = s[..., 0, 0], s[..., 0, 1], s[..., 1, 1]
    dx, dy = diff[..., 0], diff[..., 1]
    m2 = (c * dx * dx - 2 * b * dx * dy + a * dy * dy) / (a * c - b * b)
    close = m2 < (RAY_GATE if threshold is None else threshold)
  elif rule == 'center':
    if threshold is None:
      thr = _class_table(CENTER_THRESHOLD, cls)
    else:
      thr = jnp.asarray(threshold, jnp.float32)
      thr = thr[jnp.clip(cls, 0, thr.shape[0] - 1)] if thr.ndim else jnp.broadcast_to(thr, (n,))
    t = jnp.maximum(thr[:, None], thr[None, :])
    close = jnp.sum(diff * diff, axis=-1) < t * t
  elif rule == 'bev_iou':
    size = jnp.stack([dim[:, 2], dim[:, 1]], -1)                          # (l, w)
    iou = bev_iou(xy[:, None, :], size[:, None, :], yaw_g[:, None],
                  xy[None, :, :], size[None, :, :], yaw_g[None, :])
    iou = jnp.maximum(iou, iou.T)   # equal up to rounding; make the relation symmetric
    close = iou > (IOU_THRESHOLD if threshold is None else threshold)
  else:
    raise ValueError(f"rule must be 'ray', 'center' or 'bev_iou', got {rule!r}")
  return cand & close


def greedy_suppress(pairs, score, valid):
  """Greedy NMS over a fixed pair relation, in descending score order (ties: lower index).

  Exactly the sequential loop `for i in score order: keep i unless a kept j ranked above it
  pairs with it`, computed in parallel rounds: a detection is decided kept once every
  higher-ranked partner is decided suppressed, and suppressed once some higher-ranked partner
  is decided kept. Each round decides (at least) the highest-ranked undecided detection, whose
  higher-ranked partners are all decided, and by induction on the rank every decision is the
  sequential loop's; so a lax.while_loop ends, after at most N rounds (about the length of the
  longest chain of partners: 3 to 6 on scene-0916, the last one confirming), on exactly the
  greedy result. Memory O(N^2).

  Args:
    pairs: [N,N] bool symmetric (duplicate_pairs). score: [N]. valid: [N] bool.
  Returns: keep [N] bool (False where not valid).
  """
  n = score.shape[0]
  idx = jnp.arange(n)
  above = (score[:, None] > score[None, :]) | ((score[:, None] == score[None, :])
                                               & (idx[:, None] < idx[None, :]))
  sup = pairs & above & valid[:, None] & valid[None, :]                    # i can suppress j

  def step(state):
    kept, dropped, _ = state
    new_dropped = dropped | jnp.any(sup & kept[:, None], axis=0)
    new_kept = kept | (valid & ~jnp.any(sup & ~dropped[:, None], axis=0))
    changed = jnp.any(new_kept != kept) | jnp.any(new_dropped != dropped)
    return new_kept, new_dropped, changed

  zeros = jnp.zeros(n, bool)
  kept, _, _ = jax.lax.while_loop(lambda s: s[2], step, (zeros, zeros, jnp.bool_(True)))
  return kept


def merge_duplicates(location_g, dim, yaw_g, cls, score, camera, valid, rule: str = 'ray',
                     threshold=None, cam_to_global_mat=None, sigma=RAY_SIGMA):
  """Merges the detections that different cameras make of one object: keep [N] bool.

  Greedy NMS across cameras in descending score order (ties: lower index), exact: a detection
  suppressed by a kept one suppresses nothing (greedy_suppress). Same-camera pairs are never
  merged. See duplicate_pairs for the rules and their thresholds.

  Args:
    location_g: [N,3] global centres (m). dim: [N,3] (h, w, l) (m). yaw_g: [N] global heading
      (rad). cls: [N] i32. score: [N]. camera: [N] i32 camera index. valid: [N] bool.
    rule: 'ray' (needs cam_to_global_mat), 'center' or 'bev_iou' (static).
    threshold, cam_to_global_mat, sigma: see duplicate_pairs.
  Returns: keep [N] bool, True for the valid detections that survive.
  """
  pairs = duplicate_pairs(location_g, dim, yaw_g, cls, camera, valid, rule, threshold,
                          cam_to_global_mat, sigma)
  return greedy_suppress(pairs, jnp.asarray(score), jnp.asarray(valid, bool))
