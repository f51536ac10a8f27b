"""Geometry shared by the data layer, the model and the tracker.

Every function works on NumPy arrays (host side, returns NumPy) and on jax arrays (inside jit,
returns jax), batched over leading axes. Conventions are those of types.py: camera frame x right,
y down, z forward; pixels (x, y); boxes (h, w, l) with their length along the box's own x axis;
`location` is the 3D box centre.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np


def _xp(*arrays):
  return jnp if any(isinstance(a, jax.Array) or isinstance(a, jax.core.Tracer)
                    for a in arrays) else np


# ----------------------------------------------------------------------------- affine maps
def get_affine_transform(center, scale, output_size, inv: bool = False, rot: float = 0.0):
  """CenterNet's affine map of a square of side `scale` around `center` onto `output_size`.

  Args:
    center: (x, y) in source pixels; scale: side of the source square (a float, or (sw, sh));
    output_size: (width, height) of the destination; inv: return destination -> source.
  Returns: [2,3] float32 NumPy matrix (host side only).
  """
  import cv2  # pylint: disable=g-import-not-at-top
  if np.isscalar(scale):
    scale = np.array([scale, scale], np.float32)
  src_w = float(scale[0])
  dst_w, dst_h = output_size
  rot_rad = np.pi * rot / 180
  sn, cs = np.sin(rot_rad), np.cos(rot_rad)
  src_dir = np.array([src_w * 0.5 * sn, -src_w * 0.5 * cs], np.float32)  # (0, -w/2) rotated
  dst_dir = np.array([0, dst_w * -0.5], np.float32)
  center = np.asarray(center, np.float32)
  src = np.zeros((3, 2), np.float32)
  dst = np.zeros((3, 2), np.float32)
  src[0], src[1] = center, center + src_dir
  dst[0] = [dst_w * 0.5, dst_h * 0.5]
  dst[1] = dst[0] + dst_dir
  src[2] = _third_point(src[0], src[1])
  dst[2] = _third_point(dst[0], dst[1])
  if inv:
    return cv2.getAffineTransform(dst, src).astype(np.float32)
  return cv2.getAffineTransform(src, dst).astype(np.float32)


def _third_point(a, b):
  d = a - b
  return b + np.array([-d[1], d[0]], np.float32)


def affine_transform(points, mat):
  """Applies a [...,2,3] affine map to points [...,P,2] (or [...,2]); returns the same shape."""
  xp = _xp(points, mat)
  points = xp.asarray(points)
  mat = xp.asarray(mat)
  single = points.ndim == mat.ndim - 1 and points.shape[-1] == 2 and points.ndim == 1
  p = points[None] if single else points
  out = xp.einsum('...ij,...pj->...pi', mat[..., :, :2], p) + mat[..., None, :, 2]
  return out[0] if single else out


def invert_affine(mat):
  """Inverse of a [...,2,3] affine map."""
  xp = _xp(mat)
  a = mat[..., :, :2]
  t = mat[..., :, 2:]
  a_inv = xp.linalg.inv(a)
  return xp.concatenate([a_inv, -a_inv @ t], axis=-1)


# ----------------------------------------------------------------------------- camera
def project_to_image(points, calib):
  """Pinhole projection. points [...,P,3] camera frame, calib [...,3,4] -> pixels [...,P,2]."""
  xp = _xp(points, calib)
  ones = xp.ones(points.shape[:-1] + (1,), points.dtype)
  hom = xp.concatenate([points, ones], axis=-1)
  uvw = xp.einsum('...ij,...pj->...pi', calib, hom)
  return uvw[..., :2] / uvw[..., 2:3]


def unproject_2d_to_3d(uv, depth, calib):
  """Inverse of project_to_image at a given depth: uv [...,2], depth [...], calib [...,3,4].

  Returns [...,3] camera-frame points (CenterNet's unproject_2d_to_3d, with the P[:,3] terms).
  """
  xp = _xp(uv, depth, calib)
  z = depth - calib[..., 2, 3]
  x = (uv[..., 0] * depth - calib[..., 0, 3] - calib[..., 0, 2] * z) / calib[..., 0, 0]
  y = (uv[..., 1] * depth - calib[..., 1, 3] - calib[..., 1, 2] * z) / calib[..., 1, 1]
  return xp.stack([x, y, z], axis=-1)


def wrap_angle(a):
  """Wraps angles to [-pi, pi)."""
  xp = _xp(a)
  return xp.mod(a + math.pi, 2 * math.pi) - math.pi


def rot_y_to_alpha(rot_y, u, calib):
  """Observation angle alpha from the yaw and the full-res column u of the centre."""
  xp = _xp(rot_y, u, calib)
  return wrap_angle(rot_y - xp.arctan2(u - calib[..., 0, 2], calib[..., 0, 0]))


def alpha_to_rot_y(alpha, u, calib):
  """Yaw from the observation angle alpha and the full-res column u of the centre."""
  xp = _xp(alpha, u, calib)
  return wrap_angle(alpha + xp.arctan2(u - calib[..., 0, 2], calib[..., 0, 0]))


def box_corners(dim, location, rot_y):
  """Corners [...,8,3] of 3D boxes dim [...,3] (h, w, l), centre location [...,3], yaw rot_y [...].

  Corner order: the four bottom corners (y = +h/2, counter-clockwise seen from above starting at
  (+l/2, +w/2)), then the four top ones.
  """
  xp = _xp(dim, location, rot_y)
  h, w, l = dim[..., 0:1], dim[..., 1:2], dim[..., 2:3]
  sx = xp.asarray([1, 1, -1, -1, 1, 1, -1, -1], np.float32)
  sy = xp.asarray([1, 1, 1, 1, -1, -1, -1, -1], np.float32)
  sz = xp.asarray([1, -1, -1, 1, 1, -1, -1, 1], np.float32)
  x = sx * l / 2
  y = sy * h / 2
  z = sz * w / 2
  c, s = xp.cos(rot_y)[..., None], xp.sin(rot_y)[..., None]
  # Rotation about the camera y axis: [c 0 s; 0 1 0; -s 0 c].
  xr = c * x + s * z
  zr = -s * x + c * z
  return xp.stack([xr, y, zr], axis=-1) + location[..., None, :]


def rot_y_from_rotation_matrix(rot):
  """Camera-frame yaw of a box from its [...,3,3] rotation matrix (CenterFusion's convention)."""
  xp = _xp(rot)
  return -xp.arctan2(rot[..., 2, 0], rot[..., 0, 0])


# ----------------------------------------------------------------------------- frames
def transform_points(mat, points):
  """Applies [...,4,4] homogeneous transforms to points [...,P,3]."""
  xp = _xp(mat, points)
  return xp.einsum('...ij,...pj->...pi', mat[..., :3, :3], points) + mat[..., None, :3, 3]


def rotate_vectors(mat, vectors):
  """Applies the rotation part of [...,4,4] transforms to vectors [...,P,3]."""
  xp = _xp(mat, vectors)
  return xp.einsum('...ij,...pj->...pi', mat[..., :3, :3], vectors)


def yaw_quaternion(rot_y, cam_to_global_rot):
  """Global-frame orientation quaternion (w, x, y, z) of camera-frame boxes with yaw rot_y [...].

  cam_to_global_rot: [...,3,3]. The box's rotation in the camera frame is a rotation by rot_y about
  the camera y axis; the result is cam_to_global_rot @ R_y(rot_y) as a unit quaternion.
  """
  xp = _xp(rot_y, cam_to_global_rot)
  c, s = xp.cos(rot_y), xp.sin(rot_y)
  zero, one = xp.zeros_like(c), xp.ones_like(c)
  r_y = xp.stack([xp.stack([c, zero, s], -1), xp.stack([zero, one, zero], -1),
                  xp.stack([-s, zero, c], -1)], -2)
  return rotation_matrix_to_quaternion(cam_to_global_rot @ r_y)


def rotation_matrix_to_quaternion(r):
  """[...,3,3] rotation matrices -> [...,4] unit quaternions (w, x, y, z), w >= 0."""
  xp = _xp(r)
  m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
  # Four candidate formulas, pick the numerically best per element (Shepperd's method).
  t = xp.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                1 - m00 - m11 + m22], -1)
  k = xp.argmax(t, axis=-1)
  q0 = xp.stack([t[..., 0], r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                 r[..., 1, 0] - r[..., 0, 1]], -1)
  q1 = xp.stack([r[..., 2, 1] - r[..., 1, 2], t[..., 1], r[..., 1, 0] + r[..., 0, 1],
                 r[..., 0, 2] + r[..., 2, 0]], -1)
  q2 = xp.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] + r[..., 0, 1], t[..., 2],
                 r[..., 2, 1] + r[..., 1, 2]], -1)
  q3 = xp.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0],
                 r[..., 2, 1] + r[..., 1, 2], t[..., 3]], -1)
  qs = xp.stack([q0, q1, q2, q3], -2)
  q = xp.take_along_axis(qs, k[..., None, None], axis=-2)[..., 0, :]
  q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
  return q * xp.where(q[..., :1] < 0, -1.0, 1.0)


# ----------------------------------------------------------------------------- heatmaps
def gaussian_radius(height, width, min_overlap: float = 0.7):
  """CornerNet's Gaussian radius for a box of (height, width) (CenterNet's three-case formula)."""
  xp = _xp(height, width)
  a1 = 1
  b1 = height + width
  c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
  r1 = (b1 + xp.sqrt(b1 ** 2 - 4 * a1 * c1)) / 2
  a2 = 4
  b2 = 2 * (height + width)
  c2 = (1 - min_overlap) * width * height
  r2 = (b2 + xp.sqrt(b2 ** 2 - 4 * a2 * c2)) / 2
  a3 = 4 * min_overlap
  b3 = -2 * min_overlap * (height + width)
  c3 = (min_overlap - 1) * width * height
  r3 = (b3 + xp.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
  return xp.minimum(xp.minimum(r1, r2), r3)


def draw_gaussians(shape, centers, radii, peaks, mask):
  """Max-merged CenterNet ('umich') Gaussians on one map, vectorised over the objects.

  Args:
    shape: (H, W) of the map. centers: [O,2] integer-valued (x, y). radii: [O] integer-valued
    radius r (sigma = (2r+1)/6, support clipped to the (2r+1)^2 square). peaks: [O] peak value.
    mask: [O] bool.
  Returns: [O,H,W] per-object maps; take `.max(0)` (or a per-class max) to merge, or use
  splat_gaussians, which gives the merged map at the cost of the Gaussians' support only.
  """
  h, w = shape
  xp = _xp(centers, radii, peaks)
  ys = xp.arange(h, dtype=np.float32)[None, :, None]
  xs = xp.arange(w, dtype=np.float32)[None, None, :]
  cx = centers[:, 0, None, None]
  cy = centers[:, 1, None, None]
  r = radii[:, None, None]
  sigma = (2 * r + 1) / 6
  dx, dy = xs - cx, ys - cy
  g = xp.exp(-(dx * dx + dy * dy) / (2 * sigma * sigma))
  g = xp.where(g < np.finfo(np.float32).eps, 0.0, g)  # CenterNet zeroes h < eps * max (max = 1)
  inside = (xp.abs(dx) <= r) & (xp.abs(dy) <= r)
  return xp.where(inside & mask[:, None, None], g * peaks[:, None, None], 0.0)


def splat_gaussians(shape, centers, radii, peaks, mask, channel=None, num_channels: int = 1,
                    tile: int = 16, page: int | None = None):
  """The per-channel max-merge of draw_gaussians, evaluated only on the Gaussians' support.

  Object o is non-zero only on the (2r+1)^2 square around its centre, so only that square,
  clipped to the map, is evaluated: it is cut into tile x tile windows, the windows of all
  objects are numbered one after the other (a cumsum of their counts), and they are drawn
  `page` windows at a time, each page scatter-maxed into the map (exact and order-free). A
  window that would stick out of the map is shifted back inside, and its pixels outside the
  object's square write 0 (a no-op for the max). A lax.while_loop runs as many pages as the
  objects need, so any number and size of objects is drawn exactly, at a cost proportional to
  the drawn area (usually one page) rather than to O x H x W. Every pixel is computed by the
  float32 expression of draw_gaussians, so for peaks >= 0 the result is bit-identical to

    max(0, max over {o : mask[o] and channel[o] == c} of draw_gaussians(...)[o])   for each c.

  Args:
    shape: (H, W) static. centers: [O,2] integer-valued (x, y), anywhere (also off the map).
    radii: [O] integer-valued r >= 0. peaks: [O] >= 0. mask: [O] bool.
    channel: [O] int channel of each object, None for all on channel 0 (objects with a channel
      outside [0, num_channels) are dropped, as by a one-hot). num_channels: C, static.
    tile: window side, static (clipped to the map). page: windows per step, static (default:
      twice the map area, in windows).
  Returns: [H,W,C] f32.
  """
  h, w = shape
  radii = jnp.asarray(radii, jnp.float32)
  if radii.shape[0] == 0:
    return jnp.zeros((h, w, num_channels), jnp.float32)
  tile = min(tile, h, w)
  page = page or max(1, -(-2 * h * w // (tile * tile)))
  centers = jnp.asarray(centers, jnp.float32)
  peaks, mask = jnp.asarray(peaks, jnp.float32), jnp.asarray(mask, bool)
  channel = jnp.zeros(radii.shape, jnp.int32) if channel is None else jnp.asarray(channel)
  ci, ri = centers.astype(jnp.int32), radii.astype(jnp.int32)
  lo = jnp.maximum(ci - ri[:, None], 0)                                    # [O,2] (x, y)
  hi = jnp.minimum(ci + ri[:, None], jnp.array([w - 1, h - 1], jnp.int32))
  counts = jnp.maximum(hi - lo + 1, 0)
  k = -(-counts // tile)                                                   # windows per axis
  n = jnp.where(mask, k[:, 0] * k[:, 1], 0)
  ends = jnp.cumsum(n)
  sigma = (2 * radii + 1) / 6
  two_s2 = 2 * sigma * sigma
  eps = np.finfo(np.float32).eps
  offs = jnp.arange(tile, dtype=jnp.int32)

  def draw_page(q, acc):
    p = q * page + jnp.arange(page, dtype=jnp.int32)                      # [P] window ids
    o = jnp.minimum(jnp.searchsorted(ends, p, side='right'), radii.shape[0] - 1)
    local = p - (ends[o] - n[o])
    kx = jnp.maximum(k[o, 0], 1)
    start = lo[o] + jnp.stack([local % kx, local // kx], -1) * tile        # [P,2]
    start = jnp.minimum(start, jnp.array([w - tile, h - tile], jnp.int32))
    xs = start[:, 0, None] + offs                                          # [P,T]
    ys = start[:, 1, None] + offs
    dx = xs.astype(jnp.float32) - centers[o, 0, None]
    dy = ys.astype(jnp.float32) - centers[o, 1, None]
    g = jnp.exp(-(dx[:, None, :] * dx[:, None, :] + dy[:, :, None] * dy[:, :, None])
                / two_s2[o, None, None])
    g = jnp.where(g < eps, 0.0, g)  # as draw_gaussians
    inx = (xs >= lo[o, 0, None]) & (xs <= hi[o, 0, None])
    iny = (ys >= lo[o, 1, None]) & (ys <= hi[o, 1, None])
    inside = inx[:, None, :] & iny[:, :, None] & (p < ends[-1])[:, None, None]
    vals = jnp.where(inside, g * peaks[o, None, None], 0.0)
    idx = jnp.stack([start[:, 1], start[:, 0], channel[o]], -1)
    dn = jax.lax.ScatterDimensionNumbers(update_window_dims=(1, 2), inserted_window_dims=(2,),
                                         scatter_dims_to_operand_dims=(0, 1, 2))
    return jax.lax.scatter_max(acc, idx, vals, dn, indices_are_sorted=False, unique_indices=False,
                               mode='drop')

  n_pages = -(-ends[-1] // page)
  acc = jnp.zeros((h, w, num_channels), jnp.float32)
  _, acc = jax.lax.while_loop(lambda s: s[0] < n_pages, lambda s: (s[0] + 1, draw_page(*s)),
                              (jnp.int32(0), acc))
  return acc


def camera_boxes_to_global(location, dim, rot_y, velocity, cam_to_ego, ego_to_global):
  """Camera-frame boxes -> the nuScenes global frame of the results format.

  Args:
    location: [...,K,3] box centres; dim: [...,K,3] (h, w, l); rot_y: [...,K]; velocity: [...,K,3]
      camera frame; cam_to_ego, ego_to_global: [...,4,4].
  Returns:
    translation [...,K,3], size [...,K,3] as nuScenes (w, l, h), rotation [...,K,4] quaternion
    (w, x, y, z), velocity [...,K,2] global (vx, vy).
  """
  xp = _xp(location, dim, rot_y, velocity, cam_to_ego, ego_to_global)
  cam_to_global = ego_to_global @ cam_to_ego
  translation = transform_points(cam_to_global, location)
  vel = rotate_vectors(cam_to_global, velocity)[..., :2]
  # nuScenes boxes have their length along their own x axis and height along z; the camera-frame
  # box (length along camera x at rot_y = 0, height along camera y) is that box rotated by
  # R_y(rot_y) @ B, where B maps box axes (x, y, z) to camera axes (x, -z... ) as below.
  box_to_cam = xp.asarray([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float32)
  c, s = xp.cos(rot_y), xp.sin(rot_y)
  zero, one = xp.zeros_like(c), xp.ones_like(c)
  r_y = xp.stack([xp.stack([c, zero, s], -1), xp.stack([zero, one, zero], -1),
                  xp.stack([-s, zero, c], -1)], -2)
  rot = cam_to_global[..., None, :3, :3] @ r_y @ box_to_cam
  quat = rotation_matrix_to_quaternion(rot)
  size = xp.stack([dim[..., 1], dim[..., 2], dim[..., 0]], -1)
  return translation, size, quat, vel
