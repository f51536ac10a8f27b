"""The association loss: training alpha, beta, delta and the heads through the soft association.

A training example already holds a frame pair (CenterTrack's previous image and its ground
truth, `Batch.pre_boxes`). Each current object is a detection as the tracker would see it, made
of the network's own outputs at the object's peak: where it was one frame ago (the peak plus the
predicted displacement `tracking`), its predicted depth (`dep`) and velocity (`velocity`). The
previous frame's objects are the tracks, at their ground truth. The row softmin of
`association.soft_match` over the cost alpha |dp|^2 + beta dd^2 + delta |dv|^2 (temperature 1,
a learned dustbin cost for the objects without a previous sighting) gives each detection a
distribution over the tracks, and the loss is its cross-entropy against the true identities.

Units are the tracker's: positions are converted from the augmented output map back to
full-resolution pixels (the affine's scale), depth to metres (the scale augmentation undone), so
the learned weights are the px^-2, m^-2 and (m/s)^-2 that `cftrack track` uses. At the optimum
the softmin is the posterior over candidates, i.e. alpha = 1 / (2 s_p^2) and so on for the
errors' per-axis variances (eval/learn_association.py checks that on controlled data).

The weights live in the params as `params['association']['log_weights']` = [log alpha,
log beta, log delta, dustbin cost], trained with everything else when cfg.loss.association > 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cftrack_jax import association
from cftrack_jax import losses
from cftrack_jax import types
from cftrack_jax.data import targets as targets_lib

PARAMS_KEY = 'association'


def init_log_weights(track_cfg) -> jax.Array:
  """[4] initial log alpha, log beta, log delta, dustbin cost from cfg.track (a zero weight
  starts at 1e-3 of alpha, so that it can grow)."""
  alpha = float(track_cfg.alpha)
  floor = 1e-3 * alpha
  w = [alpha, max(float(track_cfg.beta), floor), max(float(track_cfg.delta), floor)]
  return jnp.asarray(np.log(w).tolist() + [5.0], jnp.float32)


def weights(log_weights) -> dict[str, jax.Array]:
  """{'alpha', 'beta', 'delta', 'unmatched_cost'} of log_weights [4]."""
  return {'alpha': jnp.exp(log_weights[0]), 'beta': jnp.exp(log_weights[1]),
          'delta': jnp.exp(log_weights[2]), 'unmatched_cost': log_weights[3]}


def _one(log_w, outputs, t: types.Targets, boxes: types.Boxes, pre_boxes: types.Boxes,
         trans_input, aug_scale, pre_dt, input_hw, down_ratio: int):
  """(summed log-likelihood [], rows []) of one example; outputs {name: [Ho,Wo,C]}.

  Positions are in the frame of the tracking target: a detection was at its integer peak plus
  the predicted displacement, a track at its box centre as render_pre_hm places it (input
  pixels / down_ratio), both divided by the affine's scale into full-resolution pixels.
  """
  wo = input_hw[1] // down_ratio
  scale = jnp.abs(trans_input[0, 0]) / down_ratio         # output px per full-res px
  ct_int = jnp.stack([t.ind % wo, t.ind // wo], -1).astype(jnp.float32)
  at = lambda name: losses.gather(outputs[name][None], t.ind[None])[0]      # [O,C]
  prev = (ct_int + at('tracking')) / scale
  depth_head = 'dep_sec' if 'dep_sec' in outputs else 'dep'
  depth = losses.output_depth(at(depth_head)[:, 0]) / aug_scale
  vel = at('velocity')
  dets = association.Slots(
      x=prev[:, 0], y=prev[:, 1], depth=depth, vx=vel[:, 0], vy=vel[:, 1], vz=vel[:, 2],
      area=jnp.zeros_like(depth), cls=t.cls, valid=t.mask > 0)
  bbox, ok = targets_lib.map_boxes(pre_boxes.bbox, trans_input, input_hw)
  pre_ct = jnp.stack([(bbox[:, 0] + bbox[:, 2]) / 2, (bbox[:, 1] + bbox[:, 3]) / 2], -1)
  pre_ct = pre_ct / down_ratio / scale
  known = pre_boxes.velocity_mask & jnp.all(jnp.isfinite(pre_boxes.velocity), -1)
  pv = jnp.where(known[:, None], pre_boxes.velocity, 0.0)
  tracks = association.Slots(          # depth moved by vz * dt, as the tracker does
      x=pre_ct[:, 0], y=pre_ct[:, 1], depth=pre_boxes.depth + pv[:, 2] * pre_dt,
      vx=pv[:, 0], vy=pv[:, 1],
      vz=pv[:, 2], area=jnp.zeros_like(pre_boxes.depth), cls=pre_boxes.cls,
      valid=ok & pre_boxes.mask)
  w = weights(log_w)
  costs = association.pair_costs(
      jax.tree.map(lambda x: x[:, None], dets), jax.tree.map(lambda x: x[None, :], tracks),
      w['alpha'], w['beta'], w['delta'], gate='radius', radius=jnp.inf)
  p = association.soft_match(costs, 1.0, w['unmatched_cost'], method='softmin')  # [O, O'+1]
  same = ((boxes.track_id[:, None] == pre_boxes.track_id[None, :]) & tracks.valid[None, :]
          & (boxes.track_id[:, None] >= 0))
  target = jnp.where(same.any(1), jnp.argmax(same, axis=1), same.shape[1])
  ll = jnp.log(jnp.take_along_axis(p, target[:, None], axis=1)[:, 0] + 1e-12)
  return jnp.sum(jnp.where(dets.valid, ll, 0.0)), jnp.sum(dets.valid)


def association_loss(log_weights, outputs, targets: types.Targets, batch: types.Batch,
                     input_hw, down_ratio: int) -> jax.Array:
  """[] mean cross-entropy over the batch's objects.

  log_weights: [4] (see `weights`); outputs: {name: [B,Ho,Wo,C]} raw heads (tracking, a depth
  head and velocity are read); targets: Targets [B,...] of `batch`; input_hw: (Hi, Wi).
  The tracks' depths are moved by their velocity over batch.pre_dt (0 when it is None).
  """
  one = lambda *a: _one(*a, input_hw, down_ratio)
  pre_dt = batch.pre_dt if batch.pre_dt is not None else jnp.zeros_like(batch.aug_scale)
  ll, n = jax.vmap(one, in_axes=(None, 0, 0, 0, 0, 0, 0, 0))(
      log_weights, outputs, targets, batch.boxes, batch.pre_boxes, batch.frame.trans_input,
      batch.aug_scale, pre_dt)
  return -jnp.sum(ll) / jnp.maximum(jnp.sum(n), 1)
