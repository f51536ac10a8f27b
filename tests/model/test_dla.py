"""The paper model's layers against the layer list of docs/reference.md §4.1-4.3, via
jax.eval_shape.

Every conv-like layer (conv, DCN, DCN offset branch, transposed 'up' conv) is recorded in call
order with its kernel size, stride, input and output channels, by intercepting the modules'
__call__ while initialising CFTrackNet(paper config) abstractly (no FLOPs at 800x448).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cftrack_jax.configs import paper_nuscenes
from cftrack_jax.model import dcn
from cftrack_jax.model import dla
from cftrack_jax.model import network


def record_layers(config):
  """[(path, kind, k, stride, cin, cout)] of CFTrackNet(config), in call order, and the shapes."""
  layers = []

  def interceptor(next_fun, args, kwargs, context):
    mod = context.module
    if context.method_name == '__call__' and isinstance(mod, (nn.Conv, dcn.ModulatedDeformConv,
                                                               dla.UpConv)):
      path = '/'.join(mod.scope.path)
      cin = args[0].shape[-1]
      if isinstance(mod, nn.Conv):
        strides = mod.strides if mod.strides is not None else 1
        stride = strides if isinstance(strides, int) else strides[0]
        kind = 'conv' if not mod.use_bias else 'conv+bias'
        layers.append((path, kind, mod.kernel_size[0], stride, cin, mod.features))
      elif isinstance(mod, dcn.ModulatedDeformConv):
        layers.append((path, 'dcn', mod.kernel_size, 1, cin, mod.features))
      elif isinstance(mod, dla.UpConv):
        layers.append((path, 'up', 2 * mod.factor, mod.factor, cin, cin))
    return next_fun(*args, **kwargs)

  def init(rng):
    with nn.intercept_methods(interceptor):
      return network.CFTrackNet(config).init(rng, **network.dummy_inputs(config))

  shapes = jax.eval_shape(init, jax.random.key(0))
  return layers, shapes


def expected_paper_layers(num_classes=10, head_conv=256, sec_conv=256):
  """docs/reference.md §4's DLA-34 + DLAUp/IDAUp (DCN) + CenterFusion/CenterTrack heads, in call
  order.

  Rows: (kind, kernel, stride, cin, cout); 'conv' = bias-free conv + BN, 'dcn' = DCNv2 (bias)
  followed by its 27-channel offset/mask conv ('conv+bias'), 'up' = depthwise transposed conv.
  """
  t = []
  conv = lambda k, s, i, o: t.append(('conv', k, s, i, o))

  def block(i, o, s):                 # BasicBlock
    conv(3, s, i, o)
    conv(3, 1, o, o)

  def tree1(i, o, s, root_in):        # Tree(levels=1): project?, tree1, tree2, root
    if i != o:
      conv(1, 1, i, o)
    block(i, o, s)
    block(o, o, 1)
    conv(1, 1, root_in, o)

  conv(7, 1, 3, 16)                   # base_layer
  conv(7, 1, 3, 16)                   # pre_img_layer
  conv(7, 1, 1, 16)                   # pre_hm_layer
  conv(3, 1, 16, 16)                  # level0
  conv(3, 2, 16, 32)                  # level1
  tree1(32, 64, 2, 128)               # level2 = Tree(1, 32->64, s2)
  for i, o in ((64, 128), (128, 256)):   # level3, level4 = Tree(2, i->o, s2, level_root)
    conv(1, 1, i, o)                  # outer project (computed, unused, as in the reference)
    tree1(i, o, 2, 2 * o)             # tree1 = Tree(1, i->o, s2)
    tree1(o, o, 1, 2 * o + i + o)     # tree2 = Tree(1, o->o), root over x2, x1, bottom, x1'
  tree1(256, 512, 2, 2 * 512 + 256)   # level5 = Tree(1, 256->512, s2, level_root)

  def dcn_node(i, o):
    t.append(('dcn', 3, 1, i, o))
    t.append(('conv+bias', 3, 1, i, 27))

  def ida(o, chans, factors):
    for c, f in zip(chans[1:], factors[1:]):
      dcn_node(c, o)                  # proj
      t.append(('up', 2 * f, f, o, o))
      dcn_node(o, o)                  # node

  ida(256, [256, 512], [1, 2])                  # dla_up.ida_0
  ida(128, [128, 256, 256], [1, 2, 2])          # dla_up.ida_1
  ida(64, [64, 128, 128, 128], [1, 2, 2, 2])    # dla_up.ida_2
  ida(64, [64, 128, 256], [1, 2, 4])            # ida_up
  for c in (num_classes, 2, 2, 2, 1, 8, 3, 2):  # hm reg wh tracking dep rot dim amodel_offset
    t.append(('conv+bias', 3, 1, 64, head_conv))
    t.append(('conv+bias', 1, 1, head_conv, c))
  for c in (1, 8, 3, 8):                        # dep_sec rot_sec velocity nuscenes_att
    t.append(('conv+bias', 3, 1, 67, sec_conv))
    t.append(('conv+bias', 1, 1, sec_conv, sec_conv))
    t.append(('conv+bias', 1, 1, sec_conv, sec_conv))
    t.append(('conv+bias', 1, 1, sec_conv, c))
  return t


def expected_param_count(table):
  """Scalars implied by the table: weights, biases, and BatchNorm scale+bias after conv / dcn."""
  n = 0
  for kind, k, _, i, o in table:
    if kind == 'up':
      n += k * k * o
    else:
      n += k * k * i * o
      n += o if kind in ('conv+bias', 'dcn') else 0
      n += 2 * o if kind in ('conv', 'dcn') else 0
  return n


@pytest.fixture(scope='module')
def paper():
  return record_layers(paper_nuscenes.get_config())


def test_paper_layers_match_the_digest(paper):
  layers, _ = paper
  got = [row[1:] for row in layers]
  want = expected_paper_layers()
  assert len(got) == len(want)
  for g, w, row in zip(got, want, layers):
    assert g == w, f'{row[0]}: got {g}, want {w}'


def test_paper_parameter_count(paper):
  _, shapes = paper
  n = network.count_params(shapes['params'])
  print(f'\nCFTrackNet (paper_nuscenes: DLA-34, DCN neck, 800x448) parameters: {n:,}')
  assert n == expected_param_count(expected_paper_layers())
  # BatchNorm statistics (mean + var) of every 'conv' and 'dcn' row.
  stats = sum(2 * r[4] for r in expected_paper_layers() if r[0] in ('conv', 'dcn'))
  assert network.count_params(shapes['batch_stats']) == stats


def test_output_shapes_at_paper_resolution(paper):
  cfg = paper_nuscenes.get_config()
  _, shapes = paper
  out = jax.eval_shape(lambda v: network.CFTrackNet(cfg).apply(v, **network.dummy_inputs(cfg)),
                       shapes)
  assert out['hm'].shape == (1, 112, 200, 10)
  assert out['pc_hm'].shape == (1, 112, 200, 3)


def test_up_conv_is_torch_conv_transpose():
  """UpConv against a scatter-form transposed conv (torch semantics) with a random kernel."""
  rng = np.random.default_rng(0)
  for f in (2, 4):
    k, p = 2 * f, f // 2
    x = rng.normal(size=(1, 3, 4, 2)).astype(np.float32)
    kernel = rng.normal(size=(k, k, 1, 2)).astype(np.float32)
    full = np.zeros((1, (3 - 1) * f + k, (4 - 1) * f + k, 2), np.float32)
    for i in range(3):
      for j in range(4):
        full[0, i * f:i * f + k, j * f:j * f + k] += x[0, i, j] * kernel[:, :, 0]
    want = full[:, p:p + 3 * f, p:p + 4 * f]
    got = dla.UpConv(f).apply({'params': {'kernel': kernel}}, x)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_bilinear_up_kernel():
  w = dla.bilinear_up_kernel(2, 1)[:, :, 0, 0]
  t = np.array([0.25, 0.75, 0.75, 0.25])
  np.testing.assert_allclose(w, np.outer(t, t))
  # A constant map stays constant away from the border.
  up = dla.UpConv(2).apply({'params': {'kernel': jnp.asarray(dla.bilinear_up_kernel(2, 1))}},
                           jnp.ones((1, 4, 4, 1)))
  np.testing.assert_allclose(up[0, 1:-1, 1:-1, 0], 1.0, atol=1e-6)
