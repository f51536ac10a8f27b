"""Frustum association of radar pillars with objects -> the radar heatmap pc_hm, in the graph.

CenterFusion's middle-fusion step (docs/reference.md §3). For each object (ground-truth
boxes in training, the primary heads' top-K peaks at inference), in order:

1. ROI: the pixels of the pillar map pc_dep inside the object's output-space 2D box,
   rows [floor y1, ceil y2], cols [floor x1, ceil x2] (as NumPy slices).
2. Frustum: of those, the radar pixels with max(0, dep - thr) < depth < dep + thr, where dep is
   the object's depth and thr the half depth extent of its 3D box (`dist_thresh`).
3. The closest one wins (ties: the first in row-major order, as np.argmin).
4. Its (depth / max_pc_dist, vx, vz) is painted over the object's centre rectangle (a
   hm_to_box_ratio fraction of the box, plus one extra column); later objects overwrite earlier
   ones.

Everything runs for all K objects at once, without a loop over objects:

* Step 1-3 works on the map's vertical runs (maximal column segments of one non-zero depth)
  instead of its pixels: pillars are tall and narrow, so a nuScenes-like map has ~300 runs
  against ~7500 non-zero pixels. A run's first pixel inside an ROI, in row-major order, is its
  top row clamped to the ROI's, so each object takes the lexicographic minimum of (depth, flat
  index of that pixel) over the runs it meets: [K, RUN_BLOCK] masks, RUN_BLOCK runs per step of
  a loop of ceil(runs / RUN_BLOCK) steps (one on typical maps; exact on any map). The runs are
  found without a scan over pixels: each column is a bitset of its run tops, and the j-th run
  is located by a binary search on the words' popcount prefix and a select-bit in its word.
* Step 4, "last writer wins", is the highest object index whose rectangle covers a pixel. The
  rectangles are separable (rows x cols), so each row and each column gets a uint32 bitset of
  the objects covering it; a pixel's last writer is the highest set bit of their AND.

`parity=True` (config.fusion.parity) reproduces the reference exactly, quirks included: the
half-depth precedence bug thr = max(z) - min(z)/2; output-space box centres mixed with full-res
(cx, fx) in get_dist_thresh; at inference un-NMSed top-K of the raw logits with centres
xs + 0.5 (no reg offset), unclipped boxes whose negative slice starts follow NumPy's (empty or
wrapped) slicing. `parity=False` follows the paper: thr = (max(z) - min(z))/2 * (1 + expansion),
full-res geometry, boxes clipped to the map, NMSed top-K of the sigmoid scores with the reg
offset. Both use the primary dep / dim / rot heads at inference (the secondary heads need pc_hm).
"""

from __future__ import annotations

import functools

import jax
from jax import lax
import jax.numpy as jnp

from cftrack_jax.core import geometry
from cftrack_jax.core import types

RUN_BLOCK = 384   # vertical runs per step of the association loop (~300 on a pillar map)
_WORD = 32        # objects per uint32 bitset word in `last_writer`


# ----------------------------------------------------------------------------- slicing
def python_slice(start: jax.Array, stop: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
  """The index range [lo, hi) that Python / NumPy slicing a[start:stop] selects on length n."""
  def norm(i):
    return jnp.where(i < 0, jnp.maximum(i + n, 0), jnp.minimum(i, n))
  lo, hi = norm(start), norm(stop)
  return lo, jnp.maximum(hi, lo)


def _trunc_int(x: jax.Array) -> jax.Array:
  return jnp.trunc(x).astype(jnp.int32)   # Python int(): towards zero


# ----------------------------------------------------------------------------- association
def _pack_columns(mask: jax.Array) -> jax.Array:
  """[N,M] bool -> [M, ceil(N/32)] u32: bitsets along axis 0 (bit n % 32 of word n // 32).

  The bits are distinct, so their sum is their OR.
  """
  n, m = mask.shape
  words = -(-n // _WORD)
  mask = jnp.pad(mask, ((0, words * _WORD - n), (0, 0))).reshape(words, _WORD, m)
  bits = jnp.left_shift(mask.astype(jnp.uint32), jnp.arange(_WORD, dtype=jnp.uint32)[:, None])
  return bits.sum(1, dtype=jnp.uint32).T


def _select_bit(word: jax.Array, rank: jax.Array) -> jax.Array:
  """Position of the rank-th (0-based) set bit of each u32 word: a binary search on popcounts."""
  pos = jnp.zeros(word.shape, jnp.uint32)
  for step in (16, 8, 4, 2, 1):
    cand = pos + step
    below = lax.population_count(word & (jnp.left_shift(jnp.uint32(1), cand) - 1))
    pos = jnp.where(below.astype(jnp.int32) <= rank, cand, pos)
  return pos.astype(jnp.int32)


def _lowest_bit(word: jax.Array) -> jax.Array:
  """Position of the lowest set bit of each non-zero u32 word."""
  return _WORD - 1 - lax.clz(word & (~word + 1)).astype(jnp.int32)


def vertical_runs(depth: jax.Array):
  """The map's vertical runs (maximal column segments of one non-zero depth), as bitsets.

  Args:
    depth: [H,W] pillar depth map (0 = no radar).
  Returns:
    starts: [W*R] u32, column-major bitsets (R = ceil(H/32) words per column) of the runs' top
    rows; changes: [W,R] u32, the rows where a column's depth differs from the row above;
    total: [W*R] i32, inclusive prefix counts of the runs over the words of `starts`.
  """
  h, w = depth.shape
  change = jnp.concatenate([jnp.ones((1, w), bool), depth[1:] != depth[:-1]], 0)
  starts = _pack_columns(change & (depth != 0)).reshape(-1)
  total = jnp.cumsum(lax.population_count(starts).astype(jnp.int32))
  return starts, _pack_columns(change), total


def _runs_slice(depth, runs, first, block):
  """Runs first .. first+block-1 (in column-major order of their tops) -> their fields [block].

  Returns (col, top, bottom, d): column, top row, the row below the run, depth (0 past the end).
  """
  h, w = depth.shape
  starts, changes, total = runs
  words = changes.shape[1]
  j = first + jnp.arange(block, dtype=jnp.int32)
  word = jnp.searchsorted(total, j, side='right', method='scan').astype(jnp.int32)
  exists = word < starts.shape[0]
  word = jnp.minimum(word, starts.shape[0] - 1)
  rank = j - (total[word] - lax.population_count(starts[word]).astype(jnp.int32))
  col, top = word // words, (word % words) * _WORD + _select_bit(starts[word], rank)
  # bottom: the first change row below top in the run's column, else h.
  q = jnp.arange(words, dtype=jnp.int32)
  shift = jnp.clip(top[:, None] + 1 - q * _WORD, 0, _WORD)                     # [block,R]
  keep = jnp.where(shift >= _WORD, jnp.uint32(0),
                   ~(jnp.left_shift(jnp.uint32(1), shift.astype(jnp.uint32)) - 1))
  later = changes[col] & keep
  bottom = jnp.where(later != 0, _lowest_bit(later) + q * _WORD, h).min(1)
  d = jnp.where(exists, depth[jnp.minimum(top, h - 1), col], 0.0)
  return col, top, bottom, d


def closest_in_frustum(depth: jax.Array, roi: jax.Array, lo: jax.Array, hi: jax.Array,
                       block: int = RUN_BLOCK) -> jax.Array:
  """For each object, the closest radar pixel in its ROI and depth window.

  Pillars are tall and narrow, so the map holds few vertical runs of constant depth (~300 on a
  nuScenes-like map, against ~7000 non-zero pixels). Within a run, the first pixel in row-major
  order inside an ROI is the run's top row clamped to the ROI's, so each object compares its
  (depth, flat index) lexicographically over the runs: [K, block] masks, `block` runs at a time,
  in a loop of ceil(runs / block) steps (exact for any map; under vmap the batch's maximum).

  Args:
    depth: [H,W] pillar depth map (0 = no radar). roi: [K,4] i32 (r0, r1, c0, c1) half-open pixel
      ranges. lo, hi: [K] exclusive depth bounds. block: runs per loop step.
  Returns:
    [K] i32 flat pixel index y*W + x of the minimum depth (first in row-major order on ties),
    -1 where no pixel qualifies.
  """
  h, w = depth.shape
  runs = vertical_runs(depth)
  num_runs = runs[2][-1]
  r0, r1, c0, c1 = (roi[:, i:i + 1] for i in range(4))
  hi = jnp.where(r1 > r0, hi[:, None], 0.0)   # an empty row range: no depth passes
  lo = lo[:, None]
  no_key = jnp.int32(h * w)

  def step(carry):
    i, best_d, best_key = carry
    col, top, bottom, d = _runs_slice(depth, runs, i * block, block)
    # d = 0 (no run) never passes, as lo >= 0.
    ok = (col >= c0) & (col < c1) & (top < r1) & (bottom > r0) & (d > lo) & (d < hi)
    masked = jnp.where(ok, d, jnp.inf)                                   # [K, block]
    d_min = masked.min(1)
    key = jnp.where(ok & (masked == d_min[:, None]), jnp.maximum(top, r0) * w + col, no_key)
    key_min = key.min(1)
    better = (d_min < best_d) | ((d_min == best_d) & (key_min < best_key))
    return (i + 1, jnp.where(better, d_min, best_d), jnp.where(better, key_min, best_key))

  k = roi.shape[0]
  init = (jnp.int32(0), jnp.full((k,), jnp.inf, depth.dtype), jnp.full((k,), no_key))
  _, best_d, best_key = lax.while_loop(lambda c: c[0] * block < num_runs, step, init)
  return jnp.where(best_d < jnp.inf, best_key, -1)


def last_writer(rect: jax.Array, active: jax.Array, shape: tuple[int, int]) -> jax.Array:
  """Index of the last active object whose rectangle covers each pixel.

  The rectangles are separable, so each row and each column gets a bitset of the objects
  covering it (uint32 words of 32 objects); a pixel's writers are the AND of its row's and
  column's bitsets, the last one the highest set bit (count-leading-zeros).

  Args:
    rect: [K,4] i32 (r0, r1, c0, c1) half-open. active: [K] bool. shape: (H, W).
  Returns:
    [H,W] i32 object index, -1 where no active rectangle covers the pixel.
  """
  h, w = shape
  k = rect.shape[0]
  words = -(-k // _WORD)
  ys, xs = jnp.arange(h), jnp.arange(w)
  rows = (ys >= rect[:, :1]) & (ys < rect[:, 1:2]) & active[:, None]          # [K,H]
  cols = (xs >= rect[:, 2:3]) & (xs < rect[:, 3:4])                            # [K,W]
  both = _pack_columns(rows)[:, None, :] & _pack_columns(cols)[None, :, :]   # [H,W,words]
  highest = jnp.arange(words, dtype=jnp.int32) * _WORD + _WORD - 1 - lax.clz(both).astype(jnp.int32)
  return jnp.where(both != 0, highest, -1).max(-1)


def paint_pc_hm(pc_dep: jax.Array, bbox: jax.Array, dep: jax.Array, thresh: jax.Array,
                valid: jax.Array, *, max_pc_dist: float, normalize_depth: bool = True,
                hm_to_box_ratio: float = 0.3) -> jax.Array:
  """The reference's pc_dep_to_hm for K objects of one frame, in order (last writer wins).

  Args:
    pc_dep: [H,W,3] pillar map (depth m, vx, vz). bbox: [K,4] output-space (x1, y1, x2, y2),
      possibly unclipped (NumPy slicing semantics). dep: [K] object depth (m). thresh: [K] half
      depth window (m). valid: [K] bool.
  Returns:
    pc_hm [H,W,3]: (depth / max_pc_dist if normalize_depth, vx, vz), 0 where nothing is painted.
  """
  h, w = pc_dep.shape[:2]
  x1, y1, x2, y2 = bbox[:, 0], bbox[:, 1], bbox[:, 2], bbox[:, 3]
  floor = lambda v: jnp.floor(v).astype(jnp.int32)
  ceil = lambda v: jnp.ceil(v).astype(jnp.int32)
  r0, r1 = python_slice(floor(y1), ceil(y2) + 1, h)
  c0, c1 = python_slice(floor(x1), ceil(x2) + 1, w)
  lo, hi = jnp.maximum(0.0, dep - thresh), dep + thresh
  idx = closest_in_frustum(pc_dep[..., 0], jnp.stack([r0, r1, c0, c1], -1), lo, hi)
  matched = valid & (idx >= 0)
  feat = pc_dep.reshape(h * w, 3)[jnp.maximum(idx, 0)]
  if normalize_depth:
    # A true division: XLA turns x / broadcast(c) into x * (1/c), an ulp off NumPy's x / c, so
    # the divisor is a full (batched under vmap) array hidden behind a barrier.
    divisor = lax.optimization_barrier(feat[:, 0] * 0 + max_pc_dist)
    feat = feat.at[:, 0].set(feat[:, 0] / divisor)
  # Centre rectangle: rows int(cy -+ r*h/2) inclusive, cols int(cx -+ r*w/2) plus one column.
  cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
  half_w, half_h = hm_to_box_ratio * (x2 - x1) / 2.0, hm_to_box_ratio * (y2 - y1) / 2.0
  pr0, pr1 = python_slice(_trunc_int(cy - half_h), _trunc_int(cy + half_h) + 1, h)
  pc0, pc1 = python_slice(_trunc_int(cx - half_w), _trunc_int(cx + half_w) + 2, w)
  # The barrier materialises the [K] rectangles: fused, XLA recomputes them per bitset element.
  rect, matched = lax.optimization_barrier((jnp.stack([pr0, pr1, pc0, pc1], -1), matched))
  writer = last_writer(rect, matched, (h, w))
  return jnp.where(writer[..., None] >= 0, feat[jnp.maximum(writer, 0)], 0.0)


# ----------------------------------------------------------------------------- objects
def corner_depths(dim: jax.Array, rot_y: jax.Array) -> jax.Array:
  """Camera-z of the 8 corners of boxes dim [K,3] (h, w, l) with yaw rot_y [K], centred at 0."""
  return geometry.box_corners(dim, jnp.zeros(dim.shape, dim.dtype), rot_y)[..., 2]


def dist_thresh(dim: jax.Array, rot_y: jax.Array, parity: bool) -> jax.Array:
  """Half depth window [K]: the reference's max(z) - min(z)/2 (parity) or (max - min)/2."""
  z = corner_depths(dim, rot_y)
  zmax, zmin = z.max(-1), z.min(-1)
  return zmax - zmin / 2.0 if parity else (zmax - zmin) / 2.0


def get_alpha(rot: jax.Array) -> jax.Array:
  """Observation angle from the 8-channel 2-bin rotation output [...,8] -> [...]."""
  alpha1 = jnp.arctan2(rot[..., 2], rot[..., 3]) - 0.5 * jnp.pi
  alpha2 = jnp.arctan2(rot[..., 6], rot[..., 7]) + 0.5 * jnp.pi
  return jnp.where(rot[..., 1] > rot[..., 5], alpha1, alpha2)


def nms(heat: jax.Array) -> jax.Array:
  """CenterNet's 3x3 max-pool NMS on [H,W,C] scores: non-peaks set to 0."""
  hmax = lax.reduce_window(heat, -jnp.inf, lax.max, (3, 3, 1), (1, 1, 1), 'SAME')
  return jnp.where(hmax == heat, heat, 0.0)


def gt_objects(boxes: types.Boxes, calib, trans_output, out_hw, fusion_cfg):
  """Training objects of one frame (docs/reference.md §3.3): GT boxes in output space, clipped.

  Args:
    boxes: Boxes of one frame (O objects, full-res). calib: [3,4]; trans_output: [2,3].
    out_hw: (Ho, Wo). fusion_cfg: config.fusion.
  Returns:
    bbox [O,4] output px, dep [O], thresh [O], valid [O].
  """
  h, w = out_hw
  x1, y1, x2, y2 = (boxes.bbox[:, i] for i in range(4))
  corners = jnp.stack([jnp.stack([x1, y1], -1), jnp.stack([x1, y2], -1),
                       jnp.stack([x2, y2], -1), jnp.stack([x2, y1], -1)], 1)   # [O,4,2]
  pts = geometry.affine_transform(corners, trans_output)
  lo, hi = pts.min(1), pts.max(1)
  bbox = jnp.stack([jnp.clip(lo[:, 0], 0, w - 1), jnp.clip(lo[:, 1], 0, h - 1),
                    jnp.clip(hi[:, 0], 0, w - 1), jnp.clip(hi[:, 1], 0, h - 1)], -1)
  valid = boxes.mask & (bbox[:, 2] > bbox[:, 0]) & (bbox[:, 3] > bbox[:, 1])
  if fusion_cfg.parity:
    ct_x = (bbox[:, 0] + bbox[:, 2]) / 2   # output px against full-res (cx, fx): the quirk
    thresh = dist_thresh(boxes.dim, geometry.alpha_to_rot_y(boxes.alpha, ct_x, calib), True)
  else:
    thresh = dist_thresh(boxes.dim, boxes.rot_y, False) * (1 + fusion_cfg.frustum_expansion)
  return bbox, boxes.depth, thresh, valid


def predicted_objects(outputs, calib, trans_output, k: int, fusion_cfg):
  """Inference objects of one frame (docs/reference.md §3.4): the top-K peaks of the primary heads.

  Args:
    outputs: {name: [Ho,Wo,C]} raw primary-head outputs (hm, wh, reg, dep, dim, rot).
    calib: [3,4]; trans_output: [2,3]; k: number of peaks; fusion_cfg: config.fusion.
  Returns:
    bbox [K,4] output px, dep [K], thresh [K], valid [K] (in descending score order).
  """
  parity = fusion_cfg.parity
  hm = outputs['hm']
  h, w, c = hm.shape
  scores = hm if parity else nms(jax.nn.sigmoid(hm))
  _, ind = lax.top_k(scores.reshape(-1), k)
  pix = ind // c
  gather = lambda name: outputs[name].reshape(h * w, -1)[pix]
  xs, ys = (pix % w).astype(jnp.float32), (pix // w).astype(jnp.float32)
  if parity:
    xs, ys = xs + 0.5, ys + 0.5
  else:
    reg = gather('reg')
    xs, ys = xs + reg[:, 0], ys + reg[:, 1]
  dep = 1.0 / (jax.nn.sigmoid(gather('dep')[:, 0]) + 1e-6) - 1.0
  wh = jnp.maximum(gather('wh'), 0.0)
  dim, alpha = gather('dim'), get_alpha(gather('rot'))
  bbox = jnp.stack([xs - wh[:, 0] / 2, ys - wh[:, 1] / 2, xs + wh[:, 0] / 2, ys + wh[:, 1] / 2], -1)
  expansion = 1 + fusion_cfg.frustum_expansion
  if parity:
    ct_x = (bbox[:, 0] + bbox[:, 2]) / 2
    thresh = dist_thresh(dim, geometry.alpha_to_rot_y(alpha, ct_x, calib), True) * expansion
    return bbox, dep, thresh, jnp.ones((k,), bool)
  bbox = jnp.clip(bbox, 0, jnp.array([w - 1, h - 1, w - 1, h - 1], jnp.float32))
  valid = (bbox[:, 2] > bbox[:, 0]) & (bbox[:, 3] > bbox[:, 1])
  ct = jnp.stack([bbox[:, 0] + bbox[:, 2], bbox[:, 1] + bbox[:, 3]], -1) / 2
  ct_full = geometry.affine_transform(ct, geometry.invert_affine(trans_output))
  thresh = dist_thresh(dim, geometry.alpha_to_rot_y(alpha, ct_full[:, 0], calib), False)
  return bbox, dep, thresh * expansion, valid


def fusion_pc_hm(pc_dep: jax.Array, calib: jax.Array, trans_output: jax.Array, config,
                 boxes: types.Boxes | None = None, outputs=None) -> jax.Array:
  """Batched frustum fusion: pc_hm [B,Ho,Wo,3] from GT boxes (training) or head outputs.

  Args:
    pc_dep: [B,Ho,Wo,3]; calib: [B,3,4] full-res; trans_output: [B,2,3] full-res -> output.
    config: the full config (uses config.fusion, config.data.max_pc_dist, config.decode.K).
    boxes: batched GT Boxes (full-res) -> the training path; else outputs: {name: [B,Ho,Wo,C]}
      raw primary-head outputs -> the inference path.
  """
  fc = config.fusion
  out_hw = pc_dep.shape[1:3]
  paint = functools.partial(paint_pc_hm, max_pc_dist=config.data.max_pc_dist,
                            normalize_depth=fc.normalize_depth, hm_to_box_ratio=fc.hm_to_box_ratio)

  def one(pc_dep, calib, trans_output, boxes, outputs):
    if boxes is not None:
      objects = gt_objects(boxes, calib, trans_output, out_hw, fc)
    else:
      objects = predicted_objects(outputs, calib, trans_output, config.decode.K, fc)
    return paint(pc_dep, *objects)

  if boxes is None and outputs is None:
    raise ValueError('fusion_pc_hm: pass GT `boxes` (training) or head `outputs` (inference)')
  outputs = None if boxes is not None else jax.lax.stop_gradient(outputs)
  return jax.vmap(one)(pc_dep.astype(jnp.float32), calib, trans_output, boxes, outputs)
