"""From raw head outputs to K fixed-slot 3D detections (CenterFusion `fusion_decode` and
`generic_post_process`), as pure jnp.

1. Peaks: sigmoid heatmap, 3x3 max-pool NMS (a pixel survives where it equals its pooled
   maximum), top-K over all classes and pixels at once.
2. Every head is read at the K peaks. The secondary (radar-fused) depth and rotation replace the
   primary ones when the network has them.
3. 2D: bbox centre = integer peak + reg, box = centre -+ wh/2 (wh clamped >= 0); amodal centre =
   bbox centre + amodel_offset (`amodal_origin='bbox'`, the reference; the training target is
   relative to the integer peak, so this adds the sub-pixel reg once more: a bias of up to one
   output pixel, kept for parity; `amodal_origin='peak'` adds the offset to the integer peak,
   consistent with the target). All are mapped to full-res pixels with the inverse of
   trans_output; the tracking displacement with its linear part (output px -> full-res px).
4. 3D: location = unproject(amodal centre, depth, calib). Our `location` is the box CENTRE (the
   amodal centre is the projection of the 3D centre); the reference adds h/2 here to get the
   bottom centre, we do not. alpha from the two rotation bins, rot_y = alpha + atan2(u - cx, fx).
5. Velocity: 'paper' keeps the predicted camera-frame vector; 'parity' reproduces CenterFusion,
   which keeps only the speed V = |(vx, vz)| and points it along the heading,
   (cos(rot_y) V, vy, -sin(rot_y) V).
6. Attribute = argmax within the class's attribute range (-1 for cones and barriers); a slot is
   valid when all its dims are > 0 (CenterFusion drops the others). No score threshold: that is
   the tracker's / exporter's choice.
"""

from __future__ import annotations

import functools
import math
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.model.losses import output_depth

_ATT_RANGE = np.array([types.ATTRIBUTE_RANGE[c] for c in types.DETECTION_CLASSES], np.int32)
VELOCITY_MODES = ('paper', 'parity')
AMODAL_ORIGINS = ('bbox', 'peak')


def nms(heat):
  """3x3 max-pool NMS: heat [Ho,Wo,C] -> heat where it equals its 3x3 maximum, else 0."""
  pooled = jax.lax.reduce_window(heat, -jnp.inf, jax.lax.max, (3, 3, 1), (1, 1, 1),
                                 ((1, 1), (1, 1), (0, 0)))
  return jnp.where(pooled == heat, heat, 0.0)


def alpha_from_bins(rot):
  """Observation angle from the 2-bin rotation head: rot [...,8] -> alpha [...]."""
  a1 = jnp.arctan2(rot[..., 2], rot[..., 3]) - 0.5 * math.pi
  a2 = jnp.arctan2(rot[..., 6], rot[..., 7]) + 0.5 * math.pi
  return jnp.where(rot[..., 1] > rot[..., 5], a1, a2)


def parity_velocity(velocity, rot_y):
  """CenterFusion's velocity: the predicted speed |(vx, vz)| along the heading rot_y."""
  speed = jnp.sqrt(velocity[..., 0] ** 2 + velocity[..., 2] ** 2)
  return jnp.stack([jnp.cos(rot_y) * speed, velocity[..., 1], -jnp.sin(rot_y) * speed], -1)


def attribute_from_logits(att, cls):
  """Argmax of att [K,8] within each class's range (types.ATTRIBUTE_RANGE); -1 if empty."""
  lo_hi = jnp.asarray(_ATT_RANGE)[cls]
  slots = jnp.arange(att.shape[-1])
  inside = (slots >= lo_hi[:, :1]) & (slots < lo_hi[:, 1:])
  best = jnp.argmax(jnp.where(inside, att, -jnp.inf), -1)
  return jnp.where(lo_hi[:, 1] > lo_hi[:, 0], best, -1).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=('k', 'velocity_mode', 'amodal_origin'))
def decode(outputs: Mapping[str, jax.Array], frame: types.Frame, k: int,
           velocity_mode: str = 'paper', amodal_origin: str = 'bbox') -> types.Detections:
  """Top-K 3D detections of one image.

  Args:
    outputs: raw head outputs of one image, each [Ho,Wo,C] (hm 10 logits, reg 2, wh 2, dep 1,
      rot 8, dim 3, amodel_offset 2; optional tracking 2, dep_sec 1, rot_sec 8, velocity 3,
      nuscenes_att 8; a missing optional head decodes to zeros / -1).
    frame: types.Frame (uses calib and trans_output).
    k: number of slots K (cfg.decode.K). velocity_mode: 'paper' or 'parity'.
    amodal_origin: 'bbox' (reference) or 'peak' (see the module docstring).
  Returns: types.Detections with K slots in descending score order.
  """
  if velocity_mode not in VELOCITY_MODES:
    raise ValueError(f'decode: velocity_mode={velocity_mode!r}, expected one of {VELOCITY_MODES}')
  if amodal_origin not in AMODAL_ORIGINS:
    raise ValueError(f'decode: amodal_origin={amodal_origin!r}, expected one of {AMODAL_ORIGINS}')
  missing = [h for h in ('hm', 'reg', 'wh', 'dim', 'amodel_offset') if h not in outputs]
  missing += [] if ('dep' in outputs or 'dep_sec' in outputs) else ['dep']
  missing += [] if ('rot' in outputs or 'rot_sec' in outputs) else ['rot']
  if missing:
    raise ValueError(f'decode: outputs lack the heads {missing} (got {sorted(outputs)})')

  if outputs['hm'].ndim != 3:
    raise ValueError(f'decode: outputs["hm"] has shape {outputs["hm"].shape}, expected one image '
                     '[Ho,Wo,C] (use decode_batch for [B,Ho,Wo,C])')
  ho, wo, c = outputs['hm'].shape
  heat = nms(jax.nn.sigmoid(outputs['hm']))
  score, flat = jax.lax.top_k(heat.reshape(-1), k)
  ind, cls = flat // c, (flat % c).astype(jnp.int32)
  peak = jnp.stack([ind % wo, ind // wo], -1).astype(jnp.float32)  # (x, y) output px

  def at(name, channels):
    if name not in outputs:
      return jnp.zeros((k, channels), jnp.float32)
    return outputs[name].reshape(ho * wo, -1)[ind]

  centre = peak + at('reg', 2)
  wh = jnp.maximum(at('wh', 2), 0.0)
  bbox_out = jnp.concatenate([centre - wh / 2, centre + wh / 2], -1)
  origin = centre if amodal_origin == 'bbox' else peak
  amodal_out = origin + at('amodel_offset', 2)
  depth = output_depth(at('dep_sec' if 'dep_sec' in outputs else 'dep', 1)[:, 0])
  rot = at('rot_sec' if 'rot_sec' in outputs else 'rot', 8)
  dim = at('dim', 3)

  inv = geometry.invert_affine(frame.trans_output)  # output -> full-res
  amodal = geometry.affine_transform(amodal_out, inv)
  bbox = geometry.affine_transform(bbox_out.reshape(k, 2, 2), inv).reshape(k, 4)
  tracking = at('tracking', 2) @ inv[:, :2].T

  location = geometry.unproject_2d_to_3d(amodal, depth, frame.calib)
  rot_y = geometry.alpha_to_rot_y(alpha_from_bins(rot), amodal[:, 0], frame.calib)
  velocity = at('velocity', 3)
  if velocity_mode == 'parity':
    velocity = parity_velocity(velocity, rot_y)
  if 'nuscenes_att' in outputs:
    attribute = attribute_from_logits(at('nuscenes_att', 8), cls)
  else:
    attribute = jnp.full((k,), -1, jnp.int32)
  return types.Detections(
      score=score, cls=cls, center=amodal, bbox=bbox, tracking=tracking, depth=depth, dim=dim,
      rot_y=rot_y, velocity=velocity, attribute=attribute, location=location,
      valid=jnp.all(dim > 0, -1))


def beyond_k(hm, k: int, thresh: float) -> jax.Array:
  """[] i32 the peaks of one image's heatmap logits hm [Ho,Wo,C] (after `nms`) that score above
  thresh and that the top-K of `decode` leaves out: the detections cfg.decode.K cannot hold."""
  heat = nms(jax.nn.sigmoid(hm))
  return jnp.maximum(jnp.sum(heat > thresh) - k, 0).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=('k', 'velocity_mode', 'amodal_origin'))
def decode_batch(outputs: Mapping[str, jax.Array], frame: types.Frame, k: int,
                 velocity_mode: str = 'paper', amodal_origin: str = 'bbox') -> types.Detections:
  """decode over a leading batch axis: outputs [B,Ho,Wo,C], frame [B] -> Detections [B,K]."""
  fn = lambda o, f: decode(o, f, k, velocity_mode, amodal_origin)
  return jax.vmap(fn)(dict(outputs), frame)


def detections_to_global(dets: types.Detections, frame: types.Frame):
  """Camera-frame detections -> the nuScenes global frame.

  Returns translation [...,K,3] (box centre), size [...,K,3] (w, l, h), rotation [...,K,4]
  quaternion (w, x, y, z) and velocity [...,K,2] (global vx, vy), batched like dets/frame.
  """
  return geometry.camera_boxes_to_global(dets.location, dets.dim, dets.rot_y, dets.velocity,
                                         frame.cam_to_ego, frame.ego_to_global)
