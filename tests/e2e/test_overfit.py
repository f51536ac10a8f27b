"""Overfitting checks of the whole training -> decoding -> export chain.

A detector that trains but never detects can hide an inconsistency between the targets, the
losses and the decoder (a head decoded with another transform than the one it was trained with,
an offset added twice). These tests train to the loss's floor and compare what comes out of
`decode` with the ground truth, then carry the boxes into the nuScenes global frame and compare
them with the devkit's own annotation boxes:

* fast: the head outputs themselves are the parameters (free [Ho,Wo,C] maps, Adam), so the
  minimiser of `losses.total_loss` is reached in a few hundred cheap steps. Whatever the network,
  that minimiser must decode to the annotations (with `amodal_origin='peak'`, the decoding that
  matches the amodal-offset target).
* slow: the small CFTrackNet (cftrack_jax/configs/synthetic_small.py) trained on one synthetic
  image, decoded through the inference path (prediction-driven fusion, BatchNorm in inference mode).
"""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from nuscenes.utils.data_classes import Box
import optax
from pyquaternion import Quaternion
import pytest

from cftrack_jax.configs import synthetic_small
from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.data import targets as T
from cftrack_jax.model import decode as D
from cftrack_jax.model import heads
from cftrack_jax.model import inference
from cftrack_jax.model import losses
from cftrack_jax.model import network
from tests.helpers.annotations import OUTPUT_HW
from tests.helpers.annotations import real_boxes
from tests.helpers.annotations import TRANS_OUT

K = 64
ALL_HEADS = dict(heads.primary_head_channels(10), **heads.SECONDARY_HEAD_CHANNELS)


def _loss_weights() -> ml_collections.ConfigDict:
  return synthetic_small.get_config().loss


@pytest.fixture(scope='module')
def sample(synth_nusc):
  """Boxes, Frame, annotation tokens and image path of one synthetic CAM_FRONT image."""
  scene = synth_nusc.scene[0]
  token = synth_nusc.get('sample', scene['first_sample_token'])['next']
  cam = synth_nusc.get('sample', token)['data']['CAM_FRONT']
  boxes, frame, tokens = real_boxes(synth_nusc, cam)
  return boxes, frame, tokens, synth_nusc.get_sample_data_path(cam)


def isolated_peaks(t: types.Targets) -> np.ndarray:
  """[O] bool: real objects whose output pixel no other object shares and whose 3x3 neighbourhood
  holds no peak of its class. The heads hold one value per pixel, so of two objects on one pixel
  the loss fits neither exactly; two same-class peaks side by side meet in the decoder's 3x3 NMS,
  which keeps one (both limits of CenterNet itself)."""
  ind, mask, cls = np.asarray(t.ind), np.asarray(t.mask) > 0, np.asarray(t.cls)
  wo = OUTPUT_HW[1]
  x, y = ind % wo, ind // wo
  same_pixel = (ind[:, None] == ind[None, :]) & mask[None, :]
  near = ((np.abs(x[:, None] - x[None, :]) <= 1) & (np.abs(y[:, None] - y[None, :]) <= 1)
          & (cls[:, None] == cls[None, :]) & mask[None, :])
  return mask & (same_pixel.sum(1) == 1) & (near.sum(1) == 1)


def matches(dets: types.Detections, boxes: types.Boxes, objects, min_score: float,
            max_px: float) -> dict[int, int]:
  """object k -> the slot of the same class, scoring > min_score, with the nearest amodal
  centre if within max_px full-res pixels (missing objects are left out)."""
  score, cls, center = map(np.asarray, (dets.score, dets.cls, dets.center))
  out = {}
  for k in np.flatnonzero(objects):
    cand = np.flatnonzero((score > min_score) & (cls == int(boxes.cls[k])))
    if not cand.size:
      continue
    d = np.linalg.norm(center[cand] - np.asarray(boxes.center[k]), axis=-1)
    if d.min() <= max_px:
      out[int(k)] = int(cand[np.argmin(d)])
  return out


def global_errors(nusc, dets, frame, tokens, pairs):
  """Per matched object: (BEV centre distance m, |size error| m, |yaw error| rad, |v error| m/s)
  between the exported detection and the devkit's annotation box."""
  trans, size, quat, vel = map(np.asarray, D.detections_to_global(dets, frame))
  rows = []
  for k, j in pairs.items():
    ref: Box = nusc.get_box(tokens[k])
    yaw = Quaternion(quat[j]).yaw_pitch_roll[0] - ref.orientation.yaw_pitch_roll[0]
    v = nusc.box_velocity(tokens[k])[:2]
    rows.append([np.linalg.norm(trans[j][:2] - ref.center[:2]),
                 np.abs(size[j] - ref.wlh).max(), abs(float(geometry.wrap_angle(yaw))),
                 np.linalg.norm(vel[j] - v) if np.isfinite(v).all() else 0.0])
  return np.array(rows)


# ------------------------------------------------------------------------ fast: free output maps
@pytest.fixture(scope='module')
def free_maps(sample):
  """The loss minimiser over free output maps for the sample (pre frame = the same objects)."""
  boxes = sample[0]
  t = T.build_targets(boxes, boxes, jnp.asarray(boxes.center) * TRANS_OUT[0, 0] + 1.0,
                      TRANS_OUT, 1.0, OUTPUT_HW, 10)
  weights = _loss_weights()
  maps = {name: jnp.zeros(OUTPUT_HW + (c,)) for name, c in ALL_HEADS.items()}
  maps['hm'] = maps['hm'] + heads.HM_PRIOR_BIAS
  tx = optax.adam(optax.exponential_decay(0.3, 1200, 0.01))

  @jax.jit
  def fit(maps):
    def step(carry, _):
      maps, opt = carry
      loss, grads = jax.value_and_grad(lambda m: losses.total_loss(m, t, weights)[0])(maps)
      updates, opt = tx.update(grads, opt, maps)
      return (optax.apply_updates(maps, updates), opt), loss
    (maps, _), curve = jax.lax.scan(step, (maps, tx.init(maps)), None, length=1200)
    return maps, curve

  maps, curve = fit(maps)
  return t, maps, np.asarray(curve)


def test_loss_minimiser_decodes_to_the_annotations(synth_nusc, sample, free_maps):
  boxes, frame, tokens, _ = sample
  t, maps, curve = free_maps
  # At the floor: what remains is the objects that share a pixel and the constant parts (the
  # rotation cross-entropy of the empty slots, the focal loss of the clamped probabilities).
  assert curve[-1] < 0.1 * curve[0] and curve[-50] - curve[-1] < 1e-3 * curve[0], curve[::100]
  dets = D.decode(maps, frame, K, 'paper', 'peak')
  objects = isolated_peaks(t)
  assert objects.sum() >= 5, 'too few separable objects in the sample to test anything'
  pairs = matches(dets, boxes, objects, min_score=0.5, max_px=1.0)
  assert len(pairs) == objects.sum(), f'{objects.sum() - len(pairs)} objects not decoded'
  ks, js = np.array(list(pairs)), np.array(list(pairs.values()))
  g = lambda x: np.asarray(x)[js]
  b = lambda x: np.asarray(x)[ks]
  np.testing.assert_allclose(g(dets.depth), b(boxes.depth), rtol=0.01)
  np.testing.assert_allclose(g(dets.dim), b(boxes.dim), atol=0.02)
  np.testing.assert_allclose(geometry.wrap_angle(g(dets.rot_y) - b(boxes.rot_y)), 0, atol=0.02)
  np.testing.assert_allclose(g(dets.velocity), b(boxes.velocity), atol=0.02)
  np.testing.assert_allclose(g(dets.location), b(boxes.location), rtol=0.01, atol=0.02)
  err = global_errors(synth_nusc, dets, frame, tokens, pairs)
  assert err[:, 0].max() < 0.1 and err[:, 1].max() < 0.03, err
  assert err[:, 2].max() < 0.03 and err[:, 3].max() < 0.05, err


def test_the_reference_decoder_is_biased_at_the_minimiser(sample, free_maps):
  """amodal_origin='bbox' adds the sub-pixel reg to an offset trained from the integer peak."""
  boxes, frame = sample[:2]
  t, maps, _ = free_maps
  objects = isolated_peaks(t)
  peak = D.decode(maps, frame, K, 'paper', 'peak')
  bbox = D.decode(maps, frame, K, 'paper', 'bbox')
  pairs = matches(peak, boxes, objects, min_score=0.5, max_px=1.0)
  js = np.array(list(pairs.values()))
  ks = np.array(list(pairs))
  shift = np.asarray(bbox.center)[js] - np.asarray(peak.center)[js]
  np.testing.assert_allclose(shift, np.asarray(t.reg)[ks] / TRANS_OUT[0, 0], atol=0.1)
  assert np.abs(shift).mean() > 3.0  # full-res px: ~1/2 output pixel on average


# ------------------------------------------------------------------- slow: the network, one image
@pytest.mark.slow
def test_network_overfits_one_image_and_decodes_it(synth_nusc, sample):
  boxes, frame, tokens, image_path = sample
  cfg = synthetic_small.get_config()
  cfg.data.max_objs = boxes.mask.shape[0]
  t = T.build_targets(boxes, boxes, jnp.asarray(boxes.center) * TRANS_OUT[0, 0], TRANS_OUT, 1.0,
                      OUTPUT_HW, 10)
  hw = frame.image.shape[:2]
  image = cv2.warpAffine(cv2.imread(image_path), np.asarray(frame.trans_input, np.float64),
                         hw[::-1], flags=cv2.INTER_LINEAR)
  frame = frame.replace(image=image, pre_image=image)
  pre_hm, _ = T.render_pre_hm(boxes, frame.trans_input, hw, jax.random.PRNGKey(0))
  add = lambda x: jnp.asarray(x)[None]
  net = network.CFTrackNet(cfg)
  variables = network.init_variables(cfg, jax.random.PRNGKey(0))
  batched_boxes = jax.tree.map(add, boxes)
  batched_t = jax.tree.map(add, t)
  args = tuple(map(add, (frame.image, frame.pre_image, pre_hm, frame.pc_dep, frame.calib,
                         frame.trans_output)))
  tx = optax.adam(optax.exponential_decay(2e-3, 300, 0.1))

  @jax.jit
  def step(params, stats, opt):
    def loss(p):
      out, upd = net.apply({'params': p, 'batch_stats': stats}, *args,
                           fusion_boxes=batched_boxes, train=True, mutable=['batch_stats'])
      return losses.total_loss(out, batched_t, cfg.loss)[0], upd['batch_stats']
    (value, stats), grads = jax.value_and_grad(loss, has_aux=True)(params)
    updates, opt = tx.update(grads, opt, params)
    return optax.apply_updates(params, updates), stats, opt, value

  params, stats = variables['params'], variables['batch_stats']
  opt = tx.init(params)
  curve = []
  for _ in range(400):
    params, stats, opt, value = step(params, stats, opt)
    curve.append(float(value))
  assert curve[-1] < 0.15 * curve[0], (curve[0], curve[-1])
  detect = jax.jit(inference.make_detect_fn(cfg))
  dets, _ = detect({'params': params, 'batch_stats': stats}, frame, pre_hm, frame.pre_image,
                   None)
  objects = isolated_peaks(t)
  pairs = matches(dets, boxes, objects, min_score=0.3, max_px=30.0)
  assert len(pairs) >= 0.8 * objects.sum(), (len(pairs), objects.sum())
  err = global_errors(synth_nusc, dets, frame, tokens, pairs)
  assert np.median(err[:, 0]) < 1.0 and np.median(err[:, 1]) < 0.3, err
  assert np.median(err[:, 2]) < 0.2, err
