"""Each loss term on tiny tensors, against hand-computed numbers or direct NumPy formulas."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cftrack_jax.configs import paper_nuscenes
from cftrack_jax.core import types
from cftrack_jax.model import losses

LOG2 = math.log(2.0)


def tiny_targets(**kw) -> types.Targets:
  """Targets of one image on a 1x2 map with C classes and O = 2 slots (slot 1 empty)."""
  o = 2
  t = dict(hm=np.zeros((1, 1, 2, 1), np.float32), ind=np.zeros((1, o), np.int32),
           cls=np.zeros((1, o), np.int32), mask=np.array([[1.0, 0.0]], np.float32),
           reg=np.zeros((1, o, 2), np.float32), wh=np.zeros((1, o, 2), np.float32),
           dep=np.zeros((1, o, 1), np.float32), dim=np.zeros((1, o, 3), np.float32),
           amodel_offset=np.zeros((1, o, 2), np.float32),
           rotbin=np.zeros((1, o, 2), np.int32), rotres=np.zeros((1, o, 2), np.float32),
           tracking=np.zeros((1, o, 2), np.float32), tracking_mask=np.zeros((1, o), np.float32),
           velocity=np.zeros((1, o, 3), np.float32), velocity_mask=np.zeros((1, o), np.float32),
           nuscenes_att=np.zeros((1, o, 8), np.float32),
           nuscenes_att_mask=np.zeros((1, o, 8), np.float32))
  t.update(kw)
  return types.Targets(**t)


@pytest.fixture(scope='module')
def terms_fn():
  return jax.jit(losses.loss_terms, static_argnames='rot_ce_masked')


def test_focal_loss_hand_computed():
  # p = sigmoid(0) = 0.5 at both pixels; the object sits at pixel 0 (gt 1), pixel 1 has gt 0.5.
  logits = jnp.zeros((1, 1, 2, 1))
  hm = jnp.array([1.0, 0.5]).reshape(1, 1, 2, 1)
  ind, cls = jnp.array([[0, 0]]), jnp.array([[0, 0]])
  # pos = log(.5) * .5^2; neg = log(.5) * .5^2 * (1 - .5)^4 at pixel 1 (pixel 0: (1-1)^4 = 0).
  want = LOG2 * 0.25 + LOG2 * 0.25 * 0.0625
  got = losses.focal_loss(logits, hm, ind, cls, jnp.array([[1.0, 0.0]]))
  np.testing.assert_allclose(float(got), want, rtol=1e-5)
  # Two objects: the positive part doubles, the sum is halved.
  got2 = losses.focal_loss(logits, hm, ind, cls, jnp.array([[1.0, 1.0]]))
  np.testing.assert_allclose(float(got2), (2 * LOG2 * 0.25 + LOG2 * 0.25 * 0.0625) / 2,
                             rtol=1e-5)


def test_focal_loss_without_objects_is_the_negative_part():
  logits = jnp.array([0.0, 2.0]).reshape(1, 1, 2, 1)
  hm = jnp.array([0.0, 0.5]).reshape(1, 1, 2, 1)
  p = 1 / (1 + np.exp(-np.array([0.0, 2.0])))
  want = -np.sum(np.log(1 - p) * p ** 2 * (1 - np.array([0.0, 0.5])) ** 4)
  got = losses.focal_loss(logits, hm, jnp.zeros((1, 2), jnp.int32), jnp.zeros((1, 2), jnp.int32),
                          jnp.zeros((1, 2)))
  np.testing.assert_allclose(float(got), want, rtol=1e-5)
  # The clamp: a saturated logit costs log(1e-4), not inf.
  sat = losses.focal_loss(jnp.full((1, 1, 1, 1), 50.0), jnp.zeros((1, 1, 1, 1)),
                          jnp.zeros((1, 1), jnp.int32), jnp.zeros((1, 1), jnp.int32),
                          jnp.zeros((1, 1)))
  np.testing.assert_allclose(float(sat), -math.log(1e-4) * (1 - 1e-4) ** 2, rtol=1e-4)


def test_reg_l1_uses_per_channel_masks(terms_fn):
  # Map 1x2, object 0 at pixel 1. reg: pred (0.3, 0.9) vs gt (0.5, 0.5): |.2| + |.4| over 2 + 1e-4.
  reg = np.zeros((1, 1, 2, 2), np.float32)
  reg[0, 0, 1] = [0.3, 0.9]
  vel = np.zeros((1, 1, 2, 3), np.float32)
  vel[0, 0, 1] = [1.0, 2.0, 3.0]
  t = tiny_targets(ind=np.array([[1, 0]], np.int32),
                   reg=np.array([[[0.5, 0.5], [9.0, 9.0]]], np.float32),
                   velocity=np.array([[[0.0, 0.0, 0.0], [7.0, 7.0, 7.0]]], np.float32),
                   velocity_mask=np.array([[1.0, 0.0]], np.float32))
  got = terms_fn({'reg': jnp.asarray(reg), 'velocity': jnp.asarray(vel)}, t)
  np.testing.assert_allclose(float(got['reg']), 0.6 / (2 + 1e-4), rtol=1e-5)
  np.testing.assert_allclose(float(got['velocity']), 6.0 / (3 + 1e-4), rtol=1e-5)
  # A [B,O,C] mask is used as is.
  direct = losses.reg_l1_loss(jnp.array([[[1.0, 2.0]]]), jnp.array([[[0.0, 0.0]]]),
                              jnp.array([[[0.0, 1.0]]]))
  np.testing.assert_allclose(float(direct), 2.0 / (1 + 1e-4), rtol=1e-5)


def test_depth_loss_on_the_transformed_output(terms_fn):
  # raw 0 -> sigmoid 0.5 -> depth 1 / (0.5 + 1e-6) - 1; target 3 (already times aug_scale).
  t = tiny_targets(dep=np.array([[[3.0], [5.0]]], np.float32))
  got = terms_fn({'dep': jnp.zeros((1, 1, 2, 1)), 'dep_sec': jnp.full((1, 1, 2, 1), 1.0)}, t)
  d0 = 1 / (0.5 + 1e-6) - 1
  np.testing.assert_allclose(float(got['dep']), (3 - d0) / (1 + 1e-4), rtol=1e-5)
  d1 = 1 / (1 / (1 + math.exp(-1.0)) + 1e-6) - 1
  np.testing.assert_allclose(float(got['dep_sec']), (3 - d1) / (1 + 1e-4), rtol=1e-5)


def _rot_case():
  # One object with alpha = 0: in bin 1 (res +pi/2) and bin 2 (res -pi/2). Slot 1 is empty.
  rot = np.zeros((1, 1, 2, 8), np.float32)
  rot[0, 0, 0] = [0.0, 2.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
  rot[0, 0, 1] = [5.0, -5.0, 3.0, 3.0, 5.0, -5.0, 3.0, 3.0]  # the empty slot's pixel
  t = tiny_targets(ind=np.array([[0, 1]], np.int32),
                   rotbin=np.array([[[1, 1], [0, 0]]], np.int32),
                   rotres=np.array([[[math.pi / 2, -math.pi / 2], [0, 0]]], np.float32))
  ce1 = math.log(1 + math.exp(-2.0))          # logits (0, 2), label 1
  ce2 = math.log(1 + math.exp(1.0))           # logits (1, 0), label 1
  # sin/cos predicted 0: bin 1 |0 - sin(pi/2)| = 1 -> smooth-L1 0.5, cos(pi/2) = 0 -> 0;
  # bin 2 alike.
  res = 0.5 + 0.5
  return rot, t, ce1, ce2, res


def test_rot_loss_masked_ce(terms_fn):
  rot, t, ce1, ce2, res = _rot_case()
  got = terms_fn({'rot': jnp.asarray(rot)}, t, rot_ce_masked=True)
  np.testing.assert_allclose(float(got['rot']), ce1 + ce2 + res, rtol=1e-5)


def test_rot_loss_published_ce_averages_all_slots(terms_fn):
  rot, t, ce1, ce2, res = _rot_case()
  got = terms_fn({'rot_sec': jnp.asarray(rot)}, t, rot_ce_masked=False)
  # The empty slot's logits are zeroed: log 2 per bin, the mean runs over both slots.
  np.testing.assert_allclose(float(got['rot_sec']), (ce1 + LOG2) / 2 + (ce2 + LOG2) / 2 + res,
                             rtol=1e-5)


def test_attribute_bce_over_masked_slots(terms_fn):
  att = np.zeros((1, 1, 2, 8), np.float32)
  att[0, 0, 0, :] = [0, 0, 0, 0, 0, 2.0, -1.0, 0.0]
  att_t = np.zeros((1, 2, 8), np.float32)
  att_t[0, 0, 5] = 1
  att_m = np.zeros((1, 2, 8), np.float32)
  att_m[0, 0, 5:8] = 1
  t = tiny_targets(nuscenes_att=att_t, nuscenes_att_mask=att_m)
  got = terms_fn({'nuscenes_att': jnp.asarray(att)}, t)
  # slot 5: label 1, logit 2: log(1 + e^-2); slot 6: label 0, logit -1: log(1 + e^-1);
  # slot 7: log 2.
  want = (math.log(1 + math.exp(-2)) + math.log(1 + math.exp(-1)) + LOG2) / (3 + 1e-4)
  np.testing.assert_allclose(float(got['nuscenes_att']), want, rtol=1e-5)


def test_total_loss_weights_and_drops_zero_weight_heads():
  rng = np.random.default_rng(0)
  outputs = {name: jnp.asarray(rng.normal(size=(1, 1, 2, c)).astype(np.float32))
             for name, c in [('hm', 1), ('reg', 2), ('wh', 2), ('tracking', 2), ('dep', 1),
                             ('rot', 8), ('dim', 3), ('amodel_offset', 2)]}
  t = tiny_targets(hm=np.array([1.0, 0.2], np.float32).reshape(1, 1, 2, 1),
                   reg=np.full((1, 2, 2), 0.3, np.float32), wh=np.full((1, 2, 2), 4.0, np.float32),
                   dim=np.full((1, 2, 3), 1.5, np.float32), dep=np.full((1, 2, 1), 9.0, np.float32),
                   rotbin=np.array([[[1, 0], [0, 0]]], np.int32),
                   tracking_mask=np.array([[1.0, 0.0]], np.float32),
                   tracking=np.full((1, 2, 2), -1.0, np.float32))
  cfg = paper_nuscenes.get_config().loss
  cfg.tracking = 0.0
  total, terms = jax.jit(lambda o, t: losses.total_loss(o, t, cfg))(outputs, t)
  assert 'tracking' not in terms
  assert set(terms) == {'hm', 'reg', 'wh', 'dep', 'rot', 'dim', 'amodel_offset'}
  want = sum(float(cfg[k]) * float(v) for k, v in terms.items())
  np.testing.assert_allclose(float(total), want, rtol=1e-5)
  assert float(cfg.wh) == 0.1
  # The terms equal the individual losses (wh checked against a direct formula).
  wh_pred = np.asarray(outputs['wh'])[0, 0, 0]
  np.testing.assert_allclose(float(terms['wh']), np.abs(wh_pred - 4.0).sum() / (2 + 1e-4),
                             rtol=1e-5)
  # Gradients exist and are finite.
  grads = jax.jit(jax.grad(lambda o: losses.total_loss(o, t, cfg)[0]))(outputs)
  assert all(np.isfinite(np.asarray(g)).all() for g in grads.values())
  assert not np.asarray(grads['tracking']).any()


def test_unbatched_inputs_equal_batch_of_one(terms_fn):
  t = tiny_targets(wh=np.full((1, 2, 2), 2.0, np.float32))
  out = {'wh': jnp.ones((1, 1, 2, 2)), 'hm': jnp.zeros((1, 1, 2, 1))}
  batched = terms_fn(out, t)
  single = losses.loss_terms({k: v[0] for k, v in out.items()}, jax.tree.map(lambda x: x[0], t))
  for k in batched:
    np.testing.assert_allclose(float(single[k]), float(batched[k]), rtol=1e-6)
