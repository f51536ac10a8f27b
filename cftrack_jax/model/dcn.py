"""Modulated deformable convolution (DCNv2) in pure JAX, no custom op.

A k x k DCNv2 samples its input at the regular grid position of each tap plus a learned
offset, weights each sample by a learned mask in (0, 1), and then applies an ordinary k x k
kernel to the k*k samples. Here the k*k sampled maps are gathered at once with a vectorised
bilinear interpolation (zero outside the image, as DCNv2's `dmcn_im2col_bilinear`), and the
kernel is one einsum over (tap, channel).

Layout (that of DCNv2's `DCN` module, so a torch checkpoint maps one to one): the offset branch
`conv_offset_mask` is a k x k convolution with 3*k*k outputs, zero-initialised: channels
[0, 2*k*k) are the offsets, interleaved (dy, dx) per tap in row-major tap order, channels
[2*k*k, 3*k*k) the mask logits (sigmoid). The main convolution has a bias.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

# torch's default Conv2d init, kaiming_uniform(a=sqrt(5)) = U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
torch_conv_init = nn.initializers.variance_scaling(1.0 / 3.0, 'fan_in', 'uniform')


def bilinear_gather(x: jax.Array, py: jax.Array, px: jax.Array) -> jax.Array:
  """Bilinear samples of x at real positions, zero outside the image.

  Args:
    x: [B,H,W,C] maps. py, px: [B,P] row / column positions (pixel centres at integers).
  Returns:
    [B,P,C]; each of the four neighbours outside the image contributes zero.
  """
  b, h, w, c = x.shape
  flat = x.reshape(b, h * w, c)
  y0, x0 = jnp.floor(py), jnp.floor(px)
  out = jnp.zeros(py.shape + (c,), x.dtype)
  for dy in (0, 1):
    for dx in (0, 1):
      yi, xi = y0 + dy, x0 + dx
      weight = (1 - jnp.abs(py - yi)) * (1 - jnp.abs(px - xi))
      inside = (yi >= 0) & (yi <= h - 1) & (xi >= 0) & (xi <= w - 1)
      idx = (jnp.clip(yi, 0, h - 1) * w + jnp.clip(xi, 0, w - 1)).astype(jnp.int32)
      values = jax.vmap(lambda f, i: f[i])(flat, idx)
      out = out + values * jnp.where(inside, weight, 0).astype(x.dtype)[..., None]
  return out


def deform_conv(x: jax.Array, offset: jax.Array, mask: jax.Array, kernel: jax.Array,
                dilation: int = 1) -> jax.Array:
  """Modulated deformable convolution, stride 1, 'same' padding (k-1)/2 * dilation.

  Args:
    x: [B,H,W,C]. offset: [B,H,W,k*k,2] (dy, dx) per tap, taps in row-major order.
    mask: [B,H,W,k*k] modulation (already through the sigmoid). kernel: [k,k,C,O] (HWIO).
  Returns:
    [B,H,W,O] = sum_{tap,c} kernel[tap,c,:] * mask[tap] * x(p + tap + offset[tap]).
  """
  b, h, w, c = x.shape
  k = kernel.shape[0]
  pad = (k - 1) // 2 * dilation
  taps = jnp.arange(k) * dilation - pad
  ty = jnp.repeat(taps, k)   # tap t = i*k + j -> row offset taps[i], column offset taps[j]
  tx = jnp.tile(taps, k)
  py = jnp.arange(h)[None, :, None, None] + ty + offset[..., 0]   # [B,H,W,k*k]
  px = jnp.arange(w)[None, None, :, None] + tx + offset[..., 1]
  cols = bilinear_gather(x, py.reshape(b, -1), px.reshape(b, -1)).reshape(b, h, w, k * k, c)
  cols = cols * mask[..., None].astype(x.dtype)
  return jnp.einsum('bhwtc,tco->bhwo', cols, kernel.reshape(k * k, c, -1).astype(x.dtype))


class ModulatedDeformConv(nn.Module):
  """DCNv2's `DCN` layer: conv_offset_mask (zero init) -> deformable k x k conv with bias.

  Attributes: features: output channels; kernel_size: k; dtype: compute dtype.
  """
  features: int
  kernel_size: int = 3
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    """x: [B,H,W,C] -> [B,H,W,features]."""
    k = self.kernel_size
    taps = k * k
    om = nn.Conv(3 * taps, (k, k), padding=[((k - 1) // 2,) * 2] * 2, dtype=self.dtype,
                 kernel_init=nn.initializers.zeros, bias_init=nn.initializers.zeros,
                 name='conv_offset_mask')(x)
    offset = om[..., :2 * taps].reshape(om.shape[:3] + (taps, 2)).astype(jnp.float32)
    mask = jax.nn.sigmoid(om[..., 2 * taps:].astype(jnp.float32))
    kernel = self.param('kernel', torch_conv_init, (k, k, x.shape[-1], self.features))
    bias = self.param('bias', nn.initializers.zeros, (self.features,))
    y = deform_conv(x.astype(self.dtype), offset, mask, kernel.astype(self.dtype))
    return y + bias.astype(self.dtype)
