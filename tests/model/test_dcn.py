"""DCNv2 in pure JAX against a direct per-pixel, per-tap NumPy implementation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cftrack_jax.model import dcn


def np_bilinear(img, y, x):
  """DCNv2's dmcn_im2col_bilinear on one channel-last image [H,W,C] (zero outside)."""
  h, w, _ = img.shape
  if y <= -1 or y >= h or x <= -1 or x >= w:
    return np.zeros(img.shape[-1])
  y0, x0 = int(np.floor(y)), int(np.floor(x))
  ly, lx = y - y0, x - x0
  out = np.zeros(img.shape[-1])
  for yy, wy in ((y0, 1 - ly), (y0 + 1, ly)):
    for xx, wx in ((x0, 1 - lx), (x0 + 1, lx)):
      if 0 <= yy < h and 0 <= xx < w:
        out += wy * wx * img[yy, xx]
  return out


def np_deform_conv(x, offset, mask, kernel):
  """x [B,H,W,C], offset [B,H,W,9,2] (dy, dx), mask [B,H,W,9], kernel [3,3,C,O]."""
  b, h, w, _ = x.shape
  out = np.zeros((b, h, w, kernel.shape[-1]))
  for n in range(b):
    for i in range(h):
      for j in range(w):
        for t in range(9):
          ki, kj = divmod(t, 3)
          y = i - 1 + ki + offset[n, i, j, t, 0]
          xx = j - 1 + kj + offset[n, i, j, t, 1]
          v = np_bilinear(x[n], y, xx) * mask[n, i, j, t]
          out[n, i, j] += v @ kernel[ki, kj]
  return out


def test_deform_conv_matches_numpy_loops():
  rng = np.random.default_rng(0)
  b, h, w, c, o = 2, 5, 6, 3, 4
  x = rng.normal(size=(b, h, w, c)).astype(np.float32)
  offset = rng.normal(0, 1.5, (b, h, w, 9, 2)).astype(np.float32)   # many samples fall outside
  offset[0, 0, 0, 0] = [0.0, 0.0]                                     # integer positions too
  offset[0, 1, 1, 4] = [-2.0, 3.0]
  mask = rng.uniform(0, 1, (b, h, w, 9)).astype(np.float32)
  kernel = rng.normal(size=(3, 3, c, o)).astype(np.float32)
  got = jax.jit(dcn.deform_conv)(x, offset, mask, kernel)
  np.testing.assert_allclose(got, np_deform_conv(x, offset, mask, kernel), atol=1e-4)


def test_zero_offsets_unit_mask_is_a_convolution():
  rng = np.random.default_rng(1)
  x = rng.normal(size=(1, 7, 9, 5)).astype(np.float32)
  kernel = rng.normal(size=(3, 3, 5, 6)).astype(np.float32)
  got = dcn.deform_conv(x, np.zeros((1, 7, 9, 9, 2), np.float32), np.ones((1, 7, 9, 9), np.float32),
                        kernel)
  want = jax.lax.conv_general_dilated(x, kernel, (1, 1), [(1, 1), (1, 1)],
                                      dimension_numbers=('NHWC', 'HWIO', 'NHWC'))
  np.testing.assert_allclose(got, want, atol=1e-4)


def test_module_starts_as_half_masked_convolution():
  """conv_offset_mask is zero-initialised: offsets 0, mask sigmoid(0) = 1/2."""
  x = jnp.asarray(np.random.default_rng(2).normal(size=(1, 6, 6, 4)), jnp.float32)
  layer = dcn.ModulatedDeformConv(8)
  variables = jax.jit(layer.init)(jax.random.key(0, impl='rbg'), x)
  p = variables['params']
  assert p['conv_offset_mask']['kernel'].shape == (3, 3, 4, 27)
  assert not np.any(p['conv_offset_mask']['kernel']) and not np.any(p['conv_offset_mask']['bias'])
  want = 0.5 * jax.lax.conv_general_dilated(x, p['kernel'], (1, 1), [(1, 1), (1, 1)],
                                            dimension_numbers=('NHWC', 'HWIO', 'NHWC'))
  np.testing.assert_allclose(jax.jit(layer.apply)(variables, x), want + p['bias'], atol=1e-5)
  # Gradients reach the offsets through the bilinear weights.
  g = jax.jit(jax.grad(lambda v: layer.apply(v, x).sum()))(variables)
  assert np.abs(g['params']['conv_offset_mask']['kernel']).sum() > 0
