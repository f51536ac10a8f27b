"""CenterNet training targets and CenterTrack's previous-frame heatmap, as pure jnp.

The ground truth of one image (`types.Boxes`, full-res pixels) becomes the dense and the
per-object targets of the output map (`types.Targets`), following CenterFusion's
`_add_instance`: each object's 2D box is mapped to the output map and clipped; its centre `ct`
(float) and integer peak `ct_int` place a CornerNet-radius Gaussian on its class heatmap (max
merge), and every regression target is stored in the object's own slot k of the padded arrays,
read back by the losses at `ind[k] = y_int * Wo + x_int`. Objects whose clipped box is
degenerate (h <= 0 or w <= 0) are masked out of every target.

The previous frame's objects are rendered, at input resolution, as the single-channel heatmap
`pre_hm` the network sees next to the previous image (CenterTrack `_get_pre_dets`), with the
training disturbances that teach the tracker to survive noisy, missed and spurious detections:
the centre is jittered by N(0,1) * hm_disturb * (w, h), the object is dropped (drawn with peak 0)
with probability lost_disturb, and a false positive near the undisturbed centre is added with
probability fp_disturb. The returned `pre_centers` (output-map pixels) are what the tracking
target points to: the jittered centre for a lost object, the undisturbed one otherwise.

Both heatmaps are drawn by geometry.splat_gaussians, which evaluates each Gaussian only on its
(2r+1)^2 support (bit-identical to a full-map max-merge of geometry.draw_gaussians, at a small
fraction of its cost at 448 x 800). Everything is fixed-shape and vectorised over the objects
(no Python loops), so it runs under `jit` and `vmap`; `make_train_inputs` is the batched entry
point used by the training step.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from cftrack_jax.core import geometry
from cftrack_jax.core import types

# Lower/upper attribute index of each class, [num_classes, 2] (types.ATTRIBUTE_RANGE).
_ATT_RANGE = np.array([types.ATTRIBUTE_RANGE[c] for c in types.DETECTION_CLASSES], np.int32)
_NUM_ATTRIBUTES = len(types.ATTRIBUTES)
# CenterTrack's hard-coded jitter of a false-positive peak, relative to (w, h).
_FP_JITTER = 0.05


def map_boxes(bbox, trans, hw):
  """Maps full-res boxes through an affine map and clips them to a map of size hw.

  The four corners are transformed and their bounding rectangle taken (CenterNet's
  `_get_bbox_output`), then x is clipped to [0, W-1] and y to [0, H-1].

  Args:
    bbox: [O,4] full-res (x1, y1, x2, y2). trans: [2,3] full-res -> map. hw: (H, W) of the map.
  Returns:
    bbox [O,4] in map pixels (clipped) and valid [O] bool (h > 0 and w > 0 after clipping).
  """
  h, w = hw
  x1, y1, x2, y2 = bbox[:, 0], bbox[:, 1], bbox[:, 2], bbox[:, 3]
  corners = jnp.stack([jnp.stack([x1, y1], -1), jnp.stack([x1, y2], -1),
                       jnp.stack([x2, y2], -1), jnp.stack([x2, y1], -1)], 1)  # [O,4,2]
  pts = geometry.affine_transform(corners, trans)
  lo = jnp.clip(pts.min(1), 0.0, jnp.array([w - 1, h - 1], jnp.float32))
  hi = jnp.clip(pts.max(1), 0.0, jnp.array([w - 1, h - 1], jnp.float32))
  out = jnp.concatenate([lo, hi], -1)
  valid = (hi[:, 0] - lo[:, 0] > 0) & (hi[:, 1] - lo[:, 1] > 0)
  return out, valid


def _check(boxes: types.Boxes, trans, where: str):
  """Trace-time shape checks with a message that names the field."""
  o = boxes.mask.shape
  if len(o) != 1 or boxes.bbox.shape != o + (4,) or boxes.center.shape != o + (2,):
    raise ValueError(
        f'{where}: expected the Boxes of one image (mask [O], bbox [O,4], center [O,2]); got '
        f'mask {boxes.mask.shape}, bbox {boxes.bbox.shape}, center {boxes.center.shape}')
  if tuple(jnp.shape(trans)) != (2, 3):
    raise ValueError(f'{where}: the affine map must be [2,3], got {jnp.shape(trans)}')


def _radius(bbox):
  """CornerNet radius max(0, int(gaussian_radius(ceil h, ceil w))) of [O,4] map boxes -> [O]."""
  h = jnp.ceil(bbox[:, 3] - bbox[:, 1])
  w = jnp.ceil(bbox[:, 2] - bbox[:, 0])
  r = geometry.gaussian_radius(h, w)
  return jnp.maximum(0.0, jnp.trunc(r))


def _centre(bbox):
  return jnp.stack([(bbox[:, 0] + bbox[:, 2]) / 2, (bbox[:, 1] + bbox[:, 3]) / 2], -1)


def pre_box_valid(pre_boxes: types.Boxes, trans_input, input_hw):
  """[O] bool: the previous-frame objects that render_pre_hm draws (non-degenerate in input)."""
  _, valid = map_boxes(pre_boxes.bbox, trans_input, input_hw)
  return valid & pre_boxes.mask


def render_pre_hm(pre_boxes: types.Boxes, trans_input, input_hw, rng, hm_disturb=0.0,
                  lost_disturb=0.0, fp_disturb=0.0, down_ratio: int = 4):
  """CenterTrack's previous-frame heatmap at input resolution.

  Args:
    pre_boxes: Boxes [O] of the previous frame (full-res pixels).
    trans_input: [2,3] full-res -> input. input_hw: (Hi, Wi) static.
    rng: a jax PRNG key (unused draws when every disturbance is 0, which makes it deterministic).
    hm_disturb, lost_disturb, fp_disturb: the disturbances of the module docstring (floats).
    down_ratio: input / output resolution.
  Returns:
    pre_hm [Hi,Wi,1] f32 in [0, 1]; pre_centers [O,2] f32 output-map pixels (zero for objects
    that are not drawn, see `pre_box_valid`).
  """
  _check(pre_boxes, trans_input, 'render_pre_hm')
  bbox, ok = map_boxes(pre_boxes.bbox, trans_input, input_hw)
  valid = ok & pre_boxes.mask  # == pre_box_valid(...)
  o = bbox.shape[0]
  wh = jnp.stack([bbox[:, 2] - bbox[:, 0], bbox[:, 3] - bbox[:, 1]], -1)
  radius = _radius(bbox)
  ct0 = _centre(bbox)
  k_jit, k_lost, k_fp, k_fpjit = jax.random.split(rng, 4)
  ct = ct0 + jax.random.normal(k_jit, (o, 2)) * hm_disturb * wh
  lost = jax.random.uniform(k_lost, (o,)) < lost_disturb
  conf = jnp.where(lost, 0.0, 1.0)
  fp = (jax.random.uniform(k_fp, (o,)) < fp_disturb) & valid
  ct_fp = ct0 + jax.random.normal(k_fpjit, (o, 2)) * _FP_JITTER * wh
  centers = jnp.trunc(jnp.concatenate([ct, ct_fp], 0))  # astype(int32): toward zero
  pre_hm = geometry.splat_gaussians(
      input_hw, centers, jnp.concatenate([radius, radius]), jnp.concatenate([conf, conf]),
      jnp.concatenate([valid, fp]))
  pre_centers = jnp.where(lost[:, None], ct, ct0) / down_ratio
  return pre_hm, jnp.where(valid[:, None], pre_centers, 0.0)


def rot_bins(alpha):
  """CenterNet's 2-bin rotation targets from alpha [O] -> rotbin [O,2] i32, rotres [O,2].

  Bin 1 (centre -pi/2) holds alpha < pi/6 or alpha > 5pi/6; bin 2 (centre +pi/2) holds
  alpha > -pi/6 or alpha < -5pi/6; the bins overlap. rotres is alpha - centre (0 outside a bin).
  """
  in1 = (alpha < math.pi / 6) | (alpha > 5 * math.pi / 6)
  in2 = (alpha > -math.pi / 6) | (alpha < -5 * math.pi / 6)
  rotbin = jnp.stack([in1, in2], -1).astype(jnp.int32)
  rotres = jnp.stack([jnp.where(in1, alpha + 0.5 * math.pi, 0.0),
                      jnp.where(in2, alpha - 0.5 * math.pi, 0.0)], -1)
  return rotbin, rotres


def build_targets(boxes: types.Boxes, pre_boxes: types.Boxes, pre_centers, trans_output,
                  aug_scale, output_hw, num_classes: int) -> types.Targets:
  """The output-map targets of one image (CenterFusion `_add_instance`).

  Args:
    boxes: Boxes [O] of this frame (full-res). pre_boxes: Boxes [O'] of the previous frame; its
      `mask` selects the objects that can be tracking targets (pass `pre_box_valid(...)` as the
      mask to exclude those render_pre_hm did not draw). pre_centers: [O',2] output-map pixels.
    trans_output: [2,3] full-res -> output. aug_scale: [] depth scale. output_hw: (Ho, Wo)
      static. num_classes: heatmap channels.
  Returns: types.Targets with hm [Ho,Wo,C] and per-object fields of length O.
  """
  _check(boxes, trans_output, 'build_targets')
  _check(pre_boxes, trans_output, 'build_targets (pre_boxes)')
  ho, wo = output_hw
  bbox, ok = map_boxes(boxes.bbox, trans_output, output_hw)
  valid = ok & boxes.mask
  vf = valid.astype(jnp.float32)
  ct = _centre(bbox)
  ct_int = jnp.trunc(ct)
  radius = _radius(bbox)
  cls = jnp.where(valid, boxes.cls, 0)

  hm = geometry.splat_gaussians(output_hw, ct_int, radius, jnp.ones_like(radius), valid, cls,
                                num_classes)

  ind = jnp.where(valid, ct_int[:, 1] * wo + ct_int[:, 0], 0).astype(jnp.int32)
  keep = lambda x: jnp.where(valid.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0)
  wh = jnp.stack([bbox[:, 2] - bbox[:, 0], bbox[:, 3] - bbox[:, 1]], -1)
  amodal = geometry.affine_transform(boxes.center, trans_output)
  rotbin, rotres = rot_bins(boxes.alpha)

  # Tracking: the first previous object with the same track id (CenterTrack's list.index).
  same = ((boxes.track_id[:, None] == pre_boxes.track_id[None, :]) & pre_boxes.mask[None, :]
          & (boxes.track_id[:, None] >= 0))
  has_pre = same.any(1) & valid
  pre_ct = pre_centers[jnp.argmax(same, axis=1)]

  vel_ok = valid & boxes.velocity_mask & jnp.all(jnp.isfinite(boxes.velocity), -1)
  att_ok = valid & (boxes.attribute >= 0)
  lo_hi = jnp.asarray(_ATT_RANGE)[jnp.clip(cls, 0, len(_ATT_RANGE) - 1)]
  slots = jnp.arange(_NUM_ATTRIBUTES)
  att_mask = (slots >= lo_hi[:, :1]) & (slots < lo_hi[:, 1:]) & att_ok[:, None]
  att = jax.nn.one_hot(boxes.attribute, _NUM_ATTRIBUTES) * att_ok[:, None]

  return types.Targets(
      hm=hm, ind=ind, cls=cls, mask=vf,
      reg=keep(ct - ct_int), wh=keep(wh),
      dep=keep(boxes.depth[:, None] * aug_scale), dim=keep(boxes.dim),
      amodel_offset=keep(amodal - ct_int),
      rotbin=keep(rotbin), rotres=keep(rotres),
      tracking=jnp.where(has_pre[:, None], pre_ct - ct_int, 0.0),
      tracking_mask=has_pre.astype(jnp.float32),
      velocity=jnp.where(vel_ok[:, None], boxes.velocity, 0.0),
      velocity_mask=vel_ok.astype(jnp.float32),
      nuscenes_att=att, nuscenes_att_mask=att_mask.astype(jnp.float32))


def make_train_inputs(batch: types.Batch, rng, cfg):
  """pre_hm [B,Hi,Wi,1] and Targets [B,...] for a batch of training examples.

  Args:
    batch: types.Batch with a leading batch axis B. rng: a PRNG key (split per example).
    cfg: the experiment ConfigDict; reads cfg.data.{input_w, input_h, down_ratio, num_classes}
      and cfg.data.aug.{hm_disturb, lost_disturb, fp_disturb}.
  """
  d, a = cfg.data, cfg.data.aug
  if d.input_h % d.down_ratio or d.input_w % d.down_ratio:
    raise ValueError(f'cfg.data: input_h={d.input_h} and input_w={d.input_w} must be multiples '
                     f'of down_ratio={d.down_ratio}')
  input_hw = (d.input_h, d.input_w)
  output_hw = (d.input_h // d.down_ratio, d.input_w // d.down_ratio)

  def one(frame, boxes, pre_boxes, aug_scale, key):
    pre_hm, pre_centers = render_pre_hm(
        pre_boxes, frame.trans_input, input_hw, key, a.hm_disturb, a.lost_disturb,
        a.fp_disturb, d.down_ratio)
    drawn = pre_boxes.replace(mask=pre_box_valid(pre_boxes, frame.trans_input, input_hw))
    targets = build_targets(boxes, drawn, pre_centers, frame.trans_output, aug_scale,
                            output_hw, d.num_classes)
    return pre_hm, targets

  keys = jax.random.split(rng, batch.aug_scale.shape[0])
  return jax.vmap(one)(batch.frame, batch.boxes, batch.pre_boxes, batch.aug_scale, keys)
