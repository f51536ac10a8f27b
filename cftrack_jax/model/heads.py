"""CenterNet-style output heads: primary heads on image features, secondary heads on fused ones.

Every head is a small fully-convolutional stack: a 3x3 conv (with bias) + ReLU, then
`num_convs - 1` more 1x1 conv + ReLU, then a 1x1 conv to the output channels. Primary heads
(CenterTrack) have one hidden conv; CenterFusion's secondary heads have three and see the image
features concatenated with the 3-channel radar heatmap pc_hm.

Init: kernels use torch's Conv2d default (kaiming_uniform(a=sqrt(5)), i.e. U(+-1/sqrt(fan_in)));
biases are zero except the final bias of 'hm', the focal-loss prior -4.6 (the reference keeps
torch's default random bias on hm's first conv; here it is zero), and, optionally, the final
bias of the depth heads: the metric depth is 1 / sigmoid(x) - 1 = exp(-x), so a zero bias starts
every object at 1 m, and `depth_prior_bias(d0)` = -log(d0) starts it at d0 metres instead
(config.model.dep_prior; 0 = the reference's zero bias).
"""

from __future__ import annotations

import math
from typing import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from cftrack_jax.model.dcn import torch_conv_init

HM_PRIOR_BIAS = -4.6
DEPTH_HEADS = ('dep', 'dep_sec')


def depth_prior_bias(prior_depth: float) -> float:
  """The depth heads' final bias that decodes to prior_depth metres (0 = no prior: bias 0)."""
  if prior_depth < 0:
    raise ValueError(f'config.model.dep_prior={prior_depth}: a depth in metres (> 0), or 0 for '
                     'none')
  return -math.log(prior_depth) if prior_depth else 0.0


def primary_head_channels(num_classes: int) -> dict[str, int]:
  """Primary heads (image features only) -> output channels."""
  return {'hm': num_classes, 'reg': 2, 'wh': 2, 'tracking': 2, 'dep': 1, 'rot': 8, 'dim': 3,
          'amodel_offset': 2}


SECONDARY_HEAD_CHANNELS = {'dep_sec': 1, 'rot_sec': 8, 'velocity': 3, 'nuscenes_att': 8}


class Head(nn.Module):
  """conv3x3(hidden)+ReLU, (num_convs-1) x [conv1x1(hidden)+ReLU], conv1x1(out)."""
  out_channels: int
  hidden: int
  num_convs: int = 1
  final_bias: float = 0.0
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    for i in range(self.num_convs):
      k = 3 if i == 0 else 1
      x = nn.Conv(self.hidden, (k, k), padding=[(k // 2, k // 2)] * 2, kernel_init=torch_conv_init,
                  dtype=self.dtype, name=f'conv{i}')(x)
      x = nn.relu(x)
    return nn.Conv(self.out_channels, (1, 1), kernel_init=torch_conv_init,
                   bias_init=nn.initializers.constant(self.final_bias), dtype=self.dtype,
                   name=f'conv{self.num_convs}')(x)


class Heads(nn.Module):
  """A set of heads on the same features: {name: [B,H,W,C_name]} (float32).

  dep_prior: the depth (m) the depth heads start at (0 = zero bias, the reference).
  """
  channels: Mapping[str, int]
  hidden: int
  num_convs: int = 1
  dtype: jnp.dtype = jnp.float32
  dep_prior: float = 0.0

  def final_bias(self, name: str) -> float:
    if name == 'hm':
      return HM_PRIOR_BIAS
    return depth_prior_bias(self.dep_prior) if name in DEPTH_HEADS else 0.0

  @nn.compact
  def __call__(self, x: jax.Array) -> dict[str, jax.Array]:
    return {
        name: Head(c, self.hidden, self.num_convs, self.final_bias(name), self.dtype,
                   name=name)(x).astype(jnp.float32)
        for name, c in self.channels.items()}
