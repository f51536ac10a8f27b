"""Decoding: unit cases, and the encode -> decode round trip on real and synthetic boxes.

The round trip writes ground-truth boxes as PERFECT head outputs: hm = logit(target heatmap), and
at each object's `ind` the values the reference decoder inverts (reg, wh, the depth logit, the
2-bin rotation built from the alpha targets, dim, amodel_offset, velocity, attributes). It then
runs the real `decode` (NMS, top-K, gathers, inverse affine, unprojection, alpha -> rot_y) and
compares the 3D boxes with the annotations. Primary dep/rot are filled with wrong values while
dep_sec/rot_sec hold the right ones, so the test also checks that the secondary heads win.

With `amodal_origin='bbox'` (the reference) the decoder adds amodel_offset to the sub-pixel bbox
centre ct_int + reg, while the target is relative to ct_int, so the perfect output is the target
minus reg; with `amodal_origin='peak'` the training target itself is the perfect output.

Objects whose integer centres collide are excluded from the comparison: the regression heads hold
one value per output pixel, so only one of them can be encoded there (the same limit as
CenterNet's training targets, where the later object's values overwrite the earlier one's).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from nuscenes.utils.data_classes import Box
from pyquaternion import Quaternion
import pytest

from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.data import targets as T
from cftrack_jax.model import decode as D
from tests.helpers.annotations import FULL_WH
from tests.helpers.annotations import make_frame
from tests.helpers.annotations import OUTPUT_HW
from tests.helpers.annotations import pad
from tests.helpers.annotations import real_boxes
from tests.helpers.annotations import TRANS_OUT

K = 64


# ----------------------------------------------------------------------------- helpers
def random_scene(seed: int):
  """Random camera-frame boxes with geometrically consistent centre / depth / alpha."""
  rng = np.random.default_rng(seed)
  calib = np.array([[1266.0, 0, 816.0, 0], [0, 1266.0, 491.0, 0], [0, 0, 1, 0]])
  rows = []
  while len(rows) < 20:
    loc = np.array([rng.uniform(-20, 20), rng.uniform(-1, 2.5), rng.uniform(4, 60)])
    center = calib[:, :3] @ loc
    center = center[:2] / center[2]
    size = rng.uniform(20, 300, 2)
    bbox = np.concatenate([center - size / 2, center + size / 2])
    bbox = np.clip(bbox, 0, [FULL_WH[0], FULL_WH[1]] * 2)
    if bbox[2] <= bbox[0] or bbox[3] <= bbox[1]:
      continue
    cls = int(rng.integers(0, 10))
    lo, hi = types.ATTRIBUTE_RANGE[types.DETECTION_CLASSES[cls]]
    rot_y = rng.uniform(-math.pi, math.pi)
    rows.append(dict(
        bbox=bbox, center=center, location=loc, depth=loc[2], dim=rng.uniform(0.3, 8, 3),
        rot_y=rot_y, alpha=float(geometry.rot_y_to_alpha(rot_y, center[0], calib)),
        velocity=rng.normal(0, 4, 3), velocity_mask=True, cls=cls,
        attribute=int(rng.integers(lo, hi)) if hi > lo else -1, track_id=len(rows), mask=True))
  return pad(rows), make_frame(calib)


def logit(p):
  return jnp.log(p) - jnp.log1p(-p)


def perfect_outputs(t: types.Targets, boxes: types.Boxes, amodal_origin: str):
  """Head outputs that decode exactly to the targets, written at each object's ind."""
  ho, wo = OUTPUT_HW
  count = jnp.sum((t.ind[:, None] == t.ind[None, :]) & (t.mask[None, :] > 0), 1)
  sel = (t.mask > 0) & (count == 1)
  idx = jnp.where(sel, t.ind, ho * wo)

  def head(values):
    c = values.shape[-1]
    return jnp.zeros((ho * wo, c)).at[idx].set(values, mode='drop').reshape(ho, wo, c)

  rb, rr = t.rotbin.astype(jnp.float32), t.rotres
  zero = jnp.zeros_like(rb[:, 0])
  rot = jnp.stack([zero, rb[:, 0], jnp.sin(rr[:, 0]), jnp.cos(rr[:, 0]),
                   zero, rb[:, 1], jnp.sin(rr[:, 1]), jnp.cos(rr[:, 1])], -1)
  offset = t.amodel_offset - (t.reg if amodal_origin == 'bbox' else 0.0)
  outputs = dict(
      hm=logit(jnp.clip(t.hm, 1e-6, 1 - 1e-6)), reg=head(t.reg), wh=head(t.wh),
      dim=head(t.dim), amodel_offset=head(offset), tracking=head(t.tracking),
      velocity=head(boxes.velocity), nuscenes_att=head(8.0 * (2 * t.nuscenes_att - 1)),
      dep_sec=head(logit(1 / (t.dep + 1) - 1e-6)), rot_sec=head(rot),
      dep=jnp.zeros((ho, wo, 1)), rot=head(-rot))  # wrong primaries: the secondary must win
  return outputs, sel


@pytest.fixture(scope='module')
def encode_fn():
  def encode(boxes, amodal_origin):
    t = T.build_targets(boxes, boxes, jnp.asarray(boxes.center) * TRANS_OUT[0, 0] + 1.5,
                        TRANS_OUT, 1.0, OUTPUT_HW, 10)
    outputs, sel = perfect_outputs(t, boxes, amodal_origin)
    return t, outputs, sel
  return jax.jit(encode, static_argnames='amodal_origin')


def match(dets: types.Detections, boxes: types.Boxes, sel):
  """For each selected object, the slot with its class and the nearest amodal centre."""
  score, cls, center = map(np.asarray, (dets.score, dets.cls, dets.center))
  out = {}
  for k in np.flatnonzero(np.asarray(sel)):
    cand = np.flatnonzero((score > 0.5) & (cls == int(boxes.cls[k])))
    assert cand.size, f'object {k} not detected'
    d = np.linalg.norm(center[cand] - np.asarray(boxes.center[k]), axis=-1)
    out[k] = int(cand[np.argmin(d)])
  return out


def check_round_trip(boxes, frame, encode_fn, amodal_origin='bbox', tol=1e-3):
  t, outputs, sel = encode_fn(boxes, amodal_origin)
  dets = D.decode(outputs, frame, K, 'paper', amodal_origin)
  n_peaks = len({(int(i), int(c)) for i, c, m in zip(t.ind, t.cls, t.mask) if m})
  assert int(np.sum(np.asarray(dets.score) > 0.5)) == n_peaks
  pairs = match(dets, boxes, sel)
  assert len(pairs) >= 5, 'too few objects survive the collision filter to test anything'
  ks, js = np.array(list(pairs)), np.array(list(pairs.values()))
  g = lambda x: np.asarray(x)[js]
  b = lambda x: np.asarray(x)[ks]
  np.testing.assert_allclose(g(dets.location), b(boxes.location), atol=tol)
  np.testing.assert_allclose(g(dets.depth), b(boxes.depth), atol=tol)
  np.testing.assert_allclose(g(dets.dim), b(boxes.dim), atol=tol)
  yaw_err = np.asarray(geometry.wrap_angle(g(dets.rot_y) - b(boxes.rot_y)))
  np.testing.assert_allclose(yaw_err, 0, atol=tol)
  vm = b(boxes.velocity_mask)
  np.testing.assert_allclose(g(dets.velocity)[vm], b(boxes.velocity)[vm], atol=tol)
  np.testing.assert_allclose(g(dets.center), b(boxes.center), atol=0.05)  # full-res px
  np.testing.assert_array_equal(g(dets.attribute), b(boxes.attribute))
  assert g(dets.valid).all()
  # 2D box: the clipped output-map box, mapped back to full-res.
  out_box, _ = T.map_boxes(jnp.asarray(boxes.bbox), TRANS_OUT, OUTPUT_HW)
  inv = np.asarray(geometry.invert_affine(TRANS_OUT), np.float64)
  want_box = np.asarray(out_box, np.float64).reshape(-1, 2, 2) @ inv[:, :2].T + inv[:, 2]
  np.testing.assert_allclose(g(dets.bbox), want_box.reshape(-1, 4)[ks], atol=0.05)
  # Tracking offsets: output px scaled to full-res px.
  np.testing.assert_allclose(g(dets.tracking), b(t.tracking) / TRANS_OUT[0, 0], atol=0.05)
  return dets, pairs


# ----------------------------------------------------------------------------- round trips
@pytest.fixture(scope='module')
def real_samples(real_nusc):
  scene = real_nusc.scene[0]
  sample = real_nusc.get('sample', scene['first_sample_token'])
  out = []
  for _ in range(3):
    out.append(real_boxes(real_nusc, sample['data']['CAM_FRONT']))
    sample = real_nusc.get('sample', sample['next'])
  return out


def test_round_trip_real_annotations(real_samples, encode_fn):
  for boxes, frame, _ in real_samples:
    check_round_trip(boxes, frame, encode_fn)


def test_round_trip_real_to_global_frame(real_nusc, real_samples, encode_fn):
  boxes, frame, tokens = real_samples[0]
  dets, pairs = check_round_trip(boxes, frame, encode_fn)
  trans, size, quat, vel = map(np.asarray, D.detections_to_global(dets, frame))
  for k, j in pairs.items():
    ref: Box = real_nusc.get_box(tokens[k])
    np.testing.assert_allclose(trans[j], ref.center, atol=5e-3)
    np.testing.assert_allclose(size[j], ref.wlh, atol=1e-3)
    yaw = Quaternion(quat[j]).yaw_pitch_roll[0]
    assert abs(float(geometry.wrap_angle(yaw - ref.orientation.yaw_pitch_roll[0]))) < 5e-3
    v = real_nusc.box_velocity(tokens[k])[:2]
    if np.isfinite(v).all():
      np.testing.assert_allclose(vel[j], v, atol=1e-3)


@pytest.mark.parametrize('seed', [0, 1])
def test_round_trip_random_boxes(encode_fn, seed):
  boxes, frame = random_scene(seed)
  check_round_trip(boxes, frame, encode_fn)


def test_round_trip_peak_origin_uses_the_training_target(encode_fn):
  boxes, frame = random_scene(2)
  check_round_trip(boxes, frame, encode_fn, amodal_origin='peak')
  # The reference decoder applied to the raw training target is biased by reg (<= 1 output px).
  t, outputs, sel = encode_fn(boxes, 'peak')
  dets = D.decode(outputs, frame, K, 'paper', 'bbox')
  pairs = match(dets, boxes, sel)
  ks, js = np.array(list(pairs)), np.array(list(pairs.values()))
  bias = np.asarray(dets.center)[js] - np.asarray(boxes.center)[ks]
  np.testing.assert_allclose(bias, np.asarray(t.reg)[ks] / TRANS_OUT[0, 0], atol=0.05)


def test_round_trip_synthetic_world(synth_nusc, encode_fn):
  for scene in synth_nusc.scene[:2]:
    sample = synth_nusc.get('sample', scene['first_sample_token'])
    boxes, frame, _ = real_boxes(synth_nusc, sample['data']['CAM_FRONT'])
    check_round_trip(boxes, frame, encode_fn)


# ----------------------------------------------------------------------------- unit cases
def test_nms_keeps_3x3_maxima_per_class():
  heat = np.zeros((3, 5, 2), np.float32)
  heat[1, 1, 0], heat[1, 2, 0], heat[0, 4, 0] = 0.9, 0.5, 0.4   # 0.5 is next to 0.9
  heat[1, 2, 1] = 0.3                                            # other class: kept
  got = np.asarray(D.nms(jnp.asarray(heat)))
  want = np.zeros_like(heat)
  want[1, 1, 0], want[0, 4, 0], want[1, 2, 1] = 0.9, 0.4, 0.3
  np.testing.assert_array_equal(got, want)


def test_alpha_from_bins():
  r = 0.3
  bin1 = jnp.array([0, 1, math.sin(r), math.cos(r), 0, 0, 0, 1.0])
  bin2 = jnp.array([0, 0, 0, 1.0, 0, 1, math.sin(r), math.cos(r)])
  np.testing.assert_allclose(float(D.alpha_from_bins(bin1)), r - math.pi / 2, atol=1e-6)
  np.testing.assert_allclose(float(D.alpha_from_bins(bin2)), r + math.pi / 2, atol=1e-6)


def test_attribute_argmax_within_class_range():
  att = jnp.array([[9.0, 0, 0, 0, 0, 0.1, 0.5, 0.2]] * 3)
  cls = jnp.array([types.DETECTION_CLASSES.index(c) for c in ('car', 'bicycle', 'barrier')])
  np.testing.assert_array_equal(np.asarray(D.attribute_from_logits(att, cls)), [6, 0, -1])


def test_parity_velocity_points_the_speed_along_the_heading():
  v = jnp.array([[3.0, 1.0, 4.0], [3.0, 1.0, 4.0]])
  got = np.asarray(D.parity_velocity(v, jnp.array([0.0, math.pi / 2])))
  np.testing.assert_allclose(got, [[5.0, 1.0, 0.0], [0.0, 1.0, -5.0]], atol=1e-6)


def test_decode_modes_validity_and_batch(encode_fn):
  boxes, frame = random_scene(3)
  _, outputs, _ = encode_fn(boxes, 'bbox')
  paper = D.decode(outputs, frame, K, 'paper')
  parity = D.decode(outputs, frame, K, 'parity')
  np.testing.assert_allclose(np.asarray(parity.velocity),
                             np.asarray(D.parity_velocity(paper.velocity, paper.rot_y)), atol=1e-6)
  # Non-positive dims make a slot invalid; the missing secondary heads fall back to primaries.
  bad = dict(outputs, dim=outputs['dim'].at[..., 0].set(-1.0))
  for h in ('dep_sec', 'rot_sec', 'velocity', 'nuscenes_att', 'tracking'):
    bad.pop(h)
  d = D.decode(bad, frame, K)
  assert not np.asarray(d.valid).any()
  np.testing.assert_allclose(np.asarray(d.depth), 1 / (0.5 + 1e-6) - 1, rtol=1e-6)
  assert (np.asarray(d.attribute) == -1).all() and not np.asarray(d.velocity).any()
  # decode_batch is decode per image.
  both = jax.tree.map(lambda x: jnp.stack([x, x]), (outputs, frame))
  batched = D.decode_batch(both[0], both[1], K)
  for f in ('score', 'location', 'rot_y', 'bbox'):
    np.testing.assert_allclose(np.asarray(getattr(batched, f))[1],
                               np.asarray(getattr(paper, f)), atol=1e-6)
  with pytest.raises(ValueError, match='velocity_mode'):
    D.decode(outputs, frame, K, 'bogus')
  with pytest.raises(ValueError, match='lack the heads'):
    D.decode({'hm': outputs['hm']}, frame, K)


def test_beyond_k_counts_the_peaks_top_k_leaves_out():
  rng = np.random.default_rng(0)
  logits = rng.normal(-3.0, 2.0, (8, 12, 3)).astype(np.float32)
  heat = np.asarray(D.nms(jax.nn.sigmoid(jnp.asarray(logits))))
  for k, thresh in ((4, 0.1), (50, 0.1), (10, 0.5)):
    want = max(int((heat > thresh).sum()) - k, 0)
    assert int(D.beyond_k(jnp.asarray(logits), k, thresh)) == want
  assert int(D.beyond_k(jnp.asarray(logits), 4, 0.1)) > 0
