"""CenterFusion's training losses (CenterNet focal loss and masked regressions), as pure jnp.

The network's dense head outputs ([B,Ho,Wo,C], raw) are compared with `types.Targets`: the
heatmap densely with the CornerNet focal loss, every other head only at the objects' peaks,
gathered at `Targets.ind` (the flat index y * Wo + x of each object's integer centre):

* hm: focal loss (alpha 2, beta 4) on clamp(sigmoid(x), 1e-4, 1 - 1e-4), normalised by the
  number of objects (only the negative part when there is none).
* reg, wh, tracking, dim, amodel_offset, velocity: masked L1, sum |pred*m - gt*m| / (sum m + 1e-4)
  with a per-channel mask m, so the normaliser counts valid elements.
* dep, dep_sec: the same L1 on the metric depth 1 / (sigmoid(x) + 1e-6) - 1.
* rot, rot_sec: the 2-bin loss, cross-entropy on each bin's pair of logits plus smooth-L1 on
  (sin, cos) of the in-bin residual, averaged over the objects of that bin. `rot_ce_masked`
  picks the cross-entropy normalisation: True = CenterFusion HEAD (PR #64) averages it over the
  valid objects; False = the published models (and CenterTrack) average over all B*O slots, the
  empty ones having their logits zeroed (a constant log 2, no gradient).
* nuscenes_att: BCE-with-logits over the masked attribute slots / (sum mask + 1e-4).

`total_loss` weighs them with cfg.loss; a head whose weight is 0 or that the network does not
output is left out entirely. All sums run over the whole batch, as in the reference.
"""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import optax

from cftrack_jax.core import types

_EPS = 1e-4
# Heads trained with the masked L1 and the name of their mask in Targets ('mask' = object mask).
_L1_HEADS = {'reg': 'mask', 'wh': 'mask', 'tracking': 'tracking_mask', 'dim': 'mask',
             'amodel_offset': 'mask', 'velocity': 'velocity_mask'}
LOSS_NAMES = ('hm', 'reg', 'wh', 'tracking', 'dep', 'dep_sec', 'dim', 'rot', 'rot_sec',
              'amodel_offset', 'velocity', 'nuscenes_att')


def gather(feat, ind):
  """Head values at flat output-map indices: feat [B,Ho,Wo,C], ind [B,O] -> [B,O,C]."""
  b, _, _, c = feat.shape
  return jnp.take_along_axis(feat.reshape(b, -1, c), ind[..., None], axis=1)


def output_depth(x):
  """The metric depth of the raw dep / dep_sec head: 1 / (sigmoid(x) + 1e-6) - 1."""
  return 1.0 / (jax.nn.sigmoid(x) + 1e-6) - 1.0


def focal_loss(hm_logits, hm, ind, cls, mask):
  """CornerNet focal loss (CenterNet FastFocalLoss).

  Args:
    hm_logits: [B,Ho,Wo,C] raw. hm: [B,Ho,Wo,C] target Gaussians. ind, cls: [B,O] i32.
    mask: [B,O] f32.
  Returns: [] -(pos + neg) / num_pos, or -neg when there is no object.
  """
  p = jnp.clip(jax.nn.sigmoid(hm_logits), _EPS, 1 - _EPS)
  neg = jnp.sum(jnp.log(1 - p) * p ** 2 * (1 - hm) ** 4)
  p_pos = jnp.take_along_axis(gather(p, ind), cls[..., None], axis=-1)[..., 0]
  pos = jnp.sum(jnp.log(p_pos) * (1 - p_pos) ** 2 * mask)
  num_pos = jnp.sum(mask)
  return jnp.where(num_pos > 0, -(pos + neg) / jnp.maximum(num_pos, 1.0), -neg)


def reg_l1_loss(pred, target, mask):
  """Masked L1, sum |pred*m - gt*m| / (sum m + 1e-4).

  pred, target: [B,O,C]; mask: [B,O] (broadcast over the channels) or [B,O,C].
  """
  if mask.ndim == pred.ndim - 1:
    mask = jnp.broadcast_to(mask[..., None], pred.shape)
  return jnp.sum(jnp.abs(pred * mask - target * mask)) / (jnp.sum(mask) + _EPS)


def _smooth_l1(x):
  ax = jnp.abs(x)
  return jnp.where(ax < 1.0, 0.5 * x * x, ax - 0.5)


def rot_loss(pred, rotbin, rotres, mask, ce_masked: bool):
  """CenterNet's 2-bin rotation loss.

  Args:
    pred: [B,O,8] (bin1 logits 0:2, bin1 sin, cos, bin2 logits 4:6, bin2 sin, cos).
    rotbin: [B,O,2] i32; rotres: [B,O,2]; mask: [B,O] f32.
    ce_masked: average the cross-entropy over the valid objects (True) or all slots (False).
  """
  mask = mask.reshape(-1)
  pred = pred.reshape(-1, 8)
  rotbin = rotbin.reshape(-1, 2)
  rotres = rotres.reshape(-1, 2)
  total = 0.0
  for j in range(2):
    logits = pred[:, 4 * j:4 * j + 2]
    if ce_masked:
      ce = optax.softmax_cross_entropy_with_integer_labels(logits, rotbin[:, j])
      total += jnp.sum(ce * mask) / jnp.maximum(jnp.sum(mask), 1.0)
    else:
      ce = optax.softmax_cross_entropy_with_integer_labels(logits * mask[:, None], rotbin[:, j])
      total += jnp.mean(ce)
    sel = rotbin[:, j].astype(jnp.float32)
    res = (_smooth_l1(pred[:, 4 * j + 2] - jnp.sin(rotres[:, j]))
           + _smooth_l1(pred[:, 4 * j + 3] - jnp.cos(rotres[:, j])))
    total += jnp.sum(res * sel) / jnp.maximum(jnp.sum(sel), 1.0)
  return total


def att_loss(pred_logits, target, mask):
  """BCE-with-logits over the masked slots: pred, target, mask [B,O,8] -> sum / (sum m + 1e-4)."""
  bce = optax.sigmoid_binary_cross_entropy(pred_logits, target)
  return jnp.sum(bce * mask) / (jnp.sum(mask) + _EPS)


def loss_terms(outputs: Mapping[str, jax.Array], targets: types.Targets,
               rot_ce_masked: bool = False) -> dict[str, jax.Array]:
  """Unweighted loss of every head present in outputs ([B,Ho,Wo,C] raw; or unbatched)."""
  if targets.hm.ndim == 3:  # one image: add the batch axis
    outputs = {k: v[None] for k, v in outputs.items()}
    targets = jax.tree.map(lambda x: x[None], targets)
  t = targets
  terms = {}
  if 'hm' in outputs:
    terms['hm'] = focal_loss(outputs['hm'], t.hm, t.ind, t.cls, t.mask)
  for head, mask_name in _L1_HEADS.items():
    if head in outputs:
      terms[head] = reg_l1_loss(gather(outputs[head], t.ind), getattr(t, head),
                                getattr(t, mask_name))
  for head in ('dep', 'dep_sec'):
    if head in outputs:
      terms[head] = reg_l1_loss(output_depth(gather(outputs[head], t.ind)), t.dep, t.mask)
  for head in ('rot', 'rot_sec'):
    if head in outputs:
      terms[head] = rot_loss(gather(outputs[head], t.ind), t.rotbin, t.rotres, t.mask,
                             rot_ce_masked)
  if 'nuscenes_att' in outputs:
    terms['nuscenes_att'] = att_loss(gather(outputs['nuscenes_att'], t.ind), t.nuscenes_att,
                                     t.nuscenes_att_mask)
  return terms


def total_loss(outputs: Mapping[str, jax.Array], targets: types.Targets, loss_cfg):
  """Weighted sum of the head losses.

  Args:
    outputs: raw head outputs, each [B,Ho,Wo,C]. targets: Targets with a leading B.
    loss_cfg: cfg.loss (a weight per name in LOSS_NAMES, and rot_ce_masked).
  Returns: (total [], {name: unweighted term []} for every head with a non-zero weight).
  """
  weights = {k: float(loss_cfg[k]) for k in LOSS_NAMES if float(loss_cfg.get(k, 0.0)) != 0.0}
  active = {k: v for k, v in outputs.items() if k in weights}
  terms = loss_terms(active, targets, bool(loss_cfg.get('rot_ce_masked', False)))
  total = sum((weights[k] * v for k, v in terms.items()), jnp.zeros((), jnp.float32))
  return total, terms
