"""CenterNet / CenterTrack / CenterFusion training augmentation (docs/reference.md §1.3-1.4, §1.6).

All functions are pure NumPy on the host and draw from an explicit `np.random.Generator`, so an
example is a deterministic function of (seed, index). Geometry stays in full-res pixels: a flip
mirrors the full-res image and everything measured in it, and the crop / scale is the affine map
`get_affine_transform(c, s, size)` that the caller applies to the image (and the target renderer to
the boxes).
"""

from __future__ import annotations

import cv2
import numpy as np

from cftrack_jax.core import geometry
from cftrack_jax.core import types

# CenterNet's PCA lighting statistics (ImageNet, BGR order).
EIG_VAL = np.array([0.2141788, 0.01817699, 0.00752232], np.float32)
EIG_VEC = np.array([[-0.58752847, -0.69563484, 0.41340352],
                    [-0.5832747, 0.00994535, -0.81221408],
                    [-0.56089297, 0.71832671, 0.41158938]], np.float32)
CROP_SCALES = np.arange(0.6, 1.4, 0.1)   # CenterTrack's random-crop scales 0.6 .. 1.3


def border(border_px: int, size: int) -> int:
  """CenterNet's _get_border: halve the border until it leaves an interval to draw from."""
  i = 1
  while size - border_px // i <= border_px // i:
    i *= 2
  return border_px // i


def shift_scale(rng: np.random.Generator, center: np.ndarray, s: float, shift: float,
                scale: float) -> tuple[np.ndarray, float]:
  """The not_rand_crop branch: c += s * clip(N * shift, +-2 shift) per axis and
  aug_s = clip(N * scale + 1, 1 - scale, 1 + scale)."""
  c = np.array(center, np.float32)
  c[0] += s * np.clip(rng.standard_normal() * shift, -2 * shift, 2 * shift)
  c[1] += s * np.clip(rng.standard_normal() * shift, -2 * shift, 2 * shift)
  aug_s = float(np.clip(rng.standard_normal() * scale + 1, 1 - scale, 1 + scale))
  return c, aug_s


def random_crop(rng: np.random.Generator, width: int, height: int) -> tuple[np.ndarray, float]:
  """The random-crop branch: aug_s in {0.6, ..., 1.3}, c uniform inside a 128 px border."""
  aug_s = float(rng.choice(CROP_SCALES))
  wb, hb = border(128, width), border(128, height)
  c = np.array([rng.integers(wb, width - wb), rng.integers(hb, height - hb)], np.float32)
  return c, aug_s


def draw_affine(rng: np.random.Generator, aug, width: int, height: int
                ) -> tuple[np.ndarray, float, float]:
  """(c, s, aug_s) of a training example (cfg.data.aug: not_rand_crop, shift, scale)."""
  s = float(max(width, height))
  if aug.not_rand_crop:
    c, aug_s = shift_scale(rng, np.array([width / 2, height / 2]), s, aug.shift, aug.scale)
  else:
    c, aug_s = random_crop(rng, width, height)
  return c, s * aug_s, aug_s


def flip_boxes(boxes: types.Boxes, width: int) -> types.Boxes:
  """Mirrors NumPy Boxes in a full-res image of `width` (CenterTrack's _flip_anns,
  docs/reference.md §1.4).

  bbox and centre x -> W - 1 - x; alpha -> pi - alpha (alpha > 0) or -pi - alpha; rot_y -> the
  mirrored yaw pi - rot_y (wrapped); location x and the camera-frame velocity x negated.
  """
  m = np.asarray(boxes.mask)
  bbox = np.array(boxes.bbox)
  bbox[:, [0, 2]] = np.where(m[:, None], width - 1 - bbox[:, [2, 0]], bbox[:, [0, 2]])
  center = np.array(boxes.center)
  center[:, 0] = np.where(m, width - 1 - center[:, 0], center[:, 0])
  alpha = np.asarray(boxes.alpha)
  alpha = np.where(m, np.where(alpha > 0, np.pi - alpha, -np.pi - alpha), alpha)
  rot_y = np.asarray(boxes.rot_y)
  rot_y = np.where(m, geometry.wrap_angle(np.pi - rot_y), rot_y)
  neg_x = np.array([-1, 1, 1], np.float32)
  return boxes.replace(
      bbox=bbox.astype(np.float32), center=center.astype(np.float32),
      alpha=alpha.astype(np.float32), rot_y=rot_y.astype(np.float32),
      location=(np.asarray(boxes.location) * neg_x).astype(np.float32),
      velocity=(np.asarray(boxes.velocity) * neg_x).astype(np.float32))


def flip_radar(radar: np.ndarray, width: int) -> np.ndarray:
  """Mirrors radar points [N,F]: x and vx negated, u -> W - 1 - u (CenterFusion,
  docs/reference.md §1.4)."""
  out = np.array(radar)
  f = types.RADAR_FIELD
  out[:, f['x']] *= -1
  out[:, f['vx']] *= -1
  out[:, f['u']] = width - 1 - out[:, f['u']]
  return out


def transform_boxes_2d(boxes: types.Boxes, mat: np.ndarray) -> types.Boxes:
  """Applies a [2,3] axis-aligned affine map to the 2D fields (bbox, center) of NumPy Boxes."""
  def apply(p):
    return p @ mat[:, :2].T + mat[:, 2]
  bbox = np.asarray(boxes.bbox)
  a, b = apply(bbox[:, :2]), apply(bbox[:, 2:])
  bbox = np.concatenate([np.minimum(a, b), np.maximum(a, b)], -1)
  m = np.asarray(boxes.mask)[:, None]
  return boxes.replace(
      bbox=np.where(m, bbox, boxes.bbox).astype(np.float32),
      center=np.where(m, apply(np.asarray(boxes.center)), boxes.center).astype(np.float32))


def color_aug(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
  """CenterNet's colour augmentation on a uint8 BGR image [H,W,3] -> uint8.

  Brightness, contrast and saturation (each alpha = 1 + U(-0.4, 0.4)) in a random order, blended
  with the grey image and its mean taken from the input, then PCA lighting (sigma 0.1), on [0, 1]
  values. Every step is affine in (image, grey), so the composition is tracked as
  a * image + b * grey + c and applied in one pass.
  """
  img = image.astype(np.float32)
  gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)             # [0, 255]
  gray_mean = float(gray.mean()) / 255
  a, b, c = 1.0, 0.0, np.zeros(3, np.float32)              # on [0, 1] values
  for op in rng.permutation(3):
    t = 1.0 + rng.uniform(-0.4, 0.4)
    if op == 0:      # brightness: x * t
      a, b, c = a * t, b * t, c * t
    elif op == 1:    # contrast: x * t + mean(grey) * (1 - t)
      a, b, c = a * t, b * t, c * t + gray_mean * (1 - t)
    else:            # saturation: x * t + grey * (1 - t)
      a, b, c = a * t, b * t + (1 - t), c * t
  c = c + EIG_VEC @ (EIG_VAL * rng.normal(scale=0.1, size=3).astype(np.float32))
  out = cv2.addWeighted(img, a, cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR), b, 0.0)
  out += (255 * c + 0.5).astype(np.float32)
  return np.clip(out, 0, 255, out=out).astype(np.uint8)


def warp(image: np.ndarray, trans: np.ndarray, size: tuple[int, int]) -> np.ndarray:
  """The full-res image warped by a [2,3] affine map into `size` = (W, H) (bilinear)."""
  return cv2.warpAffine(image, trans, size, flags=cv2.INTER_LINEAR)


def decode_factor(trans: np.ndarray) -> int:
  """The largest JPEG reduction in {1, 2, 4, 8} that keeps at least the affine's resolution."""
  scale = float(np.hypot(trans[0, 0], trans[1, 0]))     # destination px per full-res px
  return max([r for r in (1, 2, 4, 8) if r * scale <= 1.0 + 1e-6], default=1)


def warp_encoded(decode, trans: np.ndarray, size: tuple[int, int], flip: bool, width: int
                 ) -> np.ndarray:
  """Decodes (reduced where the affine allows) and warps a full-res image, flip included.

  decode(r) -> the image decoded at 1/r; the map applied is trans . flip . reduced->full-res,
  the same picture as flipping the full-res image and warping it by `trans`.
  """
  r = decode_factor(trans)
  reduced_to_full = np.array([[r, 0, (r - 1) / 2], [0, r, (r - 1) / 2], [0, 0, 1]])
  mirror = np.array([[-1, 0, width - 1], [0, 1, 0], [0, 0, 1]]) if flip else np.eye(3)
  full = np.concatenate([trans.astype(np.float64), [[0, 0, 1]]], 0)
  return warp(decode(r), (full @ mirror @ reduced_to_full)[:2], size)
