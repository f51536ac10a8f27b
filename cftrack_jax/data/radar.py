"""CenterFusion's radar pillar map `pc_dep` (docs/reference.md §2.2 step 5 and §2.3).

Each radar point becomes a pillar 1.5 m tall (h, w, l = pillar_dims) standing UP from the point.
Its eight corners are projected with the full-res calib and mapped to the output map by
trans_output; corners outside the map are dropped, and the surviving ones give the pillar's size
(w, h) in output pixels (0 if at most one survives). The pillar is painted on rows
[round(max(v - h, 0)), round(v)) and columns [round(max(u - w/2, 0)), round(min(u + w/2, Wo))),
where (u, v) is the point in output pixels, with (depth, vx, vz). CenterFusion paints far to
near so that the nearest point wins; with points sorted by depth that is "the lowest index wins",
which we compute without a loop: list the pixels every pillar covers and take a scatter-min of
the point index per pixel.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from cftrack_jax.core import geometry
from cftrack_jax.core import types

_X, _Y, _Z = types.RADAR_FIELD['x'], types.RADAR_FIELD['y'], types.RADAR_FIELD['z']
_VX, _VZ = types.RADAR_FIELD['vx'], types.RADAR_FIELD['vz']
_U, _V = types.RADAR_FIELD['u'], types.RADAR_FIELD['v']


def inside_map(points: np.ndarray, out_size: tuple[int, int]) -> np.ndarray:
  """[...] True where points [...,2] lie strictly inside (0, W) x (0, H)."""
  w, h = out_size
  return ((points[..., 0] > 0) & (points[..., 0] < w) & (points[..., 1] > 0)
          & (points[..., 1] < h))


def output_points(radar: np.ndarray, radar_mask: np.ndarray, trans_output: np.ndarray,
                  out_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
  """Radar (u, v) mapped to output pixels [N,2] and the mask of those inside the map [N]."""
  uv = geometry.affine_transform(radar[:, [_U, _V]].astype(np.float64), trans_output)
  return uv, radar_mask & inside_map(uv, out_size)


def pillar_wh(xyz: np.ndarray, calib: np.ndarray, trans_output: np.ndarray,
              out_size: tuple[int, int], pillar_dims: Sequence[float] = (1.5, 0.2, 0.2)
              ) -> np.ndarray:
  """Output-pixel size (w, h) [N,2] of the pillars standing on points xyz [N,3] (camera frame)."""
  h = float(pillar_dims[0])
  n = xyz.shape[0]
  dims = np.broadcast_to(np.asarray(pillar_dims, np.float64), (n, 3))
  centre = xyz.astype(np.float64) - np.array([0.0, h / 2, 0.0])   # y points down: go up h/2
  corners = geometry.box_corners(dims, centre, np.zeros(n))         # [N,8,3]
  uv = geometry.affine_transform(geometry.project_to_image(corners, calib.astype(np.float64)),
                                 trans_output)                      # [N,8,2]
  keep = inside_map(uv, out_size)
  lo = np.where(keep[..., None], uv, np.inf).min(1)
  hi = np.where(keep[..., None], uv, -np.inf).max(1)
  return np.where(keep.sum(1, keepdims=True) > 1, hi - lo, 0.0)


def pc_dep_map(radar: np.ndarray, radar_mask: np.ndarray, calib: np.ndarray,
               trans_output: np.ndarray, out_size: tuple[int, int],
               pillar_dims: Sequence[float] = (1.5, 0.2, 0.2)) -> np.ndarray:
  """The pillar map pc_dep [Ho,Wo,3] f32 (depth m, vx, vz; 0 = empty).

  Args:
    radar: [N,F] points (types.RADAR_FEATURES), sorted by depth (nearest first wins a pixel);
    radar_mask: [N] bool; calib: [3,4] full-res; trans_output: [2,3] full-res -> output;
    out_size: (Wo, Ho); pillar_dims: (h, w, l) in metres.
  """
  wo, ho = out_size
  out = np.zeros((ho, wo, 3), np.float32)
  uv, keep = output_points(radar, radar_mask, trans_output, out_size)
  if not keep.any():
    return out
  idx_kept = np.flatnonzero(keep)
  uv = uv[idx_kept]
  wh = pillar_wh(radar[idx_kept][:, [_X, _Y, _Z]], calib, trans_output, out_size, pillar_dims)
  r0 = np.round(np.maximum(uv[:, 1] - wh[:, 1], 0)).astype(np.int64)
  r1 = np.round(uv[:, 1]).astype(np.int64)
  c0 = np.round(np.maximum(uv[:, 0] - wh[:, 0] / 2, 0)).astype(np.int64)
  c1 = np.round(np.minimum(uv[:, 0] + wh[:, 0] / 2, wo)).astype(np.int64)
  rows_n, cols_n = np.maximum(r1 - r0, 0), np.maximum(c1 - c0, 0)
  area = rows_n * cols_n
  if area.sum() == 0:
    return out
  # Every covered pixel as (pillar j, k-th pixel of its rectangle, row-major).
  j = np.repeat(np.arange(len(area)), area)
  k = np.arange(area.sum()) - np.repeat(np.cumsum(area) - area, area)
  pix = (r0[j] + k // cols_n[j]) * wo + c0[j] + k % cols_n[j]
  winner = np.full(ho * wo, len(area), np.int64)
  np.minimum.at(winner, pix, j)
  painted = winner < len(area)
  src = radar[idx_kept[winner[painted]]]
  flat = out.reshape(-1, 3)
  flat[painted] = src[:, [_Z, _VX, _VZ]]
  return out
