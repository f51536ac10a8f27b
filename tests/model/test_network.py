"""The small CFTrackNet (cftrack_jax/configs/synthetic_small.py) runs under jit, with and without
GT fusion."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cftrack_jax.configs import synthetic_small
from cftrack_jax.core import types
from cftrack_jax.model import dla
from cftrack_jax.model import heads
from cftrack_jax.model import losses
from cftrack_jax.model import network

B = 2


def small_inputs(cfg, rng):
  d = cfg.data
  h, w, ho, wo = d.input_h, d.input_w, d.input_h // 4, d.input_w // 4
  pc_dep = np.zeros((B, ho, wo, 3), np.float32)
  pc_dep[:, 10:20, 20:24] = [12.0, 1.5, -2.0]     # one radar pillar at 12 m
  inputs = network.dummy_inputs(cfg, B)
  inputs.update(
      image=jnp.asarray(rng.integers(0, 256, (B, h, w, 3)), jnp.uint8),
      pre_image=jnp.asarray(rng.integers(0, 256, (B, h, w, 3)), jnp.uint8),
      pc_dep=jnp.asarray(pc_dep))
  # One GT object over the pillar (full-res = input * 4 here: trans_output = 1/4 * identity).
  boxes = types.empty_boxes(d.max_objs)
  boxes = boxes.replace(
      bbox=boxes.bbox.at[0].set(jnp.array([60.0, 30.0, 110.0, 85.0])),
      depth=boxes.depth.at[0].set(12.5), dim=boxes.dim.at[0].set(jnp.array([1.5, 1.8, 4.0])),
      mask=boxes.mask.at[0].set(True))
  boxes = jax.tree.map(lambda x: jnp.stack([x] * B), boxes)
  return inputs, boxes


@pytest.fixture(scope='module')
def small():
  cfg = synthetic_small.get_config()
  inputs, boxes = small_inputs(cfg, np.random.default_rng(0))
  net = network.CFTrackNet(cfg)
  # Inference outputs come with the init (one compile less); init_variables draws the same way.
  rbg = jax.random.key(0, impl='rbg')
  infer, variables = jax.jit(lambda r, x: net.init_with_output(r, **x))(rbg, inputs)
  train, updates = jax.jit(lambda v, x, b: net.apply(
      v, **x, fusion_boxes=b, train=True, mutable=['batch_stats']))(variables, inputs, boxes)
  return cfg, variables, inputs, boxes, (infer, train, updates)


def test_output_shapes(small):
  cfg, _, _, _, (infer, train, _) = small
  ho, wo = cfg.data.input_h // 4, cfg.data.input_w // 4
  want = dict(heads.primary_head_channels(10), **heads.SECONDARY_HEAD_CHANNELS, pc_hm=3)
  for out in (infer, train):
    assert {k: v.shape for k, v in out.items()} == {k: (B, ho, wo, c) for k, c in want.items()}
    assert all(v.dtype == jnp.float32 and np.isfinite(v).all() for v in out.values())


def test_hm_prior_bias_and_zero_biases(small):
  _, variables, _, _, (infer, _, _) = small
  p = variables['params']
  np.testing.assert_array_equal(p['primary']['hm']['conv1']['bias'], np.float32(-4.6))
  for name in ('reg', 'wh', 'dep', 'tracking'):
    assert not np.any(p['primary'][name]['conv0']['bias'])
  assert not np.any(p['secondary']['velocity']['conv3']['bias'])
  assert p['secondary']['velocity']['conv0']['kernel'].shape == (3, 3, 16 + 3, 32)
  # hm logits start near the prior (sigmoid ~ 0.01).
  assert abs(float(np.median(infer['hm'])) + 4.6) < 1.0


def test_depth_heads_start_at_the_configured_prior(small):
  cfg, variables, _, _, _ = small
  p = variables['params']
  want = -np.log(cfg.model.dep_prior)
  np.testing.assert_allclose(p['primary']['dep']['conv1']['bias'], want, rtol=1e-6)
  np.testing.assert_allclose(p['secondary']['dep_sec']['conv3']['bias'], want, rtol=1e-6)
  # 1 / sigmoid(x) - 1 = exp(-x): the bias alone decodes to the prior.
  np.testing.assert_allclose(losses.output_depth(jnp.float32(want)), cfg.model.dep_prior,
                             rtol=1e-4)
  assert heads.depth_prior_bias(0.0) == 0.0   # the reference: zero bias, 1 m
  with pytest.raises(ValueError, match='dep_prior'):
    heads.depth_prior_bias(-1.0)


def test_gt_fusion_paints_the_object(small):
  cfg, _, _, _, (infer, train, _) = small
  painted = np.asarray(train['pc_hm'][0])
  # Box (60, 30)-(110, 85) full-res -> (15, 7.5)-(27.5, 21.25) output; centre rectangle 0.3 of it.
  rows, cols = np.nonzero(painted[..., 0])
  assert (rows.min(), rows.max(), cols.min(), cols.max()) == (12, 16, 19, 24)   # one extra column
  value = np.array([12.0 / 60.0, 1.5, -2.0], np.float32)
  np.testing.assert_array_equal(painted[12:17, 19:25], np.broadcast_to(value, (5, 6, 3)))
  # At inference the boxes come from the (untrained) heads: painted values are radar values.
  assert set(np.unique(np.asarray(infer['pc_hm'][..., 1]))) <= {0.0, 1.5}


def test_radar_off_feeds_the_secondary_heads_zeros(small):
  # config.fusion.radar = False, the camera-only ablation: the same variables, no radar painted
  # even over the GT box; the primary heads do not change, the secondary heads do.
  cfg, variables, inputs, boxes, (_, train, _) = small
  off = cfg.copy_and_resolve_references()
  off.fusion.radar = False
  out, _ = network.CFTrackNet(off).apply(variables, **inputs, fusion_boxes=boxes, train=True,
                                         mutable=['batch_stats'])
  assert not np.any(out['pc_hm'])
  np.testing.assert_allclose(out['hm'], train['hm'], rtol=1e-4, atol=1e-4)
  assert np.abs(np.asarray(out['dep_sec']) - np.asarray(train['dep_sec'])).max() > 1e-3


def test_train_mode_updates_batch_stats(small):
  _, variables, _, _, (_, _, updates) = small
  old = variables['batch_stats']['backbone']['base']['base_layer']['bn']['mean']
  new = updates['batch_stats']['backbone']['base']['base_layer']['bn']['mean']
  assert not np.allclose(old, new)


def test_images_are_normalised_with_centernet_bgr_stats():
  img = jnp.array([[[104, 114, 120], [0, 0, 255]]], jnp.uint8)   # ~ the BGR mean * 255; red
  out = np.asarray(network.normalize_image(img))
  assert np.abs(out[0, 0]).max() < 0.01
  want = (np.array([0, 0, 1.0]) - [0.40789654, 0.44719302, 0.47026115]) / [
      0.28863828, 0.27408164, 0.27809835]
  np.testing.assert_allclose(out[0, 1], want, rtol=1e-5)


def test_up_conv_equals_the_grouped_transposed_conv_with_gradients():
  """The phase-wise UpConv against XLA's dilated grouped convolution, values and gradients."""
  rng = np.random.default_rng(1)
  for f in (2, 4, 8):
    k, p = 2 * f, f // 2
    x = jnp.asarray(rng.normal(size=(2, 3, 5, 4)), jnp.float32)
    kernel = jnp.asarray(rng.normal(size=(k, k, 1, 4)), jnp.float32)

    def lax_up(x, kernel):
      return jax.lax.conv_general_dilated(
          x, kernel[::-1, ::-1], (1, 1), [(k - 1 - p, k - 1 - p)] * 2, lhs_dilation=(f, f),
          dimension_numbers=('NHWC', 'HWIO', 'NHWC'), feature_group_count=4)

    ours = lambda x, kernel: dla.transposed_depthwise_up(x, kernel, f)
    np.testing.assert_allclose(ours(x, kernel), lax_up(x, kernel), atol=1e-5)
    loss = lambda fn: jax.grad(lambda a, b: jnp.sum(jnp.sin(fn(a, b))), argnums=(0, 1))(x, kernel)
    for got, want in zip(loss(ours), loss(lax_up)):
      np.testing.assert_allclose(got, want, atol=1e-4)
  with pytest.raises(ValueError, match='even'):
    dla.transposed_depthwise_up(x, kernel, 3)
