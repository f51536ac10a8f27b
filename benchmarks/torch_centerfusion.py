"""CenterFusion's / CenterTrack's DLA-34 network in PyTorch, module for module (tests, benchmarks).

An independent PyTorch model whose `state_dict()` has exactly the keys, shapes, dtypes and order
of the checkpoints that CenterFusion (`mrnabati/CenterFusion`) and CenterTrack
(`xingyizhou/CenterTrack`) save: `DLASeg` = `BaseModel` heads + `base` (DLA-34) + `dla_up`
(DLAUp) + `ida_up` (IDAUp), written from their `src/lib/model/networks/{dla,base_model}.py` and
DCNv2's `dcn_v2.py` / `dmcn_im2col` (docs/reference.md). It proves that the importer
(`cftrack_jax/interop/import_weights.py`) maps a released checkpoint onto CFTrackNet with the same
outputs, and is the reference of the `forward_vs_torch` benchmark.

The layout, as the reference registers it (state-dict order):

  <head>.0 (conv3x3 C->head_conv, bias) .2 (conv1x1 ->out)      primary heads, C = 64
  <sec>.0 (3x3 67->256) .2 .4 (1x1 256->256) .6 (1x1 ->out)    secondary heads on feats + pc_hm
  base.base_layer.{0,1}       conv7x7 (no bias), BN                  (ReLU at .2)
  base.level0.{0,1} base.level1.{0,1}   conv3x3, BN
  base.level{2..5}            Tree: tree1/tree2 (BasicBlock conv1 bn1 conv2 bn2, or a Tree),
                              root.{conv,bn} (levels == 1 only), project.{0,1} (in != out)
  base.pre_img_layer.{0,1} base.pre_hm_layer.{0,1}   CenterTrack's stems (when enabled)
  base.fc                     the ImageNet classifier conv1x1 512->1000 that DLA's
                              load_pretrained_model adds when the model starts from ImageNet
  dla_up.ida_{0,1,2}.{proj,up,node}_k, ida_up.{proj,up,node}_k    the neck: up_k is a depthwise
                              ConvTranspose2d [C,1,2f,2f]; proj/node are
                              'dcn':  DeformConv = actf.0 (BN) + conv (DCN: weight, bias,
                                      conv_offset_mask.{weight,bias} [27,C,3,3])
                              'conv': Conv = conv.0 (conv1x1, no bias) + conv.1 (BN)

DCNv2 is plain PyTorch (no custom op, no torchvision): `conv_offset_mask` gives 27 channels,
chunked into o1, o2, mask; offset = cat(o1, o2) holds (dy, dx) interleaved per tap, taps in
row-major order; mask = sigmoid. Each tap samples the input bilinearly at p + tap + offset, a
neighbour outside the map contributing zero (dmcn_im2col_bilinear), then one k x k contraction
plus bias. `sample_rows` is the im2col's four-neighbour code on a channels-last map (gathers of
whole pixel rows); `bilinear_zero_pad`, grid_sample(align_corners=True, padding_mode='zeros'),
is the same interpolation, faster, but its coordinate normalisation rounds the positions
(see there), so it is only an option (DCN.sampler).

Presets build the four released layouts: `centerfusion` (centerfusion_e60.pth),
`centernet_baseline` (centernet_baseline_e170.pth), `centertrack_detection`
(nuScenes_3Ddetection_e140.pth) and `centertrack_tracking` (nuScenes_3Dtracking.pth), and
`cftrack`, the union that CFTrackNet has (CenterFusion + the tracking head and pre stems). By the
reference's code, DLA gets `base.fc` only when it is built from ImageNet (`--load_model ''`):
of the four released files only nuScenes_3Ddetection_e140 was trained that way; the others
were fine-tuned with --load_model, whose model never had the fc (load_model prints "Drop
parameter base.fc.*" and saves without it). The presets follow that; `with_fc` overrides.

torch is optional: only this module (and the benchmark / tests that use it) imports it.
"""

from __future__ import annotations

import collections
import copy
import math
import os
from typing import Mapping, Sequence

import torch
from torch import nn
import torch.nn.functional as F

BN_MOMENTUM = 0.1
DLA34_LEVELS = (1, 1, 1, 2, 2, 1)
DLA34_CHANNELS = (16, 32, 64, 128, 256, 512)
PC_FEATS = 3          # pc_dep, pc_vx, pc_vz: the channels of pc_hm
PRIOR_BIAS = -4.6     # opts.prior_bias: the final bias of hm
IMAGENET_CLASSES = 1000
# CenterNet's BGR image normalisation (x / 255 - mean) / std, [1,3,1,1].
IMAGE_MEAN = torch.tensor([0.40789654, 0.44719302, 0.47026115]).view(1, 3, 1, 1)
IMAGE_STD = torch.tensor([0.28863828, 0.27408164, 0.27809835]).view(1, 3, 1, 1)

NUM_CLASSES = 10
DDD_HEADS = {'dep': 1, 'rot': 8, 'dim': 3, 'amodel_offset': 2}
CF_SECONDARY_HEADS = {'dep_sec': 1, 'rot_sec': 8, 'nuscenes_att': 8, 'velocity': 3}


# ------------------------------------------------------------------------------ DCNv2
def sample_rows(flat: torch.Tensor, h: int, w: int, py: torch.Tensor, px: torch.Tensor,
                scale: torch.Tensor | None = None) -> torch.Tensor:
  """DCNv2's dmcn_im2col_bilinear on a channels-last map: bilinear samples, zero outside.

  Args:
    flat: [B,H*W,C] the map, row-major pixels. py, px: [B,P] real row / column positions
      (pixel centres at integers). scale: optional [B,P] factor (DCNv2's mask), folded into the
      four weights.
  Returns:
    [B,P,C]: the four neighbours' bilinear blend (weights 1 - (p - floor p) and p - floor p,
    exact in float32 as in DCNv2); a neighbour outside [0,H-1]x[0,W-1] contributes zero, so a
    position at or beyond -1 / H, W gives exactly zero.
  """
  b, n, c = flat.shape
  rows_of = flat.reshape(b * n, c)
  first = (torch.arange(b, device=flat.device) * n).view(b, 1)
  y0, x0 = torch.floor(py), torch.floor(px)
  ly, lx = py - y0, px - x0
  out = None
  for yi, wy in ((y0, 1 - ly), (y0 + 1, ly)):
    for xi, wx in ((x0, 1 - lx), (x0 + 1, lx)):
      inside = (yi >= 0) & (yi <= h - 1) & (xi >= 0) & (xi <= w - 1)
      weight = torch.where(inside, wy * wx, torch.zeros_like(wy))
      if scale is not None:
        weight = weight * scale
      idx = (yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1)).long() + first
      rows = rows_of.index_select(0, idx.reshape(-1)).view(b, -1, c)
      if out is None:
        out = rows.mul_(weight[..., None])
      else:
        out.addcmul_(rows, weight[..., None])
  return out


def bilinear_gather(x: torch.Tensor, py: torch.Tensor, px: torch.Tensor) -> torch.Tensor:
  """`sample_rows` for an NCHW map: x [B,C,H,W], py / px [B,...] -> [B,C,...]."""
  b, c, h, w = x.shape
  flat = x.permute(0, 2, 3, 1).reshape(b, h * w, c)
  out = sample_rows(flat, h, w, py.reshape(b, -1), px.reshape(b, -1))
  return out.permute(0, 2, 1).reshape((b, c) + tuple(py.shape[1:]))


def bilinear_zero_pad(x: torch.Tensor, py: torch.Tensor, px: torch.Tensor) -> torch.Tensor:
  """The same samples by grid_sample (align_corners=True, padding_mode='zeros'): faster.

  With align_corners=True the normalised -1 / +1 are the centres of the first / last pixel,
  and padding_mode='zeros' zeroes each out-of-map neighbour of the bilinear blend: DCNv2's
  semantics. But the normalisation p * 2 / (W - 1) - 1 and back rounds the position to
  ~W * 1e-7 pixels (e.g. 2e-5 px on a 200-wide map, ~1e-4 of the sampled value on rough maps),
  where DCNv2 and `sample_rows` are exact: kept as the fast option (DCN.sampler). A map of width
  or height 1 falls back to the gather. Args: x [B,C,H,W]; py, px [B,P,Q]. Returns [B,C,P,Q].
  """
  h, w = x.shape[-2:]
  if h < 2 or w < 2:
    return bilinear_gather(x, py, px)
  grid = torch.stack([px * (2.0 / (w - 1)) - 1.0, py * (2.0 / (h - 1)) - 1.0], dim=-1)
  return F.grid_sample(x, grid, mode='bilinear', padding_mode='zeros', align_corners=True)


SAMPLERS = ('gather', 'grid_sample')


def modulated_deform_conv(x: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor,
                          weight: torch.Tensor, bias: torch.Tensor, sampler: str = 'gather'
                          ) -> torch.Tensor:
  """DCNv2's dcn_v2_conv: stride 1, padding (k-1)/2, dilation 1, one deformable group.

  Args:
    x: [B,C,H,W]. offset: [B,2*k*k,H,W], channel 2t = dy and 2t+1 = dx of tap t = i*k + j.
    mask: [B,k*k,H,W] (after the sigmoid). weight: [O,C,k,k]. bias: [O].
    sampler: 'gather' (`sample_rows`, exact) or 'grid_sample' (`bilinear_zero_pad`, faster).
  Returns:
    [B,O,H,W] = bias + sum_{t,c} weight[:,c,t] * mask[t] * x_c(p + tap_t + offset_t), the
    position p + tap_t + offset_t rounded once to float32 as DCNv2's h_in + i + offset_h.
  """
  if sampler not in SAMPLERS:
    raise ValueError(f'sampler: expected one of {SAMPLERS}, got {sampler!r}')
  b, c, h, w = x.shape
  o, _, k, _ = weight.shape
  taps = k * k
  grid = torch.arange(k, dtype=x.dtype, device=x.device) - (k - 1) // 2
  ty = grid.repeat_interleave(k).view(1, 1, 1, taps)   # tap t = i*k + j: row offset grid[i]
  tx = grid.repeat(k).view(1, 1, 1, taps)              # column offset grid[j]
  off = offset.view(b, taps, 2, h, w).permute(0, 3, 4, 1, 2)   # [B,H,W,T,(dy,dx)]
  rows = torch.arange(h, dtype=x.dtype, device=x.device).view(1, h, 1, 1)
  cols = torch.arange(w, dtype=x.dtype, device=x.device).view(1, 1, w, 1)
  py = (rows + ty) + off[..., 0]   # [B,H,W,T]
  px = (cols + tx) + off[..., 1]
  m = mask.permute(0, 2, 3, 1).reshape(b, h * w * taps)
  if sampler == 'gather':
    flat = x.permute(0, 2, 3, 1).reshape(b, h * w, c)
    cols_tc = sample_rows(flat, h, w, py.reshape(b, -1), px.reshape(b, -1), m)   # [B,HWT,C]
  else:
    sampled = bilinear_zero_pad(x, py.reshape(b, h * w, taps), px.reshape(b, h * w, taps))
    cols_tc = sampled.permute(0, 2, 3, 1).reshape(b, -1, c) * m[..., None]   # [B,HWT,C]
  cols_tc = cols_tc.reshape(b, h * w, taps * c)
  kernel = weight.permute(2, 3, 1, 0).reshape(taps * c, o)   # row t*C + c
  out = torch.matmul(cols_tc, kernel) + bias
  return out.view(b, h, w, o).permute(0, 3, 1, 2)


class DCN(nn.Module):
  """DCNv2's `DCN(chi, cho, kernel_size=(3,3), stride=1, padding=1, deformable_groups=1)`.

  Parameters (in this order): weight [cho,chi,3,3], bias [cho], conv_offset_mask (Conv2d chi ->
  27, 3x3, pad 1, bias), zero-initialised as DCNv2's init_offset.
  """

  def __init__(self, chi: int, cho: int, kernel_size: int = 3):
    super().__init__()
    self.kernel_size = kernel_size
    self.weight = nn.Parameter(torch.empty(cho, chi, kernel_size, kernel_size))
    self.bias = nn.Parameter(torch.empty(cho))
    self.conv_offset_mask = nn.Conv2d(chi, 3 * kernel_size * kernel_size, kernel_size,
                                      stride=1, padding=kernel_size // 2, bias=True)
    self.sampler = 'gather'   # or 'grid_sample' (faster, positions rounded to ~W * 1e-7 px)
    self.reset_parameters()

  def reset_parameters(self) -> None:
    stdv = 1.0 / math.sqrt(self.weight.shape[1] * self.kernel_size ** 2)
    with torch.no_grad():
      self.weight.uniform_(-stdv, stdv)
      self.bias.zero_()
      self.conv_offset_mask.weight.zero_()
      self.conv_offset_mask.bias.zero_()

  def offset_mask(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """x [B,C,H,W] -> offset [B,2k^2,H,W] = cat(o1, o2), mask [B,k^2,H,W] = sigmoid."""
    o1, o2, mask = torch.chunk(self.conv_offset_mask(x), 3, dim=1)
    return torch.cat((o1, o2), dim=1), torch.sigmoid(mask)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    offset, mask = self.offset_mask(x)
    return modulated_deform_conv(x, offset, mask, self.weight, self.bias, self.sampler)


# ------------------------------------------------------------------------------ DLA-34
def conv_bn_relu(chi: int, cho: int, kernel_size: int, stride: int = 1) -> nn.Sequential:
  """Sequential(conv (no bias, pad k//2), BN, ReLU): base_layer, the pre stems, level0/1."""
  return nn.Sequential(
      nn.Conv2d(chi, cho, kernel_size, stride=stride, padding=kernel_size // 2, bias=False),
      nn.BatchNorm2d(cho, momentum=BN_MOMENTUM), nn.ReLU(inplace=True))


def conv_level(chi: int, cho: int, convs: int, stride: int = 1) -> nn.Sequential:
  """DLA._make_conv_level: `convs` x [conv3x3, BN, ReLU], the first one strided."""
  modules = []
  for i in range(convs):
    modules.extend(conv_bn_relu(chi if i == 0 else cho, cho, 3, stride if i == 0 else 1))
  return nn.Sequential(*modules)


class BasicBlock(nn.Module):
  """relu(bn2(conv2(relu(bn1(conv1 x)))) + residual), 3x3 convs without bias."""

  def __init__(self, chi: int, cho: int, stride: int = 1):
    super().__init__()
    self.conv1 = nn.Conv2d(chi, cho, 3, stride=stride, padding=1, bias=False)
    self.bn1 = nn.BatchNorm2d(cho, momentum=BN_MOMENTUM)
    self.relu = nn.ReLU(inplace=True)
    self.conv2 = nn.Conv2d(cho, cho, 3, stride=1, padding=1, bias=False)
    self.bn2 = nn.BatchNorm2d(cho, momentum=BN_MOMENTUM)

  def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
    residual = x if residual is None else residual
    out = self.relu(self.bn1(self.conv1(x)))
    return self.relu(self.bn2(self.conv2(out)) + residual)


class Root(nn.Module):
  """relu(bn(conv1x1(cat(children)))); DLA-34 has no root residual."""

  def __init__(self, chi: int, cho: int):
    super().__init__()
    self.conv = nn.Conv2d(chi, cho, 1, stride=1, bias=False, padding=0)
    self.bn = nn.BatchNorm2d(cho, momentum=BN_MOMENTUM)
    self.relu = nn.ReLU(inplace=True)

  def forward(self, *children: torch.Tensor) -> torch.Tensor:
    return self.relu(self.bn(self.conv(torch.cat(children, 1))))


class Tree(nn.Module):
  """DLA's Tree (HDA) of BasicBlocks.

  levels == 1: tree1, tree2 are BasicBlocks and a Root joins [x2, x1, *children]; otherwise
  tree1 / tree2 are Trees of levels - 1 and the outer tree has no root. project (conv1x1 + BN)
  exists whenever chi != cho, downsample (MaxPool) whenever stride > 1; in a tree of levels > 1
  the projected residual is computed and unused, as in the reference.
  """

  def __init__(self, levels: int, chi: int, cho: int, stride: int = 1,
               level_root: bool = False, root_dim: int = 0):
    super().__init__()
    root_dim = 2 * cho if root_dim == 0 else root_dim
    if level_root:
      root_dim += chi
    if levels == 1:
      self.tree1 = BasicBlock(chi, cho, stride)
      self.tree2 = BasicBlock(cho, cho, 1)
      self.root = Root(root_dim, cho)
    else:
      self.tree1 = Tree(levels - 1, chi, cho, stride, root_dim=0)
      self.tree2 = Tree(levels - 1, cho, cho, root_dim=root_dim + cho)
    self.level_root = level_root
    self.levels = levels
    self.downsample = nn.MaxPool2d(stride, stride=stride) if stride > 1 else None
    self.project = None
    if chi != cho:
      self.project = nn.Sequential(nn.Conv2d(chi, cho, 1, stride=1, bias=False),
                                   nn.BatchNorm2d(cho, momentum=BN_MOMENTUM))

  def forward(self, x, residual=None, children=None):
    children = [] if children is None else children
    bottom = self.downsample(x) if self.downsample is not None else x
    residual = self.project(bottom) if self.project is not None else bottom
    if self.level_root:
      children.append(bottom)
    x1 = self.tree1(x, residual)
    if self.levels == 1:
      return self.root(self.tree2(x1), x1, *children)
    children.append(x1)
    return self.tree2(x1, children=children)


class DLA(nn.Module):
  """The DLA backbone (`base`): six levels at strides 1..32, CenterTrack's pre stems.

  with_fc: add `fc`, the ImageNet classifier (conv1x1 channels[-1] -> 1000) that
  load_pretrained_model creates; it is never used by the detector.
  """

  def __init__(self, levels: Sequence[int], channels: Sequence[int], pre_img: bool = False,
               pre_hm: bool = False, with_fc: bool = False):
    super().__init__()
    self.channels = list(channels)
    self.base_layer = conv_bn_relu(3, channels[0], 7)
    self.level0 = conv_level(channels[0], channels[0], levels[0])
    self.level1 = conv_level(channels[0], channels[1], levels[1], stride=2)
    for i in range(2, 6):
      setattr(self, f'level{i}', Tree(levels[i], channels[i - 1], channels[i], 2,
                                      level_root=i > 2))
    if pre_img:
      self.pre_img_layer = conv_bn_relu(3, channels[0], 7)
    if pre_hm:
      self.pre_hm_layer = conv_bn_relu(1, channels[0], 7)
    if with_fc:
      self.fc = nn.Conv2d(channels[-1], IMAGENET_CLASSES, 1, stride=1, padding=0, bias=True)

  def forward(self, x, pre_img=None, pre_hm=None) -> list[torch.Tensor]:
    x = self.base_layer(x)
    if pre_img is not None:
      x = x + self.pre_img_layer(pre_img)
    if pre_hm is not None:
      x = x + self.pre_hm_layer(pre_hm)
    y = []
    for i in range(6):
      x = getattr(self, f'level{i}')(x)
      y.append(x)
    return y


# ------------------------------------------------------------------------------ neck
class DeformConv(nn.Module):
  """The 'dcn' node: actf (BN, ReLU) after conv (DCN 3x3)."""

  def __init__(self, chi: int, cho: int):
    super().__init__()
    self.actf = nn.Sequential(nn.BatchNorm2d(cho, momentum=BN_MOMENTUM), nn.ReLU(inplace=True))
    self.conv = DCN(chi, cho)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    return self.actf(self.conv(x))


class Conv(nn.Module):
  """The 'conv' node: conv = Sequential(conv1x1 (no bias), BN, ReLU)."""

  def __init__(self, chi: int, cho: int):
    super().__init__()
    self.conv = nn.Sequential(nn.Conv2d(chi, cho, 1, stride=1, bias=False),
                              nn.BatchNorm2d(cho, momentum=BN_MOMENTUM), nn.ReLU(inplace=True))

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    return self.conv(x)


NODES = {'dcn': DeformConv, 'conv': Conv}


def fill_up_weights(up: nn.ConvTranspose2d) -> None:
  """CenterNet's bilinear init of the depthwise transposed conv, [C,1,2f,2f]."""
  w = up.weight.data
  f = math.ceil(w.size(2) / 2)
  c = (2 * f - 1 - f % 2) / (2.0 * f)
  for i in range(w.size(2)):
    for j in range(w.size(3)):
      w[0, 0, i, j] = (1 - math.fabs(i / f - c)) * (1 - math.fabs(j / f - c))
  w[1:] = w[:1]


class IDAUp(nn.Module):
  """layers[i] = node_k(up_k(proj_k(layers[i])) + layers[i-1]), k = i - startp (in place).

  proj_k: node(channels[k] -> o); up_k: ConvTranspose2d(o, o, 2f, stride f, padding f//2,
  groups=o, bias=False); node_k: node(o -> o). Registered proj, up, node for each k.
  """

  def __init__(self, o: int, channels: Sequence[int], up_f: Sequence[int], node: str):
    super().__init__()
    for i in range(1, len(channels)):
      f = int(up_f[i])
      setattr(self, f'proj_{i}', NODES[node](int(channels[i]), o))
      up = nn.ConvTranspose2d(o, o, f * 2, stride=f, padding=f // 2, output_padding=0,
                              groups=o, bias=False)
      fill_up_weights(up)
      setattr(self, f'up_{i}', up)
      setattr(self, f'node_{i}', NODES[node](o, o))

  def forward(self, layers: list, startp: int, endp: int) -> None:
    for i in range(startp + 1, endp):
      k = i - startp
      layers[i] = getattr(self, f'up_{k}')(getattr(self, f'proj_{k}')(layers[i]))
      layers[i] = getattr(self, f'node_{k}')(layers[i] + layers[i - 1])


class DLAUp(nn.Module):
  """ida_i merges the i+2 coarsest levels (ida_0: strides 16 and 32); no other modules."""

  def __init__(self, startp: int, channels: Sequence[int], scales: Sequence[int], node: str):
    super().__init__()
    self.startp = startp
    channels = list(channels)
    in_channels = list(channels)
    scales = list(scales)
    for i in range(len(channels) - 1):
      j = -i - 2
      setattr(self, f'ida_{i}', IDAUp(channels[j], in_channels[j:],
                                      [s // scales[j] for s in scales[j:]], node))
      scales[j + 1:] = [scales[j]] * len(scales[j + 1:])
      in_channels[j + 1:] = [channels[j]] * len(in_channels[j + 1:])

  def forward(self, layers: list) -> list:
    out = [layers[-1]]
    for i in range(len(layers) - self.startp - 1):
      getattr(self, f'ida_{i}')(layers, len(layers) - i - 2, len(layers))
      out.insert(0, layers[-1])
    return out


# ------------------------------------------------------------------------------ the network
def fill_fc_weights(layers: nn.Module) -> None:
  for m in layers.modules():
    if isinstance(m, nn.Conv2d) and m.bias is not None:
      nn.init.constant_(m.bias, 0)


def make_head(chi: int, hidden: Sequence[int], classes: int, hm: bool) -> nn.Sequential:
  """BaseModel's head: conv3x3(chi -> hidden[0]) + ReLU, [conv1x1 + ReLU]..., conv1x1 -> out."""
  convs = [nn.Conv2d(chi, hidden[0], 3, padding=1, bias=True)]
  convs += [nn.Conv2d(hidden[k - 1], hidden[k], 1, bias=True) for k in range(1, len(hidden))]
  layers = []
  for conv in convs:
    layers += [conv, nn.ReLU(inplace=True)]
  fc = nn.Sequential(*layers, nn.Conv2d(hidden[-1], classes, 1, stride=1, padding=0, bias=True))
  if hm:
    fc[-1].bias.data.fill_(PRIOR_BIAS)
  else:
    fill_fc_weights(fc)
  return fc


class CenterFusionNet(nn.Module):
  """CenterFusion's / CenterTrack's `DLASeg` (dla_34): heads, base, dla_up, ida_up.

  Args:
    heads: primary heads {name: channels} in the reference's order, on the 64-ch features.
    secondary_heads: CenterFusion's heads on cat(features, pc_hm) ({} = none).
    head_conv: hidden width; primary heads have one hidden conv, secondary ones
      `sec_head_convs` (CenterFusion's custom_head_convs = 3).
    node: 'dcn' (DeformConv) or 'conv' (Conv) for the neck's proj / node layers.
    pre_img, pre_hm: CenterTrack's previous-image / previous-heatmap stems.
    with_fc: keep DLA's ImageNet classifier `base.fc` (a model built with ImageNet weights).
    levels, channels: DLA-34's by default.
  """

  def __init__(self, heads: Mapping[str, int], secondary_heads: Mapping[str, int] | None = None,
               head_conv: int = 256, node: str = 'dcn', pre_img: bool = False,
               pre_hm: bool = False, with_fc: bool = True, sec_head_convs: int = 3,
               levels: Sequence[int] = DLA34_LEVELS, channels: Sequence[int] = DLA34_CHANNELS):
    super().__init__()
    if node not in NODES:
      raise ValueError(f"node: expected 'dcn' or 'conv', got {node!r}")
    self.heads = dict(heads)
    self.secondary_heads = dict(secondary_heads or {})
    self.first_level, self.last_level = 2, 5
    last = channels[self.first_level]
    for name, classes in self.heads.items():   # BaseModel registers the heads first
      self.add_module(name, make_head(last, [head_conv], classes, 'hm' in name))
    for name, classes in self.secondary_heads.items():
      self.add_module(name, make_head(last + PC_FEATS, [head_conv] * sec_head_convs, classes,
                                      'hm' in name))
    self.base = DLA(levels, channels, pre_img, pre_hm, with_fc)
    ch = channels[self.first_level:]
    self.dla_up = DLAUp(self.first_level, ch, [2 ** i for i in range(len(ch))], node)
    n = self.last_level - self.first_level
    self.ida_up = IDAUp(last, channels[self.first_level:self.last_level],
                        [2 ** i for i in range(n)], node)

  def features(self, x: torch.Tensor, pre_img: torch.Tensor | None = None,
               pre_hm: torch.Tensor | None = None) -> torch.Tensor:
    """imgpre2feats: x, pre_img [B,3,H,W] normalised, pre_hm [B,1,H,W] -> [B,64,H/4,W/4]."""
    x = self.dla_up(self.base(x, pre_img, pre_hm))
    y = [x[i].clone() for i in range(self.last_level - self.first_level)]
    self.ida_up(y, 0, len(y))
    return y[-1]

  def forward(self, x: torch.Tensor, pre_img: torch.Tensor | None = None,
              pre_hm: torch.Tensor | None = None, pc_hm: torch.Tensor | None = None
              ) -> dict[str, torch.Tensor]:
    """Raw head outputs {name: [B,C,H/4,W/4]} (no sigmoid).

    The secondary heads run on cat(features, pc_hm) when pc_hm [B,3,H/4,W/4] is given (the
    fused features the reference builds after its frustum association).
    """
    feats = self.features(x, pre_img, pre_hm)
    out = {name: getattr(self, name)(feats) for name in self.heads}
    if pc_hm is not None and self.secondary_heads:
      fused = torch.cat([feats, pc_hm], 1)
      out.update({name: getattr(self, name)(fused) for name in self.secondary_heads})
    return out


# ------------------------------------------------------------------------------ presets
def _primary(tracking: bool = False, extra: Mapping[str, int] | None = None) -> dict[str, int]:
  """opts.update_dataset_info_and_set_heads order: hm, reg, wh, [tracking], ddd heads, extra."""
  heads = {'hm': NUM_CLASSES, 'reg': 2, 'wh': 2}
  if tracking:
    heads['tracking'] = 2
  return {**heads, **DDD_HEADS, **(extra or {})}


def centerfusion(node: str = 'dcn', with_fc: bool = False, **kw) -> CenterFusionNet:
  """centerfusion_e60.pth: `ddd --pointcloud --nuscenes_att --velocity`, from the baseline.

  Trained with --load_model, so DLA was built without ImageNet weights: no base.fc.
  """
  return CenterFusionNet(_primary(), CF_SECONDARY_HEADS, node=node, with_fc=with_fc, **kw)


def centernet_baseline(node: str = 'dcn', with_fc: bool = False, **kw) -> CenterFusionNet:
  """centernet_baseline_e170.pth: CenterTrack's e140 + velocity / attribute heads (primary)."""
  return CenterFusionNet(_primary(extra={'nuscenes_att': 8, 'velocity': 3}), node=node,
                         with_fc=with_fc, **kw)


def centertrack_detection(node: str = 'dcn', with_fc: bool = True, **kw) -> CenterFusionNet:
  """nuScenes_3Ddetection_e140.pth: `ddd` from ImageNet (base.fc present), no velocity."""
  return CenterFusionNet(_primary(), node=node, with_fc=with_fc, **kw)


def centertrack_tracking(node: str = 'dcn', with_fc: bool = False, **kw) -> CenterFusionNet:
  """nuScenes_3Dtracking.pth: `tracking,ddd --pre_hm` from e140 (pre_img on, tracking head)."""
  return CenterFusionNet(_primary(tracking=True), node=node, pre_img=True, pre_hm=True,
                         with_fc=with_fc, **kw)


def cftrack(node: str = 'dcn', with_fc: bool = False, **kw) -> CenterFusionNet:
  """CenterFusion's heads plus CenterTrack's tracking head and pre stems: every module that
  CFTrackNet has (not a released file; the layout a CFTrack checkpoint would have)."""
  return CenterFusionNet(_primary(tracking=True), CF_SECONDARY_HEADS, node=node, pre_img=True,
                         pre_hm=True, with_fc=with_fc, **kw)


PRESETS = {'centerfusion': centerfusion, 'centernet_baseline': centernet_baseline,
           'centertrack_detection': centertrack_detection,
           'centertrack_tracking': centertrack_tracking, 'cftrack': cftrack}


# ------------------------------------------------------------------------------ helpers
# Head outputs after `randomize`: ~N(0, 1) around this bias (+ U(-0.5, 0.5) per channel), so
# the decoded values are plausible: hm scores ~0.1 with peaks up to ~0.5-0.8, depths
# exp(3) ~ 20 m, boxes ~6 output px, dims ~2 m (so the frustum association finds radar pixels).
HEAD_BIAS = {'hm': -2.0, 'dep': -3.0, 'dep_sec': -3.0, 'wh': 6.0, 'dim': 2.0}


def _conv(mod: nn.Conv2d, x: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
  return mod._conv_forward(x, mod.weight, bias)   # pylint: disable=protected-access


def _calibrate(model: CenterFusionNet, offset_px: float, shape: Sequence[int],
               gen: torch.Generator) -> None:
  """Rescales the DCN offset branches and the heads' last convs on one forward pass.

  The pass runs on random inputs of `shape` [B,3,H,W]: uniform noise images normalised as the
  reference normalises its BGR images (and random pre_img / pre_hm / pc_hm as the model takes
  them); small maps have other statistics (their borders weigh more), hence 128x256 by default.
  Each hooked conv is rescaled before its output moves on, so the later layers see the
  calibrated earlier ones. conv_offset_mask: offset rows so that their weight term has std
  offset_px pixels, mask rows std 1 (sigmoid spread ~(0.27, 0.73)), whatever the scale of the
  activations reaching it. Heads: the weight term std 1 and mean 0, then HEAD_BIAS. The BN
  statistics stay random: fitted to this pass, the net reacts wildly to other inputs (outputs
  ~40) and float32 noise then grows ~3x per DCN layer; as they are it stays ~1e-5 at 800x448.
  """

  def rescale(mod, x, rows, std):
    mod.weight[rows] *= std / _conv(mod, x, None)[:, rows].std().clamp_min(1e-12)

  def offset_hook(mod, inputs, output):
    del output
    n = 2 * (mod.out_channels // 3)
    rescale(mod, inputs[0], slice(0, n), offset_px)
    rescale(mod, inputs[0], slice(n, None), 1.0)
    return _conv(mod, inputs[0], mod.bias)

  def head_hook(name):
    def hook(mod, inputs, output):
      del output
      rescale(mod, inputs[0], slice(None), 1.0)
      mean = _conv(mod, inputs[0], None).mean((0, 2, 3))
      mod.bias.copy_(torch.rand(mod.bias.shape, generator=gen) - 0.5 + HEAD_BIAS.get(name, 0.0)
                     - mean)
      return _conv(mod, inputs[0], mod.bias)
    return hook

  handles = [m.conv_offset_mask.register_forward_hook(offset_hook)
             for m in model.modules() if isinstance(m, DCN)]
  handles += [getattr(model, name)[-1].register_forward_hook(head_hook(name))
              for name in (*model.heads, *model.secondary_heads)]
  b, _, h, w = shape
  image = lambda: (torch.rand((b, 3, h, w), generator=gen) - IMAGE_MEAN) / IMAGE_STD
  x = image()
  pre_img = image() if hasattr(model.base, 'pre_img_layer') else None
  pre_hm = torch.rand((b, 1, h, w), generator=gen) if hasattr(model.base, 'pre_hm_layer') \
      else None
  pc_hm = torch.randn((b, PC_FEATS, h // 4, w // 4), generator=gen) * (
      torch.rand((b, 1, h // 4, w // 4), generator=gen) < 0.2)
  try:
    with torch.no_grad():
      model.eval()(x, pre_img, pre_hm, pc_hm)
  finally:
    for handle in handles:
      handle.remove()


def randomize(model: CenterFusionNet, seed: int = 0, offset_px: float = 1.0,
              calibration_shape: Sequence[int] = (1, 3, 128, 256)) -> CenterFusionNet:
  """Random weights that exercise every path (in place; returns the model, in eval mode).

  Convs: He normal; BN: weight U(0.5, 1.5), bias U(-0.3, 0.3), running mean U(-0.3, 0.3),
  running var U(0.5, 1.5), num_batches_tracked random; up kernels: bilinear plus noise; every
  other bias random. Then one forward pass on random inputs of `calibration_shape`
  (`_calibrate`) scales the DCN conv_offset_mask weights so that the offsets are
  ~N(0, offset_px) pixels plus a bias U(-offset_px/2, offset_px/2) (fractional positions, taps
  outside the map at the borders) and the mask logits ~N(0, 1) plus a bias U(-1, 1), and the
  heads' last convs so that every output is ~N(0, 1) plus HEAD_BIAS.
  """
  gen = torch.Generator().manual_seed(seed)

  def normal(t, std, mean=0.0):
    t.copy_(torch.randn(t.shape, generator=gen) * std + mean)

  def uniform(t, lo, hi):
    t.copy_(torch.rand(t.shape, generator=gen) * (hi - lo) + lo)

  offset_convs = {id(m.conv_offset_mask) for m in model.modules() if isinstance(m, DCN)}
  with torch.no_grad():
    for m in model.modules():
      if isinstance(m, nn.BatchNorm2d):
        uniform(m.weight, 0.5, 1.5)
        uniform(m.bias, -0.3, 0.3)
        uniform(m.running_mean, -0.3, 0.3)
        uniform(m.running_var, 0.5, 1.5)
        m.num_batches_tracked.fill_(int(torch.randint(1, 10 ** 6, (1,), generator=gen)))
      elif isinstance(m, nn.ConvTranspose2d):
        fill_up_weights(m)
        m.weight.add_(torch.randn(m.weight.shape, generator=gen) * 0.1)
      elif isinstance(m, nn.Conv2d):
        fan_in = m.weight[0].numel()
        normal(m.weight, math.sqrt(2.0 / fan_in))
        if id(m) in offset_convs:
          n = 2 * (m.out_channels // 3)
          uniform(m.bias[:n], -offset_px / 2, offset_px / 2)
          uniform(m.bias[n:], -1.0, 1.0)
        elif m.bias is not None:
          uniform(m.bias, -0.5, 0.5)
      elif isinstance(m, DCN):
        normal(m.weight, math.sqrt(2.0 / m.weight[0].numel()))
        uniform(m.bias, -0.5, 0.5)
  _calibrate(model, offset_px, calibration_shape, gen)
  return model.eval()


def adam_state(model: nn.Module, lr: float = 2.5e-4, seed: int = 0) -> dict:
  """optimizer.state_dict() of torch.optim.Adam(model.parameters(), lr) after one step.

  The step runs on copies of the parameters (random gradients), so the model is unchanged;
  the state is what a trained checkpoint holds: per parameter 'step', 'exp_avg', 'exp_avg_sq'.
  """
  gen = torch.Generator().manual_seed(seed)
  params = [p.detach().clone().requires_grad_(True) for p in model.parameters()]
  opt = torch.optim.Adam(params, lr=lr)
  for p in params:
    p.grad = torch.randn(p.shape, generator=gen) * 1e-3
  opt.step()
  return opt.state_dict()


def checkpoint_dict(model: nn.Module, epoch: int = 60, optimizer: bool = True,
                    module_prefix: bool = False) -> dict:
  """{'epoch', 'state_dict'[, 'optimizer']}: what the reference's save_model hands torch.save.

  module_prefix: keys as saved from an nn.DataParallel ('module.' + key).
  """
  sd = model.state_dict()
  if module_prefix:   # nn.DataParallel(model).state_dict(), its `_metadata` included
    meta = getattr(sd, '_metadata', {})
    sd = collections.OrderedDict((f'module.{k}', v) for k, v in sd.items())
    sd._metadata = collections.OrderedDict(   # pylint: disable=protected-access
        [('', {'version': nn.DataParallel._version})]   # pylint: disable=protected-access
        + [(f'module.{k}' if k else 'module', v) for k, v in meta.items()])
  data = {'epoch': epoch, 'state_dict': sd}
  if optimizer:
    data['optimizer'] = adam_state(model)
  return data


def save_checkpoint(model: nn.Module, path: str | os.PathLike, epoch: int = 60,
                    optimizer: bool = True, module_prefix: bool = False,
                    legacy_format: bool = False) -> dict:
  """Writes the checkpoint the reference would (see checkpoint_dict); returns what it saved.

  legacy_format: torch.save(..., _use_new_zipfile_serialization=False), the pre-1.6 format of
  the 2020 released files; otherwise torch's zip format.
  """
  data = checkpoint_dict(model, epoch, optimizer, module_prefix)
  torch.save(data, os.fspath(path), _use_new_zipfile_serialization=not legacy_format)
  return data


def use_sampler(model: nn.Module, sampler: str) -> nn.Module:
  """A copy of the model whose DCNs sample with `sampler` ('gather' or 'grid_sample')."""
  if sampler not in SAMPLERS:
    raise ValueError(f'sampler: expected one of {SAMPLERS}, got {sampler!r}')
  model = copy.deepcopy(model)
  for m in model.modules():
    if isinstance(m, DCN):
      m.sampler = sampler
  return model
