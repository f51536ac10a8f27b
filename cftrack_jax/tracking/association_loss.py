"""The association loss: training alpha, beta, delta and the heads through the soft association.

A training example already holds a frame pair (CenterTrack's previous image and its ground
truth, `Batch.pre_boxes`). Each current object is a detection as the tracker would see it, made
of the network's own outputs at the object's peak: where it was one frame ago (the peak plus the
predicted displacement `tracking`), its depth (`dep_sec`, else `dep`) and velocity. The
previous frame's objects are the tracks, at their ground truth. The row softmin of
`association.soft_match` over the cost alpha |dp|^2 + beta dd^2 + delta |dv|^2 (temperature 1,
a learned dustbin cost for the objects without a previous sighting) gives each detection a
distribution over the tracks, and the loss is its cross-entropy against the true identities.

Units are the tracker's: positions are converted from the augmented output map back to
full-resolution pixels (the affine's scale), depth to metres (the scale augmentation undone), so
the learned weights are the px^-2, m^-2 and (m/s)^-2 that `cftrack track` uses. At the optimum
the softmin is the posterior over candidates, i.e. alpha = 1 / (2 s_p^2) and so on for the
errors' per-axis variances (studies/learn_association.py checks that on controlled data).

The weights live in the params as `params['association']['log_weights']` = [log alpha,
log beta, log delta, dustbin cost] / LOG_SCALE, trained with everything else when
cfg.loss.association > 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cftrack_jax.core import types
from cftrack_jax.data import targets as targets_lib
from cftrack_jax.model import losses
from cftrack_jax.tracking import association
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import soft as soft_tracking

PARAMS_KEY = 'association'


# Adam moves a parameter by about the learning rate per step; the weights are stored divided by
# LOG_SCALE so that their logs move LOG_SCALE times faster (0.1 per step at lr 2e-3).
LOG_SCALE = 50.0
ALPHA_INIT = 1e-3     # px^-2: a 22 px error costs half a nat at the start


def init_params(track_cfg) -> jax.Array:
  """[4] the initial parameters (log alpha, log beta, log delta, dustbin cost) / LOG_SCALE.

  alpha starts at ALPHA_INIT; beta and delta keep cfg.track's ratios to alpha, with floors of
  1e-2 m^-2 and 1e-2 (m/s)^-2 so that a zero weight can grow.
  """
  ratio = ALPHA_INIT / float(track_cfg.alpha)
  w = [ALPHA_INIT, max(float(track_cfg.beta) * ratio, 1e-2),
       max(float(track_cfg.delta) * ratio, 1e-2)]
  return jnp.asarray(np.log(w).tolist() + [3.0], jnp.float32) / LOG_SCALE


def weights(params) -> dict[str, jax.Array]:
  """{'alpha', 'beta', 'delta', 'unmatched_cost'} of the parameters [4] (`init_params`)."""
  v = params * LOG_SCALE
  return {'alpha': jnp.exp(v[0]), 'beta': jnp.exp(v[1]), 'delta': jnp.exp(v[2]),
          'unmatched_cost': v[3]}


def peak_detections(outputs, t: types.Targets, boxes: types.Boxes, trans_input, aug_scale,
                    input_hw, down_ratio: int) -> types.Detections:
  """The objects of one example as the tracker would see them: Detections [O] made of the
  network's outputs {name: [Ho,Wo,C]} at each object's integer peak.

  centre: the peak, bbox: the object's box as the targets map it, both divided by the affine's
  scale into full-resolution pixels of the augmented image; tracking: the predicted
  displacement (same units); depth (`dep_sec`, else `dep`) with the scale augmentation undone;
  velocity; class, valid from the targets; score 1; location 0 (unused without propagation).
  """
  wo = input_hw[1] // down_ratio
  scale = jnp.abs(trans_input[0, 0]) / down_ratio         # output px per full-res px
  ct_int = jnp.stack([t.ind % wo, t.ind // wo], -1).astype(jnp.float32)
  at = lambda name: losses.gather(outputs[name][None], t.ind[None])[0]      # [O,C]
  depth_head = 'dep_sec' if 'dep_sec' in outputs else 'dep'
  depth = losses.output_depth(at(depth_head)[:, 0]) / aug_scale
  bbox, _ = targets_lib.map_boxes(boxes.bbox, trans_input, input_hw)
  o = depth.shape[0]
  return types.Detections(
      score=jnp.ones((o,)), cls=t.cls, center=ct_int / scale,
      bbox=bbox / down_ratio / scale, tracking=at('tracking') / scale, depth=depth,
      dim=jnp.ones((o, 3)), rot_y=jnp.zeros((o,)), velocity=at('velocity'),
      attribute=jnp.full((o,), -1, jnp.int32), location=jnp.zeros((o, 3)), valid=t.mask > 0)


def _one(params, outputs, t: types.Targets, boxes: types.Boxes, pre_boxes: types.Boxes,
         trans_input, aug_scale, pre_dt, input_hw, down_ratio: int):
  """(summed log-likelihood [], rows []) of one example; outputs {name: [Ho,Wo,C]}.

  Positions are in the frame of the tracking target: a detection was at its integer peak plus
  the predicted displacement (`peak_detections`), a track at its box centre as render_pre_hm
  places it (input pixels / down_ratio), both divided by the affine's scale into
  full-resolution pixels.
  """
  scale = jnp.abs(trans_input[0, 0]) / down_ratio         # output px per full-res px
  dets = association.detection_inputs(peak_detections(outputs, t, boxes, trans_input, aug_scale,
                                                     input_hw, down_ratio))
  bbox, ok = targets_lib.map_boxes(pre_boxes.bbox, trans_input, input_hw)
  pre_ct = jnp.stack([(bbox[:, 0] + bbox[:, 2]) / 2, (bbox[:, 1] + bbox[:, 3]) / 2], -1)
  pre_ct = pre_ct / down_ratio / scale
  known = pre_boxes.velocity_mask & jnp.all(jnp.isfinite(pre_boxes.velocity), -1)
  pv = jnp.where(known[:, None], pre_boxes.velocity, 0.0)
  tracks = association.CostInputs(          # depth moved by vz * dt, as the tracker does
      x=pre_ct[:, 0], y=pre_ct[:, 1], depth=pre_boxes.depth + pv[:, 2] * pre_dt,
      vx=pv[:, 0], vy=pv[:, 1],
      vz=pv[:, 2], area=jnp.zeros_like(pre_boxes.depth), cls=pre_boxes.cls,
      valid=ok & pre_boxes.mask)
  w = weights(params)
  costs = association.pair_costs(
      jax.tree.map(lambda x: x[:, None], dets), jax.tree.map(lambda x: x[None, :], tracks),
      w['alpha'], w['beta'], w['delta'], gate='radius', radius=jnp.inf)
  same = ((boxes.track_id[:, None] == pre_boxes.track_id[None, :]) & tracks.valid[None, :]
          & (boxes.track_id[:, None] >= 0))
  target = jnp.where(same.any(1), jnp.argmax(same, axis=1), same.shape[1])
  return match_log_likelihood(costs, target, w['unmatched_cost'], dets.valid)


def match_log_likelihood(costs: association.Costs, target, unmatched_cost, valid):
  """(summed log-likelihood [], rows []) of the true matches under the row softmin.

  costs: Costs [K,M]; target: [K] i32 each row's true column (M = the dustbin, unmatched);
  unmatched_cost: [] the dustbin's cost; valid: [K] bool the rows that count. Temperature 1:
  the weights inside the costs carry the scale.
  """
  log_p = association.soft_match(costs, 1.0, unmatched_cost, method='softmin',
                                 log=True)                                    # [K, M+1]
  ll = jnp.take_along_axis(log_p, target[:, None], axis=1)[:, 0]
  return jnp.sum(jnp.where(valid, ll, 0.0)), jnp.sum(valid)


def association_loss(params, outputs, targets: types.Targets, batch: types.Batch,
                     input_hw, down_ratio: int) -> jax.Array:
  """[] mean cross-entropy over the batch's objects.

  params: [4] the association parameters (`init_params`, `weights`); outputs: {name: [B,Ho,Wo,C]}
  raw heads (tracking, a depth head and velocity are read); targets: Targets [B,...] of `batch`;
  input_hw: (Hi, Wi).
  The tracks' depths are moved by their velocity over batch.pre_dt (0 when it is None).
  """
  one = lambda *a: _one(*a, input_hw, down_ratio)
  pre_dt = batch.pre_dt if batch.pre_dt is not None else jnp.zeros_like(batch.aug_scale)
  ll, n = jax.vmap(one, in_axes=(None, 0, 0, 0, 0, 0, 0, 0))(
      params, outputs, targets, batch.boxes, batch.pre_boxes, batch.frame.trans_input,
      batch.aug_scale, pre_dt)
  return -jnp.sum(ll) / jnp.maximum(jnp.sum(n), 1)


def clip_loss(params, outputs, targets: types.Targets, batch: types.Batch, input_hw,
              down_ratio: int, track_cfg: camera_tracking.TrackConfig) -> jax.Array:
  """[] the clip loss (soft_tracking.py) of B clips of T frames through the soft tracker.

  outputs: {name: [B*T,Ho,Wo,C]} and targets: Targets [B*T,...] of the flattened clips;
  batch: types.Batch with leaves [B,T,...] (pipeline clips: one augmentation per clip). Each
  frame's detections are its objects at their peaks (`peak_detections`), their instances
  the boxes' track ids; the soft tracker (camera mode, temperature 1, the learned alpha, beta,
  delta and dustbin) runs over each clip from an empty state, and its loss is averaged over
  every frame of every clip.
  """
  b, t = batch.aug_scale.shape
  flat = lambda x: x.reshape((b * t,) + x.shape[2:])
  one = lambda o, tg, bx, tr, s: peak_detections(o, tg, bx, tr, s, input_hw, down_ratio)
  dets = jax.vmap(one)(outputs, targets, jax.tree.map(flat, batch.boxes),
                       flat(batch.frame.trans_input), flat(batch.aug_scale))
  dets = jax.tree.map(lambda x: x.reshape((b, t) + x.shape[1:]), dets)
  inst = jnp.where(batch.boxes.mask, batch.boxes.track_id, -1)
  w = weights(params)
  sw = soft_tracking.SoftWeights(alpha=w['alpha'], beta=w['beta'], delta=w['delta'],
                                 unmatched_cost=w['unmatched_cost'],
                                 temperature=jnp.float32(1.0))
  run = lambda f, d, i: soft_tracking.track_clips(
      sw, f, d, i, soft_tracking.clip_resets(t, t), track_cfg.replace(propagate=False))[1]
  return soft_tracking.clip_loss(jax.vmap(run)(batch.frame, dets, inst))
