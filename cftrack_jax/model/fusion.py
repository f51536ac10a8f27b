"""Frustum association of radar pillars with objects -> the radar heatmap pc_hm, in the graph.

CenterFusion's middle-fusion step (reference digest, section 3). For each object (ground-truth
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

* Step 1-3 is a masked argmin in a fixed-size window (`WINDOW`, dynamic_slice at the ROI's
  origin), which covers most boxes; the ROIs that do not fit are done on the full map, `CHUNK`
  objects at a time, in a loop whose trip count is the number of such objects / CHUNK.
* Step 4, "last writer wins", is the highest object index whose rectangle covers a pixel. The
  rectangles are separable (rows x cols), so for blocks of 24 objects the sum over j of
  2^j * rows_j(y) * cols_j(x) is one small matmul, exact in float32, whose highest set bit
  (frexp) is the last writer of that block.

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
import jax.numpy as jnp
from jax import lax

from cftrack_jax import geometry
from cftrack_jax import types

WINDOW = (48, 96)     # (rows, cols) of the per-object ROI window on the output map
CHUNK = 8             # ROIs larger than WINDOW processed on the full map this many at a time
_BITS = 24            # objects per exact float32 bitmask block in `last_writer`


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
def _closest_in_window(depth, roi, lo, hi, size):
  """Flat index of the closest frustum pixel of one ROI, searched in a `size` window.

  depth: [H,W]; roi: [4] i32 (r0, r1, c0, c1) half-open; lo, hi: [] exclusive depth bounds.
  The window starts at the ROI origin (moved inside the map), so it holds the whole ROI when the
  ROI is no larger than `size`. Returns [] i32, -1 when no pixel qualifies.
  """
  h, w = depth.shape
  wh, ww = size
  r0, r1, c0, c1 = roi[0], roi[1], roi[2], roi[3]
  sr, sc = jnp.clip(r0, 0, h - wh), jnp.clip(c0, 0, w - ww)
  win = lax.dynamic_slice(depth, (sr, sc), (wh, ww))
  rows, cols = sr + jnp.arange(wh), sc + jnp.arange(ww)
  ok = ((rows >= r0) & (rows < r1))[:, None] & ((cols >= c0) & (cols < c1))[None, :]
  ok = ok & (win != 0) & (win > lo) & (win < hi)
  # Row-major argmin in two stages (a flat argmin over the window is ~5x slower on CPU): the
  # minimum of each row, the first row holding the overall minimum, its first column holding it.
  masked = jnp.where(ok, win, jnp.inf)
  row_min = masked.min(axis=1)
  best = row_min.min()
  y = jnp.argmax(row_min == best)
  x = jnp.argmax(lax.dynamic_index_in_dim(masked, y, 0, keepdims=False) == best)
  return jnp.where(best < jnp.inf, (sr + y) * w + sc + x, -1).astype(jnp.int32)


def closest_in_frustum(depth: jax.Array, roi: jax.Array, lo: jax.Array, hi: jax.Array,
                       window: tuple[int, int] = WINDOW, chunk: int = CHUNK) -> jax.Array:
  """For each object, the closest radar pixel in its ROI and depth window.

  Args:
    depth: [H,W] pillar depth map (0 = no radar). roi: [K,4] i32 (r0, r1, c0, c1) half-open pixel
      ranges. lo, hi: [K] exclusive depth bounds.
  Returns:
    [K] i32 flat pixel index y*W + x of the minimum depth (first in row-major order on ties),
    -1 where no pixel qualifies.
  """
  h, w = depth.shape
  size = (min(window[0], h), min(window[1], w))
  idx = jax.vmap(functools.partial(_closest_in_window, depth, size=size))(roi, lo, hi)
  if size == (h, w):
    return idx
  k = roi.shape[0]
  fits = (roi[:, 1] - roi[:, 0] <= size[0]) & (roi[:, 3] - roi[:, 2] <= size[1])
  num_big = jnp.sum(~fits)
  padded = -(-k // chunk) * chunk
  order = jnp.pad(jnp.argsort(fits, stable=True), (0, padded - k))   # large ROIs first
  full_map = jax.vmap(functools.partial(_closest_in_window, depth, size=(h, w)))

  def body(i, idx):
    pos = i * chunk + jnp.arange(chunk)
    sel = lax.dynamic_slice(order, (i * chunk,), (chunk,))
    res = full_map(roi[sel], lo[sel], hi[sel])
    return idx.at[jnp.where(pos < num_big, sel, k)].set(res, mode='drop')

  return lax.fori_loop(0, (num_big + chunk - 1) // chunk, body, idx)


def last_writer(rect: jax.Array, active: jax.Array, shape: tuple[int, int]) -> jax.Array:
  """Index of the last active object whose rectangle covers each pixel.

  Args:
    rect: [K,4] i32 (r0, r1, c0, c1) half-open. active: [K] bool. shape: (H, W).
  Returns:
    [H,W] i32 object index, -1 where no active rectangle covers the pixel.
  """
  h, w = shape
  k = rect.shape[0]
  ys, xs = jnp.arange(h), jnp.arange(w)
  rows = (ys >= rect[:, :1]) & (ys < rect[:, 1:2]) & active[:, None]          # [K,H]
  cols = (xs >= rect[:, 2:3]) & (xs < rect[:, 3:4])                            # [K,W]
  blocks = -(-k // _BITS)
  pad = ((0, blocks * _BITS - k), (0, 0))
  bits = 2.0 ** jnp.arange(_BITS, dtype=jnp.float32)
  rows = jnp.pad(rows, pad).reshape(blocks, _BITS, h) * bits[:, None]
  cols = jnp.pad(cols, pad).reshape(blocks, _BITS, w).astype(jnp.float32)
  masks = jnp.einsum('njh,njw->nhw', rows, cols, precision=lax.Precision.HIGHEST)  # exact ints
  _, exponent = jnp.frexp(masks)
  top = jnp.where(masks > 0, jnp.arange(blocks)[:, None, None] * _BITS + exponent - 1, -1)
  return top.max(axis=0).astype(jnp.int32)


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
  writer = last_writer(jnp.stack([pr0, pr1, pc0, pc1], -1), matched, (h, w))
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
  """Training objects of one frame (§3.3): GT boxes in output space, clipped.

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
  """Inference objects of one frame (§3.4): the top-K peaks of the primary heads.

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
