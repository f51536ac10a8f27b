"""Targets and pre_hm against NumPy loop implementations written from
docs/reference.md (§1.5, §1.6)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cftrack_jax.configs import synthetic_small
from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.data import targets as T

INPUT_HW = (128, 224)
OUTPUT_HW = (32, 56)
NUM_CLASSES = 10
O = 16
# A random-crop-like affine: part of the full-res image is cut off at the top and bottom.
CENTER, SCALE = (850.0, 430.0), 1400.0
TRANS_IN = geometry.get_affine_transform(CENTER, SCALE, INPUT_HW[::-1])
TRANS_OUT = geometry.get_affine_transform(CENTER, SCALE, OUTPUT_HW[::-1])


# ----------------------------------------------------------------------------- NumPy reference
def np_gaussian_radius(h, w, min_overlap=0.7):
  """CornerNet's radius, from the paper's three quadratic cases (float64)."""
  b1 = h + w
  c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
  r1 = (b1 + math.sqrt(b1 ** 2 - 4 * c1)) / 2
  b2 = 2 * (h + w)
  c2 = (1 - min_overlap) * w * h
  r2 = (b2 + math.sqrt(b2 ** 2 - 16 * c2)) / 2
  a3 = 4 * min_overlap
  b3 = -2 * min_overlap * (h + w)
  c3 = (min_overlap - 1) * w * h
  r3 = (b3 + math.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
  return min(r1, r2, r3)


def np_draw_gaussian(hm, center, radius, k=1.0):
  """CenterNet's draw_umich_gaussian on a 2D map, in place (slicing, max-merge)."""
  d = 2 * radius + 1
  sigma = d / 6
  m = np.arange(-radius, radius + 1)
  g = np.exp(-(m[None, :] ** 2 + m[:, None] ** 2) / (2 * sigma * sigma))
  g[g < np.finfo(g.dtype).eps * g.max()] = 0
  x, y = int(center[0]), int(center[1])
  hgt, wid = hm.shape
  left, right = min(x, radius), min(wid - x, radius + 1)
  top, bottom = min(y, radius), min(hgt - y, radius + 1)
  if min(left + right, top + bottom) <= 0:
    return
  patch = hm[y - top:y + bottom, x - left:x + right]
  gp = g[radius - top:radius + bottom, radius - left:radius + right]
  np.maximum(patch, gp * k, out=patch)


def np_output_box(bbox, trans, hw):
  rect = np.array([[bbox[0], bbox[1]], [bbox[0], bbox[3]], [bbox[2], bbox[3]],
                   [bbox[2], bbox[1]]], np.float64)
  pts = rect @ trans[:, :2].T + trans[:, 2]
  out = np.array([pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max(), pts[:, 1].max()])
  out[[0, 2]] = np.clip(out[[0, 2]], 0, hw[1] - 1)
  out[[1, 3]] = np.clip(out[[1, 3]], 0, hw[0] - 1)
  return out


def np_targets(boxes, pre_boxes, pre_centers, trans, aug_scale, hw, num_classes):
  """A per-object loop of CenterFusion's _add_instance."""
  b = jax.tree.map(np.asarray, boxes)
  pre_ids = [int(t) for t, m in zip(pre_boxes.track_id, pre_boxes.mask) if m]
  pre_cts = [c for c, m in zip(np.asarray(pre_centers), pre_boxes.mask) if m]
  ho, wo = hw
  trans = np.asarray(trans, np.float64)
  n = len(b.mask)
  r = dict(hm=np.zeros((num_classes, ho, wo)), ind=np.zeros(n, np.int64), cls=np.zeros(n),
           mask=np.zeros(n), reg=np.zeros((n, 2)), wh=np.zeros((n, 2)), dep=np.zeros((n, 1)),
           dim=np.zeros((n, 3)), amodel_offset=np.zeros((n, 2)), rotbin=np.zeros((n, 2)),
           rotres=np.zeros((n, 2)), tracking=np.zeros((n, 2)), tracking_mask=np.zeros(n),
           velocity=np.zeros((n, 3)), velocity_mask=np.zeros(n),
           nuscenes_att=np.zeros((n, 8)), nuscenes_att_mask=np.zeros((n, 8)))
  for k in range(n):
    if not b.mask[k]:
      continue
    bb = np_output_box(b.bbox[k], trans, hw)
    h, w = bb[3] - bb[1], bb[2] - bb[0]
    if h <= 0 or w <= 0:
      continue
    radius = max(0, int(np_gaussian_radius(math.ceil(h), math.ceil(w))))
    ct = np.array([(bb[0] + bb[2]) / 2, (bb[1] + bb[3]) / 2])
    ct_int = ct.astype(np.int32)
    cls = int(b.cls[k])
    np_draw_gaussian(r['hm'][cls], ct_int, radius)
    r['cls'][k], r['mask'][k] = cls, 1
    r['ind'][k] = ct_int[1] * wo + ct_int[0]
    r['reg'][k] = ct - ct_int
    r['wh'][k] = w, h
    r['dep'][k] = b.depth[k] * aug_scale
    r['dim'][k] = b.dim[k]
    r['amodel_offset'][k] = b.center[k] @ trans[:, :2].T + trans[:, 2] - ct_int
    alpha = float(b.alpha[k])
    if alpha < np.pi / 6. or alpha > 5 * np.pi / 6.:
      r['rotbin'][k, 0] = 1
      r['rotres'][k, 0] = alpha - (-0.5 * np.pi)
    if alpha > -np.pi / 6. or alpha < -5 * np.pi / 6.:
      r['rotbin'][k, 1] = 1
      r['rotres'][k, 1] = alpha - (0.5 * np.pi)
    if int(b.track_id[k]) in pre_ids:
      r['tracking'][k] = pre_cts[pre_ids.index(int(b.track_id[k]))] - ct_int
      r['tracking_mask'][k] = 1
    if b.velocity_mask[k] and np.isfinite(b.velocity[k]).all():
      r['velocity'][k] = b.velocity[k]
      r['velocity_mask'][k] = 1
    att = int(b.attribute[k])
    if att >= 0:
      lo, hi = types.ATTRIBUTE_RANGE[types.DETECTION_CLASSES[cls]]
      r['nuscenes_att'][k, att] = 1
      r['nuscenes_att_mask'][k, lo:hi] = 1
  r['hm'] = r['hm'].transpose(1, 2, 0)
  return r


def np_pre_hm(pre_boxes, trans, hw, down_ratio):
  """CenterTrack's _get_pre_dets without disturbance: heatmap and pre_cts per drawn object."""
  hm = np.zeros(hw)
  cts = {}
  trans = np.asarray(trans, np.float64)
  for k in range(len(pre_boxes.mask)):
    if not pre_boxes.mask[k]:
      continue
    bb = np_output_box(np.asarray(pre_boxes.bbox[k]), trans, hw)
    h, w = bb[3] - bb[1], bb[2] - bb[0]
    if h > 0 and w > 0:
      radius = max(0, int(np_gaussian_radius(math.ceil(h), math.ceil(w))))
      ct = np.array([(bb[0] + bb[2]) / 2, (bb[1] + bb[3]) / 2])
      np_draw_gaussian(hm, ct.astype(np.int32), radius)
      cts[k] = ct / down_ratio
  return hm, cts


# ----------------------------------------------------------------------------- random boxes
def random_boxes(rng: np.random.Generator, n_valid: int, track_ids=None) -> types.Boxes:
  """Random full-res boxes (some partly or wholly outside the crop), padded to O."""
  n = n_valid
  cx, cy = rng.uniform(-100, 1700, n), rng.uniform(-150, 1050, n)
  w, h = rng.uniform(5, 400, n), rng.uniform(5, 300, n)
  bbox = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], -1)
  cls = rng.integers(0, NUM_CLASSES, n)
  att = np.full(n, -1)
  for i, c in enumerate(cls):
    lo, hi = types.ATTRIBUTE_RANGE[types.DETECTION_CLASSES[c]]
    if hi > lo and rng.random() < 0.8:
      att[i] = rng.integers(lo, hi)
  vel = rng.normal(0, 5, (n, 3))
  vel[rng.random(n) < 0.2] = np.nan
  fields = dict(
      bbox=bbox, center=np.stack([cx, cy], -1) + rng.normal(0, 20, (n, 2)),
      location=rng.normal(0, 10, (n, 3)), depth=rng.uniform(2, 60, n),
      dim=rng.uniform(0.5, 10, (n, 3)), rot_y=rng.uniform(-np.pi, np.pi, n),
      alpha=rng.uniform(-np.pi, np.pi, n), velocity=vel,
      velocity_mask=rng.random(n) < 0.8, cls=cls, attribute=att,
      track_id=np.arange(n) if track_ids is None else track_ids)
  out = {}
  pad = types.empty_boxes(O)
  for name, v in fields.items():
    base = np.array(getattr(pad, name))
    base[:n] = v
    out[name] = base
  mask = np.zeros(O, bool)
  mask[:n] = True
  return types.Boxes(mask=mask, **out)


@pytest.fixture(scope='module')
def build_fn():
  return jax.jit(T.build_targets, static_argnames=('output_hw', 'num_classes'))


@pytest.fixture(scope='module')
def pre_hm_fn():
  return jax.jit(T.render_pre_hm, static_argnames=('input_hw', 'down_ratio'))


@pytest.mark.parametrize('seed', [0, 1])
def test_build_targets_matches_numpy_loop(build_fn, seed):
  rng = np.random.default_rng(seed)
  boxes = random_boxes(rng, 12)
  pre_ids = rng.permutation(np.arange(20))[:10]
  pre = random_boxes(rng, 10, track_ids=pre_ids)
  pre_centers = rng.uniform(0, 56, (O, 2)).astype(np.float32)
  got = build_fn(boxes, pre, pre_centers, TRANS_OUT, 1.1, OUTPUT_HW, NUM_CLASSES)
  want = np_targets(boxes, pre, pre_centers, TRANS_OUT, 1.1, OUTPUT_HW, NUM_CLASSES)
  mask = want['mask']
  assert 0 < mask.sum() < 12, 'the random boxes should include degenerate ones'
  assert want['tracking_mask'].sum() > 0 and want['velocity_mask'].sum() > 0
  np.testing.assert_array_equal(np.asarray(got.mask), mask)
  np.testing.assert_allclose(np.asarray(got.hm), want['hm'], atol=1e-6)
  for name in ('ind', 'cls', 'rotbin', 'tracking_mask', 'velocity_mask', 'nuscenes_att',
               'nuscenes_att_mask'):
    np.testing.assert_array_equal(np.asarray(getattr(got, name)), want[name], err_msg=name)
  for name in ('reg', 'wh', 'dep', 'dim', 'amodel_offset', 'rotres', 'tracking', 'velocity'):
    np.testing.assert_allclose(np.asarray(getattr(got, name)), want[name], atol=2e-4,
                               err_msg=name)


def test_pre_hm_without_disturbance_matches_numpy_loop(pre_hm_fn):
  boxes = random_boxes(np.random.default_rng(3), 12)
  hm, cts = pre_hm_fn(boxes, TRANS_IN, INPUT_HW, jax.random.key(0), 0.0, 0.0, 0.0, 4)
  want_hm, want_cts = np_pre_hm(boxes, TRANS_IN, INPUT_HW, 4)
  assert hm.shape == INPUT_HW + (1,)
  assert 0 < len(want_cts) < 12
  np.testing.assert_allclose(np.asarray(hm[..., 0]), want_hm, atol=1e-6)
  drawn = np.asarray(T.pre_box_valid(boxes, TRANS_IN, INPUT_HW))
  assert sorted(np.flatnonzero(drawn)) == sorted(want_cts)
  for k, c in want_cts.items():
    np.testing.assert_allclose(np.asarray(cts[k]), c, atol=1e-4)


def test_pre_hm_disturbances(pre_hm_fn):
  boxes = random_boxes(np.random.default_rng(4), 12)
  key = jax.random.key(1)
  clean, clean_cts = pre_hm_fn(boxes, TRANS_IN, INPUT_HW, key, 0.0, 0.0, 0.0, 4)
  # All lost: nothing drawn (false positives inherit the zero peak), centres are the jittered ones.
  lost, lost_cts = pre_hm_fn(boxes, TRANS_IN, INPUT_HW, key, 0.05, 1.0, 1.0, 4)
  assert float(jnp.max(lost)) == 0.0
  drawn = np.asarray(T.pre_box_valid(boxes, TRANS_IN, INPUT_HW))
  moved = np.abs(np.asarray(lost_cts - clean_cts)).max(-1)
  assert (moved[drawn] > 0).all() and (moved[~drawn] == 0).all()
  # Jitter without losses: peaks move but the tracking centres stay undisturbed.
  jit_hm, jit_cts = pre_hm_fn(boxes, TRANS_IN, INPUT_HW, key, 0.05, 0.0, 0.0, 4)
  np.testing.assert_array_equal(np.asarray(jit_cts), np.asarray(clean_cts))
  assert not np.allclose(np.asarray(jit_hm), np.asarray(clean))
  # Every object gets a false positive: the heatmap only gains mass.
  fp_hm, _ = pre_hm_fn(boxes, TRANS_IN, INPUT_HW, key, 0.0, 0.0, 1.0, 4)
  assert (np.asarray(fp_hm) >= np.asarray(clean) - 1e-7).all()
  assert float(jnp.sum(fp_hm)) > float(jnp.sum(clean))


def test_degenerate_boxes_are_masked_out(build_fn):
  rng = np.random.default_rng(5)
  boxes = random_boxes(rng, 4)
  bbox = np.array(boxes.bbox)
  bbox[0] = [-500, 100, -300, 200]     # left of the image: zero width after clipping
  bbox[1] = [300, 2000, 500, 2100]     # below the crop: zero height
  boxes = boxes.replace(bbox=bbox)
  t = build_fn(boxes, boxes, np.zeros((O, 2), np.float32), TRANS_OUT, 1.0, OUTPUT_HW,
               NUM_CLASSES)
  assert np.asarray(t.mask)[:2].tolist() == [0, 0]
  for name in ('reg', 'wh', 'dep', 'dim', 'tracking', 'velocity', 'nuscenes_att_mask'):
    assert not np.asarray(getattr(t, name))[:2].any(), name


def _stack(items):
  return jax.tree.map(lambda *x: np.stack(x), *items)


def test_make_train_inputs_batches_the_per_example_functions(build_fn, pre_hm_fn):
  cfg = synthetic_small.get_config()
  assert (cfg.data.input_h, cfg.data.input_w) == INPUT_HW
  rng = np.random.default_rng(6)
  boxes = [random_boxes(rng, 8) for _ in range(2)]
  pre = [random_boxes(rng, 8) for _ in range(2)]
  frame = types.Frame(
      image=np.zeros((2,) + INPUT_HW + (3,), np.uint8),
      pre_image=np.zeros((2,) + INPUT_HW + (3,), np.uint8),
      calib=np.zeros((2, 3, 4), np.float32), trans_input=np.stack([TRANS_IN] * 2),
      trans_output=np.stack([TRANS_OUT] * 2), radar=np.zeros((2, 4, 8), np.float32),
      radar_mask=np.zeros((2, 4), bool), pc_dep=np.zeros((2,) + OUTPUT_HW + (3,), np.float32),
      cam_to_ego=np.stack([np.eye(4, dtype=np.float32)] * 2),
      ego_to_global=np.stack([np.eye(4, dtype=np.float32)] * 2),
      timestamp=np.zeros(2, np.float32), valid=np.ones(2, bool))
  batch = types.Batch(frame=frame, boxes=_stack(boxes), pre_boxes=_stack(pre),
                      aug_scale=np.array([1.0, 0.8], np.float32))
  key = jax.random.key(7)
  pre_hm, tgt = jax.jit(lambda b, k: T.make_train_inputs(b, k, cfg))(batch, key)
  assert pre_hm.shape == (2,) + INPUT_HW + (1,)
  assert tgt.hm.shape == (2,) + OUTPUT_HW + (NUM_CLASSES,)
  keys = jax.random.split(key, 2)
  a = cfg.data.aug
  for i in range(2):
    hm_i, cts_i = pre_hm_fn(pre[i], TRANS_IN, INPUT_HW, keys[i], a.hm_disturb,
                            a.lost_disturb, a.fp_disturb, 4)
    np.testing.assert_allclose(np.asarray(pre_hm[i]), np.asarray(hm_i), atol=1e-6)
    drawn = pre[i].replace(mask=T.pre_box_valid(pre[i], TRANS_IN, INPUT_HW))
    t_i = build_fn(boxes[i], drawn, cts_i, TRANS_OUT, float(batch.aug_scale[i]), OUTPUT_HW,
                   NUM_CLASSES)
    for name in ('hm', 'dep', 'tracking', 'tracking_mask'):
      np.testing.assert_allclose(np.asarray(getattr(tgt, name)[i]),
                                 np.asarray(getattr(t_i, name)), atol=1e-5, err_msg=name)


def test_bad_inputs_raise_clear_errors():
  boxes = random_boxes(np.random.default_rng(8), 4)
  batched = jax.tree.map(lambda x: np.stack([x, x]), boxes)
  with pytest.raises(ValueError, match='Boxes of one image'):
    T.build_targets(batched, boxes, np.zeros((O, 2)), TRANS_OUT, 1.0, OUTPUT_HW, NUM_CLASSES)
  with pytest.raises(ValueError, match=r'affine map must be \[2,3\]'):
    T.render_pre_hm(boxes, np.eye(3), INPUT_HW, jax.random.key(0))
  cfg = synthetic_small.get_config()
  cfg.data.input_w = 226
  with pytest.raises(ValueError, match='multiples of down_ratio'):
    T.make_train_inputs(None, jax.random.key(0), cfg)


# ----------------------------------------------------------------------------- windowed rendering
def hard_gaussians(rng, hw, n=24, num_channels=3):
  """Objects that stress the windowed renderer: huge radii, centres on and beyond the borders,
  a stack of overlapping objects on one channel, masked objects and zero peaks."""
  h, w = hw
  centers = np.stack([rng.integers(-10, w + 10, n), rng.integers(-10, h + 10, n)], -1)
  radii = rng.choice([0, 1, 2, 5, 12, 30, 60], n)
  fixed = [((0, 0), 60), ((w - 1, h - 1), 3), ((-5, h // 2), 4), ((w + 4, h // 2), 4),
           ((w // 2, -3), 7), ((w // 2, h // 2), 100)]
  fixed += [((w // 3, h // 3), r) for r in (0, 1, 3, 6, 9, 15)]  # overlapping, same channel
  for i, (c, r) in enumerate(fixed):
    centers[i], radii[i] = c, r
  channel = rng.integers(0, num_channels, n)
  channel[6:12] = 1
  mask = rng.random(n) < 0.85
  mask[:12] = True
  peaks = rng.choice([1.0, 1.0, 0.5, 0.0], n)
  return (centers.astype(np.float32), radii.astype(np.float32), peaks.astype(np.float32), mask,
          channel.astype(np.int32))


def np_splat(hw, centers, radii, peaks, mask, channel, num_channels):
  hm = np.zeros((num_channels,) + tuple(hw))
  for c, r, k, m, ch in zip(centers, radii, peaks, mask, channel):
    if m:
      np_draw_gaussian(hm[ch], c.astype(np.int32), int(r), k)
  return hm.transpose(1, 2, 0)


@pytest.mark.parametrize('tile,page', [(16, None), (8, 3)])
def test_splat_gaussians_is_exact_on_hard_cases(tile, page):
  """Bit-identical to the full-map draw_gaussians, and to CenterNet's loop, across pages."""
  hw, num_channels = (40, 72), 3
  rng = np.random.default_rng(9)
  # Two examples with very different numbers of windows: vmap runs the page loop for both.
  a = hard_gaussians(rng, hw)
  b = list(hard_gaussians(rng, hw))
  b[3] = b[3] & (np.arange(len(b[3])) % 4 == 0)
  batch = [np.stack(x) for x in zip(a, b)]

  def full_map(centers, radii, peaks, mask, channel):
    g = geometry.draw_gaussians(hw, centers, radii, peaks, mask)
    on = jax.nn.one_hot(channel, num_channels, dtype=bool)  # [O,C]
    return jnp.maximum(jnp.where(on[:, None, None, :], g[..., None], 0.0).max(0), 0.0)

  splat = lambda *x: geometry.splat_gaussians(hw, *x[:4], x[4], num_channels, tile, page)
  got = jax.jit(jax.vmap(splat))(*batch)
  want = jax.jit(jax.vmap(full_map))(*batch)
  assert got.shape == (2,) + hw + (num_channels,)
  np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
  for i, ex in enumerate((a, b)):
    np.testing.assert_allclose(np.asarray(got[i]), np_splat(hw, *ex, num_channels), atol=1e-6)
  assert float(got[0].max()) == 1.0 and (np.asarray(got[0]) > 0).mean() > 0.5


def test_splat_gaussians_on_a_map_smaller_than_a_tile():
  hw = (5, 6)
  centers = np.array([[2, 2], [5, 0], [-1, 4], [9, 9]], np.float32)
  radii = np.array([1, 3, 2, 1], np.float32)
  ones, mask, ch = np.ones(4, np.float32), np.ones(4, bool), np.zeros(4, np.int32)
  got = geometry.splat_gaussians(hw, centers, radii, ones, mask)
  np.testing.assert_allclose(np.asarray(got), np_splat(hw, centers, radii, ones, mask, ch, 1),
                             atol=1e-6)
  empty = geometry.splat_gaussians(hw, np.zeros((0, 2), np.float32), np.zeros(0, np.float32),
                                   np.zeros(0, np.float32), np.zeros(0, bool))
  assert empty.shape == hw + (1,) and not np.asarray(empty).any()
