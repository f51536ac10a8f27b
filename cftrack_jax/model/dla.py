"""DLA-34 backbone with the DLAUp + IDAUp neck (CenterNet's DLASeg), NHWC.

The backbone is a Deep Layer Aggregation network: a stem (`base_layer`, 7x7), two plain conv
levels and four `Tree` levels of BasicBlocks whose outputs are merged by `Root` 1x1 convs; the
levels give features at strides 1, 2, 4, 8, 16 and 32. CenterTrack adds the previous image and the
previous-detection heatmap through their own 7x7 stems, summed with `base_layer`'s output.

The neck upsamples and merges the strides 4..32 features back to stride 4 (`DLAUp`, a cascade of
`IDAUp`s) and merges that pyramid once more (`ida_up`), giving channels[2] features at stride 4.
Each IDAUp step is `node(up(proj(coarse)) + fine)` where `up` is a depthwise transposed conv with
a bilinear init (trainable) and proj/node are either DCNv2 3x3 + BN + ReLU ('dcn', the paper) or
1x1 conv + BN + ReLU ('conv').

Module names follow the torch reference (base_layer, level0..5, tree1/tree2/root/project,
dla_up.ida_0..2, ida_up, proj_i/up_i/node_i), so the parameter tree reads like its state dict.
Backbone convs are bias-free with the DLA init (He normal, fan_out); BatchNorm momentum 0.9
(torch's 0.1), eps 1e-5.
"""

from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from cftrack_jax.model import dcn

he_fan_out = nn.initializers.variance_scaling(2.0, 'fan_out', 'normal')


def batch_norm(train: bool, dtype, name: str | None = None) -> nn.BatchNorm:
  return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, dtype=dtype,
                      name=name)


class ConvBN(nn.Module):
  """Bias-free conv (torch padding k//2) + BatchNorm (+ ReLU)."""
  features: int
  kernel_size: int = 3
  stride: int = 1
  relu: bool = True
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    k = self.kernel_size
    x = nn.Conv(self.features, (k, k), (self.stride, self.stride), padding=[(k // 2, k // 2)] * 2,
                use_bias=False, kernel_init=he_fan_out, dtype=self.dtype, name='conv')(x)
    x = batch_norm(train, self.dtype, 'bn')(x)
    return nn.relu(x) if self.relu else x


class BasicBlock(nn.Module):
  """Two 3x3 ConvBNs with a residual: relu(bn2(conv2(relu(bn1(conv1 x)))) + residual)."""
  features: int
  stride: int = 1
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x, residual, train):
    y = ConvBN(self.features, 3, self.stride, dtype=self.dtype, name='conv1')(x, train)
    y = ConvBN(self.features, 3, 1, relu=False, dtype=self.dtype, name='conv2')(y, train)
    return nn.relu(y + residual)


class Root(nn.Module):
  """1x1 ConvBN + ReLU over the concatenated children (no residual, as dla34)."""
  features: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, children: Sequence[jax.Array], train: bool) -> jax.Array:
    return ConvBN(self.features, 1, dtype=self.dtype, name='conv')(
        jnp.concatenate(children, axis=-1), train)


class Tree(nn.Module):
  """A DLA tree of `levels` levels (HDA) with BasicBlock leaves.

  downsample = MaxPool(stride); project = 1x1 ConvBN when the width changes; with level_root the
  downsampled input joins the root. For levels > 1 the projected residual is computed but not
  used, exactly as in the reference (its parameters exist there too).
  """
  levels: int
  features: int
  stride: int = 1
  level_root: bool = False
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x, train, children=None):
    children = [] if children is None else list(children)
    s = self.stride
    bottom = nn.max_pool(x, (s, s), (s, s)) if s > 1 else x
    residual = bottom
    if x.shape[-1] != self.features:
      residual = ConvBN(self.features, 1, relu=False, dtype=self.dtype, name='project')(
          bottom, train)
    if self.level_root:
      children.append(bottom)
    if self.levels == 1:
      x1 = BasicBlock(self.features, s, self.dtype, name='tree1')(x, residual, train)
      x2 = BasicBlock(self.features, 1, self.dtype, name='tree2')(x1, x1, train)
      return Root(self.features, self.dtype, name='root')([x2, x1, *children], train)
    x1 = Tree(self.levels - 1, self.features, s, dtype=self.dtype, name='tree1')(x, train)
    children.append(x1)
    return Tree(self.levels - 1, self.features, 1, dtype=self.dtype, name='tree2')(
        x1, train, children)


class DLA(nn.Module):
  """DLA backbone with CenterTrack's pre_img / pre_hm stems.

  Returns the six level outputs [B,H/2^i,W/2^i,channels[i]], i = 0..5.
  """
  levels: Sequence[int]
  channels: Sequence[int]
  pre_img: bool = False
  pre_hm: bool = False
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, image, pre_image=None, pre_hm=None, train=False):
    ch, dt = self.channels, self.dtype
    x = ConvBN(ch[0], 7, dtype=dt, name='base_layer')(image, train)
    if self.pre_img:
      x = x + ConvBN(ch[0], 7, dtype=dt, name='pre_img_layer')(pre_image, train)
    if self.pre_hm:
      x = x + ConvBN(ch[0], 7, dtype=dt, name='pre_hm_layer')(pre_hm, train)
    outs = []
    for lvl in (0, 1):
      for i in range(self.levels[lvl]):
        stride = 2 if (lvl == 1 and i == 0) else 1
        x = ConvBN(ch[lvl], 3, stride, dtype=dt, name=f'level{lvl}_{i}')(x, train)
      outs.append(x)
    for lvl in range(2, 6):
      x = Tree(self.levels[lvl], ch[lvl], 2, level_root=lvl > 2, dtype=dt,
               name=f'level{lvl}')(x, train)
      outs.append(x)
    return outs


def bilinear_up_kernel(factor: int, channels: int) -> np.ndarray:
  """The [2f,2f,1,C] bilinear upsampling kernel of CenterNet's fill_up_weights."""
  k = 2 * factor
  f = math.ceil(k / 2)
  c = (2 * f - 1 - f % 2) / (2.0 * f)
  t = 1 - np.abs(np.arange(k) / f - c)
  w = np.outer(t, t).astype(np.float32)
  return np.broadcast_to(w[:, :, None, None], (k, k, 1, channels)).copy()


def _up_taps(factor: int) -> list[list[tuple[int, int]]]:
  """Per output phase r (output index f*q + r), the two (input offset, kernel index) taps.

  torch's transposed conv: y[o] = sum_i x[i] w[o + p - f*i] over 0 <= o + p - f*i < 2f, with
  p = f // 2, so output f*q + r reads the inputs q + d for the two d that keep the kernel
  index f*(-d) + r + p inside the kernel.
  """
  p = factor // 2
  return [[(0, r + p), (-1, factor + r + p)] if r + p < factor else
          [(1, r + p - factor), (0, r + p)] for r in range(factor)]


def transposed_depthwise_up(x: jax.Array, kernel: jax.Array, factor: int) -> jax.Array:
  """torch ConvTranspose2d(C, C, 2f, stride f, padding f//2, groups=C): [B,H,W,C] -> [B,fH,fW,C].

  Computed phase by phase: each of the f x f output phases is a sum of 2 x 2 shifted copies of
  the input times one kernel tap per channel. The same numbers as the dilated grouped
  convolution (jax.lax.conv_general_dilated with lhs_dilation and feature_group_count=C), which
  XLA's CPU backend runs ~50x slower (its gradient too): there it was the largest share of the
  small config's train step.

  Args:
    x: [B,H,W,C]. kernel: [2f,2f,1,C] in torch's orientation. factor: f, even.
  """
  if factor < 2 or factor % 2:
    raise ValueError(f'UpConv: the upsampling factor must be even, got {factor}')
  b, h, w, c = x.shape
  xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
  taps = _up_taps(factor)

  def phase(ry, rx):
    return sum(xp[:, 1 + dy:1 + dy + h, 1 + dx:1 + dx + w] * kernel[ky, kx, 0]
               for dy, ky in taps[ry] for dx, kx in taps[rx])

  rows = [jnp.stack([phase(ry, rx) for rx in range(factor)], 3) for ry in range(factor)]
  return jnp.stack(rows, 2).reshape(b, h * factor, w * factor, c)   # [B,H,f,W,f,C] interleaved


class UpConv(nn.Module):
  """torch ConvTranspose2d(C, C, 2f, stride f, padding f//2, groups=C, bias=False), NHWC.

  kernel [2f,2f,1,C] is in torch's transposed-conv orientation (bilinear init, trainable, as
  CenterNet's fill_up_weights); see `transposed_depthwise_up`.
  """
  factor: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    f, c = self.factor, x.shape[-1]
    kernel = self.param('kernel', lambda rng, shape: jnp.asarray(bilinear_up_kernel(f, c)),
                        (2 * f, 2 * f, 1, c))
    return transposed_depthwise_up(x, kernel.astype(self.dtype), f)


class Node(nn.Module):
  """The neck's proj / node layer: 'dcn' (DCNv2 3x3 + BN + ReLU) or 'conv' (1x1 ConvBN + ReLU)."""
  features: int
  node: str = 'dcn'
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    if self.node == 'conv':
      return ConvBN(self.features, 1, dtype=self.dtype, name='conv')(x, train)
    if self.node == 'dcn':
      x = dcn.ModulatedDeformConv(self.features, 3, self.dtype, name='conv')(x)
      return nn.relu(batch_norm(train, self.dtype, 'bn')(x))
    raise ValueError(f"config.model.node: expected 'dcn' or 'conv', got {self.node!r}")


class IDAUp(nn.Module):
  """Iterative deep aggregation: layers[i] = node_k(up_k(proj_k(layers[i])) + layers[i-1]).

  up_factors[k] is the upsampling factor of the k-th merged input (k >= 1).
  """
  features: int
  up_factors: Sequence[int]
  node: str = 'dcn'
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, layers: list, start: int, end: int, train: bool) -> list:
    layers = list(layers)
    for i in range(start + 1, end):
      k = i - start
      y = Node(self.features, self.node, self.dtype, name=f'proj_{k}')(layers[i], train)
      y = UpConv(self.up_factors[k], self.dtype, name=f'up_{k}')(y)
      layers[i] = Node(self.features, self.node, self.dtype, name=f'node_{k}')(
          y + layers[i - 1], train)
    return layers


class DLAUp(nn.Module):
  """Upsamples the pyramid layers[first_level:] level by level (ida_0 merges the two coarsest).

  Returns [first..last] outputs at strides 4, 8, 16, 32 (channels[first_level:]).
  """
  channels: Sequence[int]   # channels[first_level:]
  node: str = 'dcn'
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, layers: list, train: bool) -> list:
    layers = list(layers)
    n = len(layers)
    out = [layers[-1]]
    for i in range(n - 1):
      factors = [1] + [2] * (i + 1)
      layers = IDAUp(self.channels[n - i - 2], factors, self.node, self.dtype,
                     name=f'ida_{i}')(layers, n - i - 2, n, train)
      out.insert(0, layers[-1])
    return out


class DLASeg(nn.Module):
  """DLA + DLAUp + IDAUp: [B,H,W,3] images -> [B,H/4,W/4,channels[2]] features.

  first_level = 2 (stride 4) and last_level = 5 as in CenterNet's DLASeg for down_ratio 4.
  """
  levels: Sequence[int]
  channels: Sequence[int]
  node: str = 'dcn'
  pre_img: bool = False
  pre_hm: bool = False
  dtype: jnp.dtype = jnp.float32
  first_level: int = 2
  last_level: int = 5

  @nn.compact
  def __call__(self, image, pre_image=None, pre_hm=None, train=False):
    ys = DLA(self.levels, self.channels, self.pre_img, self.pre_hm, self.dtype, name='base')(
        image, pre_image, pre_hm, train)
    out = DLAUp(self.channels[self.first_level:], self.node, self.dtype, name='dla_up')(
        ys[self.first_level:], train)
    n = self.last_level - self.first_level
    y = IDAUp(self.channels[self.first_level], [2 ** i for i in range(n)], self.node, self.dtype,
              name='ida_up')(out[:n], 0, n, train)
    return y[-1]
