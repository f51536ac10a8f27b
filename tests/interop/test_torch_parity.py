"""PyTorch checkpoints -> CFTrackNet, proved against an independent PyTorch CenterFusion.

benchmarks/torch_centerfusion.py rebuilds CenterFusion's / CenterTrack's DLASeg module for
module (the reference's state-dict keys). A randomised torch model is saved the way the
reference's save_model does (zip or legacy format, with or without DataParallel's `module.`
prefix and the optimizer), read back with the torch-free `torch_file.load`, converted by
`import_weights.convert`, and both networks run on the same inputs:

* torch_file.load equals torch.load(weights_only=True), bit for bit, dtypes included;
* every head equal within 1e-4 relative (max|a-b| / max|b|), for the 'dcn' and 'conv' necks,
  with and without CenterTrack's pre_img / pre_hm; the secondary heads given the same fused
  features (torch gets our pc_hm);
* the import report of a CenterFusion file into the tracking config (new: pre_img_layer,
  pre_hm_layer, tracking), and the error for a tensor of the wrong shape;
* end to end on a real nuScenes frame: the imported run folder (import_checkpoint, read as
  `cftrack track --checkpoint` reads it) decodes to the same boxes as the torch model.

Needs torch (`make parity` installs the CPU wheel); every test is marked `torch`.
"""

from __future__ import annotations

import re
import zipfile

import numpy as np
import pytest

torch = pytest.importorskip('torch')

# The imports below follow the importorskip.
# pylint: disable=g-import-not-at-top,wrong-import-position
import jax
import jax.numpy as jnp

from benchmarks import torch_centerfusion as tcf
from benchmarks import torch_forward as torch_bench
from cftrack_jax.configs import paper_nuscenes
from cftrack_jax.core import types
from cftrack_jax.data import convert
from cftrack_jax.data import nuscenes_reader
from cftrack_jax.data import pipeline
from cftrack_jax.evaluation import track as track_app
from cftrack_jax.interop import import_weights
from cftrack_jax.interop import torch_file
from cftrack_jax.model import decode
from cftrack_jax.model import network

# pylint: enable=g-import-not-at-top,wrong-import-position

pytestmark = pytest.mark.torch

RTOL = 1e-4
PARITY_WH = (128, 64)            # input (W, H): small, so that the real DLA-34 runs in seconds
E2E_WH = (256, 128)
TINY = dict(channels=(4, 8, 16, 32, 64, 128), head_conv=16)   # the DLA-34 layout, narrow


# ------------------------------------------------------------------------------ helpers
def make_config(node: str, track: bool, input_wh=PARITY_WH, image_wh=None, tiny=False):
  """cftrack_jax/configs/paper_nuscenes.py at a small input; image_wh defaults to the input (the
  full-res image of network.dummy_inputs' calib)."""
  cfg = paper_nuscenes.get_config()
  d, m = cfg.data, cfg.model
  d.input_w, d.input_h = input_wh
  d.image_w, d.image_h = image_wh or input_wh
  m.node, m.pre_img, m.pre_hm = node, track, track
  if tiny:
    m.channels, m.head_conv, m.sec_head_conv = TINY['channels'], 16, 16
  return cfg


def zeros_like_network(cfg) -> dict:
  """Zero variables of CFTrackNet(cfg) (import_weights.convert's `fresh`): the arrays a file
  lacks need no jitted init here, which would cost ~10 s of compile per config."""
  return jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), network.variable_shapes(cfg))


def nchw(a) -> torch.Tensor:
  return torch.from_numpy(np.array(np.asarray(a, np.float32).transpose(0, 3, 1, 2), order='C'))


def nhwc(t: torch.Tensor) -> np.ndarray:
  return t.detach().numpy().transpose(0, 2, 3, 1)


def rel_err(ours, ref) -> float:
  ours, ref = np.asarray(ours), np.asarray(ref)
  assert ours.shape == ref.shape
  return float(np.abs(ours - ref).max() / max(np.abs(ref).max(), 1e-12))


def blobs(rng, shape, n=6) -> np.ndarray:
  """A previous-detection heatmap [B,H,W,1]: n Gaussian peaks of random size and height."""
  b, h, w, _ = shape
  yy, xx = np.mgrid[:h, :w]
  out = np.zeros(shape, np.float32)
  for i in range(b):
    for _ in range(n):
      cy, cx, s = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(1.5, 6)
      g = rng.uniform(0.3, 1) * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * s * s))
      out[i, ..., 0] = np.maximum(out[i, ..., 0], g)
  return out


def random_inputs(cfg, seed: int = 0) -> dict:
  """Random uint8 images, a blobby pre_hm, a dense random pillar map (half of the pixels,
  1-100 m) so that the frustum association finds radar for many objects."""
  return torch_bench.random_inputs(cfg, seed, radar_fraction=0.5, max_depth=100.0,
                                   pre_hm=blobs)


_FORWARDS = {}


def our_forward(cfg, variables, inputs) -> dict:
  """CFTrackNet inference, one jit per config (keyed by its JSON): NumPy outputs."""
  key = cfg.to_json()
  if key not in _FORWARDS:
    net = network.CFTrackNet(cfg)
    _FORWARDS[key] = jax.jit(lambda v, x: net.apply(v, **x))
  return {k: np.asarray(v) for k, v in _FORWARDS[key](variables, inputs).items()}


def torch_forward(model, cfg, inputs, pc_hm) -> dict:
  """The torch model on the same inputs (normalised as CFTrackNet does), NHWC NumPy outputs."""
  m = cfg.model
  x = nchw(network.normalize_image(inputs['image']))
  pre = nchw(network.normalize_image(inputs['pre_image'])) if m.pre_img else None
  phm = nchw(inputs['pre_hm']) if m.pre_hm else None
  with torch.no_grad():
    out = model(x, pre, phm, nchw(pc_hm))
  return {k: nhwc(v) for k, v in out.items()}


def capture_offsets(model) -> tuple[list, list]:
  """Forward hooks collecting every DCN's raw conv_offset_mask output (and the handles)."""
  seen = []
  handles = [m.conv_offset_mask.register_forward_hook(lambda mod, i, o: seen.append(o.detach()))
             for m in model.modules() if isinstance(m, tcf.DCN)]
  return seen, handles


# ------------------------------------------------------------------------------ the torch model
def test_state_dict_has_the_reference_keys_and_order():
  cf = tcf.centerfusion('dcn').state_dict()
  want = {
      'hm.0.weight': (256, 64, 3, 3), 'hm.2.bias': (10,), 'rot.2.weight': (8, 256, 1, 1),
      'dep_sec.0.weight': (256, 67, 3, 3), 'dep_sec.2.weight': (256, 256, 1, 1),
      'dep_sec.4.weight': (256, 256, 1, 1), 'dep_sec.6.weight': (1, 256, 1, 1),
      'velocity.6.bias': (3,), 'nuscenes_att.6.weight': (8, 256, 1, 1),
      'base.base_layer.0.weight': (16, 3, 7, 7), 'base.base_layer.1.running_var': (16,),
      'base.level0.0.weight': (16, 16, 3, 3), 'base.level1.0.weight': (32, 16, 3, 3),
      'base.level2.tree1.conv1.weight': (64, 32, 3, 3), 'base.level2.root.conv.weight':
      (64, 128, 1, 1), 'base.level2.project.0.weight': (64, 32, 1, 1),
      'base.level3.project.0.weight': (128, 64, 1, 1),
      'base.level3.tree1.project.0.weight': (128, 64, 1, 1),
      'base.level3.tree2.root.conv.weight': (128, 448, 1, 1),
      'base.level5.root.conv.weight': (512, 1280, 1, 1),
      'dla_up.ida_0.proj_1.conv.weight': (256, 512, 3, 3),
      'dla_up.ida_0.proj_1.conv.conv_offset_mask.weight': (27, 512, 3, 3),
      'dla_up.ida_0.proj_1.actf.0.weight': (256,), 'dla_up.ida_0.up_1.weight': (256, 1, 4, 4),
      'dla_up.ida_2.proj_3.conv.weight': (64, 128, 3, 3),
      'ida_up.up_2.weight': (64, 1, 8, 8), 'ida_up.node_2.conv.bias': (64,)}
  assert {k: tuple(cf[k].shape) for k in want} == want
  assert cf['base.level2.tree1.bn1.num_batches_tracked'].dtype == torch.int64
  assert not any(k.startswith(('base.fc', 'base.pre_', 'tracking')) for k in cf)
  assert not any('ida_3' in k or 'ida_up.proj_3' in k for k in cf)
  # BaseModel registers the heads before the backbone, in opts' head order.
  heads = list(dict.fromkeys(k.split('.')[0] for k in cf))
  assert heads == ['hm', 'reg', 'wh', 'dep', 'rot', 'dim', 'amodel_offset', 'dep_sec', 'rot_sec',
                   'nuscenes_att', 'velocity', 'base', 'dla_up', 'ida_up']
  conv = tcf.centerfusion('conv').state_dict()
  assert tuple(conv['dla_up.ida_0.proj_1.conv.0.weight'].shape) == (256, 512, 1, 1)
  assert 'dla_up.ida_0.proj_1.conv.1.running_mean' in conv
  trk = tcf.centertrack_tracking('dcn').state_dict()
  assert tuple(trk['base.pre_hm_layer.0.weight'].shape) == (16, 1, 7, 7)
  assert list(dict.fromkeys(k.split('.')[0] for k in trk))[:4] == ['hm', 'reg', 'wh', 'tracking']
  det = tcf.centertrack_detection('dcn').state_dict()
  assert tuple(det['base.fc.weight'].shape) == (1000, 512, 1, 1)
  base = tcf.centernet_baseline('dcn').state_dict()
  assert tuple(base['velocity.0.weight'].shape) == (256, 64, 3, 3)
  assert 'velocity.4.weight' not in base


def dcn_im2col_loop(x, offset, mask, weight, bias):
  """DCNv2's modulated_deformable_im2col + GEMM, written out point by point (NumPy, float64)."""
  b, c, h, w = x.shape
  o, _, k, _ = weight.shape
  cols = np.zeros((b, c * k * k, h, w))
  for n in range(b):
    for ci in range(c):
      for y in range(h):
        for xx in range(w):
          for i in range(k):
            for j in range(k):
              t = i * k + j
              him = y - 1 + i + offset[n, 2 * t, y, xx]
              wim = xx - 1 + j + offset[n, 2 * t + 1, y, xx]
              val = 0.0
              if -1 < him < h and -1 < wim < w:
                hl, wl = int(np.floor(him)), int(np.floor(wim))
                lh, lw = him - hl, wim - wl
                for yy, wy in ((hl, 1 - lh), (hl + 1, lh)):
                  for xw, wx in ((wl, 1 - lw), (wl + 1, lw)):
                    if 0 <= yy <= h - 1 and 0 <= xw <= w - 1:
                      val += wy * wx * x[n, ci, yy, xw]
              cols[n, ci * k * k + t, y, xx] = val * mask[n, t, y, xx]
  return np.einsum('ok,nkhw->nohw', weight.reshape(o, -1), cols) + bias[None, :, None, None]


@pytest.mark.parametrize('sampler', tcf.SAMPLERS)
def test_deform_conv_matches_the_im2col_loop(sampler):
  rng = np.random.default_rng(1)
  x = rng.normal(size=(2, 3, 5, 6))
  offset = rng.normal(0, 1.5, (2, 18, 5, 6))
  offset[0, :, 0, 0] = [-1.0, -1.0] * 9          # exactly -1 and integer positions
  offset[1, 4:8, 2, 3] = [0.0, 7.0, -6.0, 0.25]   # far outside the map
  mask = rng.random((2, 9, 5, 6))
  weight, bias = rng.normal(size=(4, 3, 3, 3)), rng.normal(size=4)
  want = dcn_im2col_loop(x, offset, mask, weight, bias)
  t = lambda a: torch.tensor(a, dtype=torch.float64)
  got = tcf.modulated_deform_conv(t(x), t(offset), t(mask), t(weight), t(bias), sampler)
  np.testing.assert_allclose(got.numpy(), want, rtol=1e-10, atol=1e-10)
  # A 1-wide map (grid_sample's normalisation would divide by zero) goes through the gather.
  got1 = tcf.modulated_deform_conv(t(x[..., :1]), t(offset[..., :1]), t(mask[..., :1]),
                                   t(weight), t(bias), sampler)
  np.testing.assert_allclose(got1.numpy(), dcn_im2col_loop(
      x[..., :1], offset[..., :1], mask[..., :1], weight, bias), rtol=1e-10, atol=1e-10)


def test_gather_sampling_is_exact_on_a_large_map():
  """float32 samples on a 112x200 map (the 800x448 input's stride-4 maps) within 1e-6 of the
  float64 truth, as DCNv2's im2col; grid_sample's coordinate normalisation is ~100x worse."""
  rng = np.random.default_rng(2)
  x = rng.normal(size=(1, 3, 112, 200)).astype(np.float32)
  py = rng.uniform(-2, 113, (1, 20000)).astype(np.float32)
  px = rng.uniform(-2, 201, (1, 20000)).astype(np.float32)
  want = tcf.bilinear_gather(torch.tensor(x, dtype=torch.float64),
                             torch.tensor(py, dtype=torch.float64),
                             torch.tensor(px, dtype=torch.float64)).numpy()
  t = torch.from_numpy
  got = tcf.bilinear_gather(t(x), t(py), t(px)).numpy()
  grid = tcf.bilinear_zero_pad(t(x), t(py)[..., None], t(px)[..., None]).numpy()[..., 0]
  assert np.abs(got - want).max() < 1e-6
  assert np.abs(grid - want).max() > 1e-5


# ------------------------------------------------------------------------------ (a) torch_file
def assert_same(ours, ref, where='obj'):
  """torch_file's object equals torch.load's: tensors as NumPy, bitwise, same dtype; containers
  of the same kind and key order."""
  if isinstance(ref, torch.Tensor):
    want = ref.numpy()
    assert isinstance(ours, np.ndarray), f'{where}: {type(ours).__name__}, expected an array'
    assert ours.dtype == want.dtype and ours.shape == want.shape, \
        f'{where}: {ours.dtype}{ours.shape} vs {want.dtype}{want.shape}'
    assert ours.tobytes() == want.tobytes(), f'{where}: values differ'
  elif isinstance(ref, dict):
    assert isinstance(ours, dict), where
    assert list(ours) == list(ref), f'{where}: keys {list(ours)[:5]}... vs {list(ref)[:5]}...'
    for k in ref:
      assert_same(ours[k], ref[k], f'{where}[{k!r}]')
  elif isinstance(ref, (list, tuple)):
    assert type(ours) is type(ref) and len(ours) == len(ref), where
    for i, (a, b) in enumerate(zip(ours, ref)):
      assert_same(a, b, f'{where}[{i}]')
  else:
    assert type(ours) is type(ref) and ours == ref, f'{where}: {ours!r} vs {ref!r}'


@pytest.mark.parametrize('legacy_format', [False, True], ids=['zip', 'legacy'])
@pytest.mark.parametrize('module_prefix,optimizer', [(False, True), (True, False)],
                         ids=['plain+optimizer', 'module.'])
def test_torch_file_load_equals_torch_load(tmp_path, legacy_format, module_prefix, optimizer):
  model = tcf.randomize(tcf.cftrack('dcn', with_fc=True, **TINY), seed=3)
  path = tmp_path / 'model_last.pth'
  tcf.save_checkpoint(model, path, epoch=70, optimizer=optimizer, module_prefix=module_prefix,
                      legacy_format=legacy_format)
  if legacy_format:
    assert not zipfile.is_zipfile(path)
  ref = torch.load(path, weights_only=True)
  ours = torch_file.load(path)
  assert_same(ours, ref)
  sd = ours['state_dict']
  key = ('module.' if module_prefix else '') + 'base.level2.tree1.bn1.num_batches_tracked'
  assert sd[key].dtype == np.int64 and sd[key].shape == ()
  assert ('optimizer' in ours) == optimizer
  stripped = import_weights.state_dict(ours)
  assert list(stripped) == list(model.state_dict())
  assert all(stripped[k].tobytes() == v.numpy().tobytes() for k, v in model.state_dict().items())


# ------------------------------------------------------------------------------ (b) parity
# name -> (node, tracking inputs, torch layout, seed, save_checkpoint options)
CASES = {
    'dcn-track': ('dcn', True, 'cftrack', 0, dict(optimizer=True)),
    'conv-track': ('conv', True, 'cftrack', 1, dict(module_prefix=True, optimizer=False,
                                                    with_fc=True)),
    'dcn-centerfusion': ('dcn', False, 'centerfusion', 2, dict(legacy_format=True,
                                                               optimizer=False)),
    'conv-centerfusion': ('conv', False, 'centerfusion', 3, dict(legacy_format=True,
                                                                 module_prefix=True,
                                                                 optimizer=False)),
}


@pytest.fixture(scope='module')
def imported(tmp_path_factory):
  """name -> (cfg, torch model, checkpoint path, variables, report); built on first use (the
  same whatever the order: each case has its own seed)."""
  cache = {}

  def get(name):
    if name not in cache:
      node, track, layout, seed, opts = CASES[name]
      opts = dict(opts)
      model = tcf.randomize(tcf.PRESETS[layout](node, with_fc=opts.pop('with_fc', False)),
                            seed=seed)
      path = tmp_path_factory.mktemp(name) / 'model.pth'
      tcf.save_checkpoint(model, path, **opts)
      cfg = make_config(node, track)
      variables, report = import_weights.convert(
          import_weights.state_dict(torch_file.load(path)), cfg, fresh=zeros_like_network(cfg))
      cache[name] = (cfg, model, path, variables, report)
    return cache[name]

  return get


@pytest.mark.parametrize('name', list(CASES))
def test_every_head_matches_torch(imported, name):
  cfg, model, _, variables, report = imported(name)
  inputs = random_inputs(cfg, seed=1)
  ours = our_forward(cfg, variables, inputs)
  assert np.any(ours['pc_hm'] != 0), 'the frustum association painted nothing'
  offsets, handles = capture_offsets(model)
  ref = torch_forward(model, cfg, inputs, ours['pc_hm'])
  for h in handles:
    h.remove()
  heads = set(model.heads) | set(model.secondary_heads)
  assert set(ref) == heads and heads <= set(ours)
  errors = {k: rel_err(ours[k], ref[k]) for k in sorted(heads)}
  assert max(errors.values()) < RTOL, errors
  if cfg.model.node == 'dcn':   # the deformable sampling really was exercised
    off = torch.cat([o[:, :18].flatten() for o in offsets])
    assert 0.3 < float(off.abs().mean()) < 3 and float(off.abs().max()) > 2
    assert float((off - off.round()).abs().mean()) > 0.1
  assert not [k for k in report.unused if not k.startswith('base.fc')], report.summary()


def test_secondary_heads_see_the_radar(imported):
  """The secondary heads' parity is not carried by the image features alone: with pc_hm
  zeroed the torch secondary outputs move well beyond the tolerance."""
  cfg, model, _, variables, _ = imported('dcn-track')
  inputs = random_inputs(cfg, seed=1)
  ours = our_forward(cfg, variables, inputs)
  blind = torch_forward(model, cfg, inputs, np.zeros_like(ours['pc_hm']))
  assert rel_err(ours['dep_sec'], blind['dep_sec']) > 100 * RTOL
  assert rel_err(ours['hm'], blind['hm']) < RTOL


# ------------------------------------------------------------------------------ (c), (d) report
def tiny_state_dict(layout: str, **kw) -> dict[str, np.ndarray]:
  model = tcf.randomize(tcf.PRESETS[layout]('dcn', **TINY, **kw), seed=5)
  return {k: v.numpy() for k, v in model.state_dict().items()}


def test_centerfusion_into_the_tracking_config_reports_the_new_modules():
  sd = tiny_state_dict('centerfusion')
  cfg = make_config('dcn', True, tiny=True)
  variables, report = import_weights.convert(sd, cfg, fresh=zeros_like_network(cfg))
  new = [str(n) for n in report.new]
  expected = ('pre_img_layer', 'pre_hm_layer', 'tracking')
  assert all(any(e in n for e in expected) for n in new), new
  assert all(any(e in n for n in new) for e in expected), new
  assert not report.unused, report.unused
  assert len(report.loaded) > 300
  text = report.summary()
  assert isinstance(text, str) and 'tracking' in text
  want = network.variable_shapes(cfg)
  assert jax.tree.map(lambda a: a.shape, variables) == jax.tree.map(lambda a: a.shape, want)


def test_released_fc_is_reported_unused():
  sd = tiny_state_dict('centertrack_detection', with_fc=True)
  cfg = make_config('dcn', False, tiny=True)
  _, report = import_weights.convert(sd, cfg, fresh=zeros_like_network(cfg))
  assert sorted(str(u) for u in report.unused) == ['base.fc.bias', 'base.fc.weight']


def test_a_tensor_of_the_wrong_shape_names_key_and_shapes():
  sd = tiny_state_dict('centerfusion')
  sd['hm.2.weight'] = np.zeros((5, 16, 1, 1), np.float32)   # 5 classes, the config has 10
  with pytest.raises(Exception) as err:
    import_weights.convert(sd, make_config('dcn', False, tiny=True))
  msg = str(err.value)
  assert 'hm.2.weight' in msg, msg
  assert re.search(r'5,\s*16,\s*1,\s*1', msg), msg
  assert re.search(r'10,\s*16,\s*1,\s*1|1,\s*1,\s*16,\s*10', msg), msg


# ------------------------------------------------------------------------------ (e) end to end
def match_detections(a, b, select) -> tuple[np.ndarray, np.ndarray]:
  """Slots (ia, ib): each selected detection of `a` and the one of `b` with its class whose
  box centre is within 0.05 full-res px (one to one)."""
  ca, cb = (a.bbox[:, :2] + a.bbox[:, 2:]) / 2, (b.bbox[:, :2] + b.bbox[:, 2:]) / 2
  ia = np.flatnonzero(select)
  ib = []
  for i in ia:
    dist = np.abs(cb - ca[i]).max(1) + 1e9 * (b.cls != a.cls[i])
    ib.append(int(np.argmin(dist)))
    assert dist[ib[-1]] < 0.05, f'slot {i}: no torch detection of class {a.cls[i]} at {ca[i]}'
  assert len(set(ib)) == len(ib)
  return ia, np.array(ib)


@pytest.fixture(scope='module')
def real_frame(real_nusc):
  """Frame 1 of the fixture's CAM_FRONT sequence (frame 0 as its previous frame), built by the
  test-time data path at E2E_WH."""
  cfg = make_config('dcn', True, input_wh=E2E_WH, image_wh=(1600, 900))
  reader = nuscenes_reader.Reader(real_nusc, nuscenes_reader.ReaderOptions.from_config(cfg.data))
  seq = reader.sequences(('CAM_FRONT',))[0]
  recs = []
  for rec in reader.read_sequence(seq):
    image = convert.read_image_bytes(rec.image_path, rec.image_size)
    recs.append(convert.from_arrays(convert.record_arrays(rec, image)))
    if len(recs) == 2:
      break
  example = pipeline.build_example(recs[1], recs[0], int(recs[0]['timestamp']),
                                   pipeline.Geometry.from_config(cfg.data), None)
  return cfg, types.Frame(**example['frame'])


def test_real_frame_decodes_to_the_same_boxes(real_frame, tmp_path):
  cfg, frame = real_frame
  model = tcf.randomize(tcf.cftrack('dcn'), seed=7)
  pth = tmp_path / 'cftrack.pth'
  tcf.save_checkpoint(model, pth, optimizer=False, legacy_format=True)
  run = tmp_path / 'run'
  report = import_weights.import_checkpoint(pth, cfg, run)
  assert not report.new and not report.unused, report.summary()
  variables = track_app.load_variables(str(run))   # what `cftrack track --checkpoint` reads
  assert (run / 'config.json').exists()

  rng = np.random.default_rng(2)
  add = lambda a: jnp.asarray(a)[None]
  inputs = dict(image=add(frame.image), pre_image=add(frame.pre_image),
                pre_hm=jnp.asarray(blobs(rng, (1,) + frame.image.shape[:2] + (1,))),
                pc_dep=add(frame.pc_dep), calib=add(frame.calib),
                trans_output=add(frame.trans_output))
  ours = our_forward(cfg, variables, inputs)
  ref = torch_forward(model, cfg, inputs, ours['pc_hm'])
  one = lambda out: {k: jnp.asarray(v[0]) for k, v in out.items() if k != 'pc_hm'}
  k = int(cfg.decode.K)
  a = decode.decode(one(ours), frame, k, cfg.decode.velocity_mode, cfg.decode.amodal_origin)
  b = decode.decode(one(ref), frame, k, cfg.decode.velocity_mode, cfg.decode.amodal_origin)
  a, b = jax.tree.map(np.asarray, a), jax.tree.map(np.asarray, b)
  assert a.score.max() > 0.2 and len(np.unique(a.cls)) > 1    # a non-trivial set of peaks
  # The same peaks: scores in descending order agree slot by slot; each detection of ours has
  # the torch one of its class at the same place (near-equal scores may swap slots).
  np.testing.assert_allclose(a.score, b.score, atol=1e-5)
  ia, ib = match_detections(a, b, a.score > a.score[-1] + 1e-5)   # clear of the K-th place
  assert (ia == ib).mean() > 0.9
  np.testing.assert_array_equal(a.attribute[ia], b.attribute[ib])
  np.testing.assert_array_equal(a.valid[ia], b.valid[ib])
  np.testing.assert_allclose(a.score[ia], b.score[ib], atol=1e-5)
  for name in ('center', 'bbox', 'tracking'):                 # full-res pixels
    np.testing.assert_allclose(getattr(a, name)[ia], getattr(b, name)[ib], atol=2e-2,
                               err_msg=name)
  for name in ('depth', 'dim', 'location', 'velocity'):
    np.testing.assert_allclose(getattr(a, name)[ia], getattr(b, name)[ib], rtol=1e-3, atol=1e-3,
                               err_msg=name)
  np.testing.assert_allclose(np.cos(a.rot_y[ia] - b.rot_y[ib]), 1.0, atol=1e-6)
