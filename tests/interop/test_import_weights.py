"""The torch-free checkpoint reader and `cftrack import` (no PyTorch here: the files are built by
hand in torch.save's two layouts, the state dicts by the inverse of the mapping, written
independently below from CenterFusion's module names)."""

from __future__ import annotations

import collections
import io
import json
import pathlib
import pickle
import struct
import tarfile
import zipfile

from flax import traverse_util
import jax
import ml_collections
import numpy as np
import pytest

from cftrack_jax import cli
from cftrack_jax.interop import import_weights
from cftrack_jax.interop import torch_file
from cftrack_jax.model import network

ROOT = pathlib.Path(__file__).resolve().parents[1]

# ------------------------------------------------------------------- a torch.save writer, by hand

_STORAGE_NAMES = {np.dtype(np.float32): 'FloatStorage', np.dtype(np.float64): 'DoubleStorage',
                  np.dtype(np.float16): 'HalfStorage', np.dtype(np.int64): 'LongStorage',
                  np.dtype(np.int32): 'IntStorage', np.dtype(np.uint8): 'ByteStorage',
                  np.dtype(np.bool_): 'BoolStorage'}


class Global:
  """A global the pickle names (GLOBAL 'module\\nname'), e.g. torch._utils._rebuild_tensor_v2."""

  def __init__(self, module: str, name: str):
    self.module, self.name = module, name

  def __call__(self, *args):   # pickle's save_reduce wants a callable; only its name is written
    raise TypeError(f'{self.module}.{self.name} is a name for the pickle writer, not a function')


class Call:
  """An object pickled as REDUCE(func, args)."""

  def __init__(self, func: Global, args: tuple):
    self.func, self.args = func, args

  def __reduce__(self):
    return self.func, self.args


class Storage:
  """A torch storage: a 1-D array pickled as a persistent id, its bytes stored apart."""

  def __init__(self, values: np.ndarray, key: str, cuda: bool = False):
    self.values, self.key = np.ascontiguousarray(values).reshape(-1), key
    self.cuda = cuda   # saved from a GPU: torch.cuda.FloatStorage, location 'cuda:0'


def tensor(storage: Storage, offset: int, shape: tuple, stride: tuple) -> Call:
  return Call(Global('torch._utils', '_rebuild_tensor_v2'),
              (storage, offset, tuple(shape), tuple(stride), False, collections.OrderedDict()))


def contiguous(values: np.ndarray, key: str) -> Call:
  values = np.require(values, requirements='C')   # keeps 0-d arrays 0-d
  strides = tuple(s // values.itemsize for s in values.strides)
  return tensor(Storage(values, key), 0, values.shape, strides)


class _Pickler(pickle._Pickler):  # pylint: disable=protected-access (the pure-Python pickler)
  """Protocol 2, storages as persistent ids the way torch.save writes them."""
  dispatch = dict(pickle._Pickler.dispatch)  # pylint: disable=protected-access

  def __init__(self, f, legacy: bool):
    super().__init__(f, protocol=2)
    self.legacy = legacy
    self.storages: dict[str, Storage] = {}

  def persistent_id(self, obj):
    if not isinstance(obj, Storage):
      return None
    self.storages[obj.key] = obj
    pid = ('storage', Global('torch.cuda' if obj.cuda else 'torch',
                             _STORAGE_NAMES[obj.values.dtype]), obj.key,
           'cuda:0' if obj.cuda else 'cpu', obj.values.size)
    return pid + (None,) if self.legacy else pid   # legacy: view_metadata

  def save_global_name(self, obj: Global):
    self.write(pickle.GLOBAL + f'{obj.module}\n{obj.name}\n'.encode())
    self.memoize(obj)

  dispatch[Global] = save_global_name


def save_zip(path, obj, byteorder: str = 'little', name: str = 'archive') -> None:
  """torch >= 1.6 `_save`: <name>/data.pkl, byteorder, data/<key>, version."""
  buf = io.BytesIO()
  pickler = _Pickler(buf, legacy=False)
  pickler.dump(obj)
  with zipfile.ZipFile(path, 'w', zipfile.ZIP_STORED) as zf:
    zf.writestr(f'{name}/data.pkl', buf.getvalue())
    zf.writestr(f'{name}/byteorder', byteorder)
    for key in sorted(pickler.storages):
      v = pickler.storages[key].values
      zf.writestr(f'{name}/data/{key}', v.astype(v.dtype.newbyteorder(
          '<' if byteorder == 'little' else '>')).tobytes())
    zf.writestr(f'{name}/version', '3\n')


def save_legacy(path, obj) -> None:
  """torch < 1.6 `_legacy_save`: magic, protocol, sys_info, the object, keys, the storages."""
  with open(path, 'wb') as f:
    pickle.dump(torch_file.MAGIC_NUMBER, f, protocol=2)
    pickle.dump(torch_file.PROTOCOL_VERSION, f, protocol=2)
    pickle.dump({'protocol_version': 1001, 'little_endian': True,
                 'type_sizes': {'short': 2, 'int': 4, 'long': 8}}, f, protocol=2)
    pickler = _Pickler(f, legacy=True)
    pickler.dump(obj)
    keys = sorted(pickler.storages)
    pickle.dump(keys, f, protocol=2)
    for key in keys:
      v = pickler.storages[key].values
      f.write(struct.pack('<q', v.size))
      f.write(v.astype(v.dtype.newbyteorder('<')).tobytes())


SAVERS = {'zip': save_zip, 'legacy': save_legacy}


def torch_state_dict(tensors: dict[str, np.ndarray],
                     keys: str = 'legacy') -> collections.OrderedDict:
  """An OrderedDict of contiguous tensors with torch's `_metadata` attribute."""
  sd = collections.OrderedDict()
  for i, (k, v) in enumerate(tensors.items()):
    sd[k] = contiguous(v, str(94000000000000 + 64 * i) if keys == 'legacy' else str(i))
  sd._metadata = collections.OrderedDict({'': {'version': 1}})  # pylint: disable=protected-access
  return sd


# ------------------------------------------------------------------------------------- the reader

def _sample_object(keys: str):
  """A checkpoint exercising the layouts: float32, int64, strides, offsets, a shared storage."""
  key = (lambda i: str(94000000000000 + 64 * i)) if keys == 'legacy' else str
  shared = Storage(np.arange(12, dtype=np.float32), key(0))
  base = Storage(np.arange(6, dtype=np.float32) * 0.5, key(1))
  sd = collections.OrderedDict()
  sd['conv.weight'] = contiguous(np.arange(24, dtype=np.float32).reshape(2, 3, 2, 2) - 7.25,
                                 key(2))
  sd['bn.num_batches_tracked'] = contiguous(np.array(1234567890123, np.int64), key(3))
  sd['transposed'] = tensor(base, 0, (3, 2), (1, 3))            # a .t() view
  sd['offset'] = tensor(shared, 5, (2, 3), (3, 1))              # storage offset 5
  sd['first'] = tensor(shared, 0, (4,), (1,))                   # same storage as 'offset'
  sd['every_other'] = tensor(shared, 1, (3,), (4,))
  sd['half'] = contiguous(np.array([1.5, -2.0], np.float16), key(4))
  sd['mask'] = contiguous(np.array([True, False, True]), key(5))
  sd['empty'] = tensor(Storage(np.zeros(0, np.float32), key(6)), 0, (0, 3), (3, 1))
  sd['gpu'] = tensor(Storage(np.arange(4, dtype=np.float32), key(8), cuda=True), 0, (2, 2), (2, 1))
  sd._metadata = collections.OrderedDict({'': {'version': 1}})  # pylint: disable=protected-access
  optimizer = {'state': {0: {'step': 10, 'exp_avg': contiguous(np.ones(3, np.float32), key(7))}},
               'param_groups': [{'lr': 1.25e-4, 'betas': (0.9, 0.999), 'eps': 1e-8,
                                 'weight_decay': 0, 'amsgrad': False, 'params': [0]}]}
  return {'epoch': 60, 'state_dict': sd, 'optimizer': optimizer}


def _check_sample(obj):
  assert obj['epoch'] == 60
  sd = obj['state_dict']
  assert isinstance(sd, collections.OrderedDict)
  assert list(sd) == ['conv.weight', 'bn.num_batches_tracked', 'transposed', 'offset', 'first',
                      'every_other', 'half', 'mask', 'empty', 'gpu']
  np.testing.assert_array_equal(sd['conv.weight'],
                                np.arange(24, dtype=np.float32).reshape(2, 3, 2, 2) - 7.25)
  assert sd['conv.weight'].dtype == np.float32
  assert sd['bn.num_batches_tracked'].dtype == np.int64
  assert sd['bn.num_batches_tracked'].shape == () and int(sd['bn.num_batches_tracked']) == \
      1234567890123
  np.testing.assert_array_equal(sd['transposed'], (np.arange(6, dtype=np.float32) * 0.5)
                                .reshape(2, 3).T)
  np.testing.assert_array_equal(sd['offset'], np.arange(5, 11, dtype=np.float32).reshape(2, 3))
  np.testing.assert_array_equal(sd['first'], [0, 1, 2, 3])
  np.testing.assert_array_equal(sd['every_other'], [1, 5, 9])
  assert sd['half'].dtype == np.float16 and sd['half'].tolist() == [1.5, -2.0]
  assert sd['mask'].dtype == np.bool_ and sd['mask'].tolist() == [True, False, True]
  assert sd['empty'].shape == (0, 3)
  np.testing.assert_array_equal(sd['gpu'], [[0, 1], [2, 3]])
  for v in sd.values():   # copies: C-contiguous, writeable, not views of one another
    assert v.flags.c_contiguous and v.flags.writeable and v.flags.owndata
  sd['first'][0] = 99.0
  assert sd['offset'][0, 0] == 5.0
  opt = obj['optimizer']
  assert opt['state'][0]['step'] == 10
  np.testing.assert_array_equal(opt['state'][0]['exp_avg'], np.ones(3))
  assert opt['param_groups'][0]['betas'] == (0.9, 0.999)


@pytest.mark.parametrize('fmt', ['zip', 'legacy'])
def test_reader_round_trip(tmp_path, fmt):
  path = tmp_path / f'ckpt_{fmt}.pth'
  SAVERS[fmt](path, _sample_object(fmt))
  _check_sample(torch_file.load(path))


def test_reader_zip_big_endian_and_archive_name(tmp_path):
  path = tmp_path / 'model_last.pth'
  save_zip(path, _sample_object('zip'), byteorder='big', name='model_last')
  _check_sample(torch_file.load(path))


def test_reader_refuses_foreign_globals(tmp_path):
  evil = {'state_dict': {'x': Call(Global('os', 'system'), ('echo pwned',))}}
  for fmt, saver in SAVERS.items():
    path = tmp_path / f'evil_{fmt}.pth'
    saver(path, evil)
    with pytest.raises(torch_file.TorchFileError, match=r'evil_\w+\.pth.*os\.system'):
      torch_file.load(path)
  path = tmp_path / 'module.pth'   # torch.save(model): a pickled nn.Module class
  save_legacy(path, Call(Global('model.networks.dla', 'DLASeg'), ()))
  with pytest.raises(torch_file.TorchFileError, match='model.networks.dla.DLASeg'):
    torch_file.load(path)


def test_reader_refuses_broken_files(tmp_path):
  legacy, zipped = tmp_path / 'full.pth', tmp_path / 'full_zip.pth'
  save_legacy(legacy, _sample_object('legacy'))
  save_zip(zipped, _sample_object('zip'))
  raw, raw_zip = legacy.read_bytes(), zipped.read_bytes()
  cases = {
      'cut_storage.pth': (raw[:-10], 'truncated'),
      'cut_pickle.pth': (raw[:len(raw) // 4], 'truncated or corrupt'),
      'cut_zip.pth': (raw_zip[:len(raw_zip) // 2], 'truncated or corrupt'),
      'empty.pth': (b'', 'not a torch.save file'),
      'text.pth': (b'hello world\n' * 50, 'not a torch.save file'),
      'no_magic.pth': (pickle.dumps({'a': 1}, protocol=2), 'no magic number'),
  }
  for name, (data, message) in cases.items():
    (tmp_path / name).write_bytes(data)
    with pytest.raises(torch_file.TorchFileError, match=f'{name}.*{message}'):
      torch_file.load(tmp_path / name)
  tar = tmp_path / 'old_tar.pth'   # torch < 0.4: a tar of 'storages', 'tensors', 'pickle'
  with tarfile.open(tar, 'w', format=tarfile.PAX_FORMAT) as t:
    info = tarfile.TarInfo('storages')
    info.size = 4
    t.addfile(info, io.BytesIO(b'\x80\x02K\x00'))
  with pytest.raises(torch_file.TorchFileError, match='old_tar.pth.*tar format'):
    torch_file.load(tar)
  with pytest.raises(torch_file.TorchFileError, match='no such file'):
    torch_file.load(tmp_path / 'absent.pth')
  past = tmp_path / 'past.pth'    # a view reaching beyond its storage
  save_zip(past, {'x': tensor(Storage(np.zeros(4, np.float32), '0'), 2, (3,), (1,))})
  with pytest.raises(torch_file.TorchFileError, match='reads past its storage'):
    torch_file.load(past)


# ----------------------------------------------------------- the inverse mapping, written by hand

# Our path -> CenterFusion's key, for representative arrays of the DCN network (levels 1,1,1,2,2,1).
DCN_TABLE = {
    'params/backbone/base/base_layer/conv/kernel': 'base.base_layer.0.weight',
    'batch_stats/backbone/base/base_layer/bn/mean': 'base.base_layer.1.running_mean',
    'params/backbone/base/pre_hm_layer/bn/scale': 'base.pre_hm_layer.1.weight',
    'params/backbone/base/level0_0/conv/kernel': 'base.level0.0.weight',
    'batch_stats/backbone/base/level1_0/bn/var': 'base.level1.1.running_var',
    'params/backbone/base/level2/tree1/conv1/conv/kernel': 'base.level2.tree1.conv1.weight',
    'params/backbone/base/level2/tree2/conv2/bn/bias': 'base.level2.tree2.bn2.bias',
    'params/backbone/base/level3/tree1/tree2/conv1/bn/scale':
        'base.level3.tree1.tree2.bn1.weight',
    'params/backbone/base/level3/tree1/project/conv/kernel': 'base.level3.tree1.project.0.weight',
    'batch_stats/backbone/base/level4/project/bn/mean': 'base.level4.project.1.running_mean',
    'params/backbone/base/level4/tree2/root/conv/conv/kernel': 'base.level4.tree2.root.conv.weight',
    'params/backbone/base/level5/root/conv/bn/bias': 'base.level5.root.bn.bias',
    'params/backbone/dla_up/ida_0/proj_1/conv/kernel': 'dla_up.ida_0.proj_1.conv.weight',
    'params/backbone/dla_up/ida_0/proj_1/conv/bias': 'dla_up.ida_0.proj_1.conv.bias',
    'params/backbone/dla_up/ida_1/node_2/conv/conv_offset_mask/kernel':
        'dla_up.ida_1.node_2.conv.conv_offset_mask.weight',
    'params/backbone/dla_up/ida_2/proj_3/conv/conv_offset_mask/bias':
        'dla_up.ida_2.proj_3.conv.conv_offset_mask.bias',
    'batch_stats/backbone/dla_up/ida_0/node_1/bn/var': 'dla_up.ida_0.node_1.actf.0.running_var',
    'params/backbone/dla_up/ida_2/up_3/kernel': 'dla_up.ida_2.up_3.weight',
    'params/backbone/ida_up/up_2/kernel': 'ida_up.up_2.weight',
    'params/primary/hm/conv0/kernel': 'hm.0.weight',
    'params/primary/hm/conv1/bias': 'hm.2.bias',
    'params/primary/tracking/conv1/kernel': 'tracking.2.weight',
    'params/secondary/dep_sec/conv0/kernel': 'dep_sec.0.weight',
    'params/secondary/velocity/conv2/bias': 'velocity.4.bias',
    'params/secondary/nuscenes_att/conv3/kernel': 'nuscenes_att.6.weight',
}
CONV_TABLE = {   # the 'conv' node (cftrack_jax/configs/synthetic_small.py): torch's Conv = Sequential(conv, BN)
    'params/backbone/ida_up/proj_1/conv/conv/kernel': 'ida_up.proj_1.conv.0.weight',
    'batch_stats/backbone/dla_up/ida_2/node_3/conv/bn/mean':
        'dla_up.ida_2.node_3.conv.1.running_mean',
}
_LEAF = {'kernel': 'weight', 'bias': 'bias', 'scale': 'weight', 'mean': 'running_mean',
         'var': 'running_var'}


def centerfusion_key(path: str) -> str:
  """Our 'collection/.../leaf' path -> CenterFusion's state-dict key (the inverse mapping)."""
  _, *mods, leaf = path.split('/')
  if mods[0] in ('primary', 'secondary'):     # Sequential(conv, ReLU, conv, ...)
    return f'{mods[1]}.{2 * int(mods[2][len("conv"):])}.{_LEAF[leaf]}'
  mods = mods[1:]                              # drop 'backbone'
  out = []
  i = 0
  while i < len(mods):
    m, nxt = mods[i], mods[i + 1] if i + 1 < len(mods) else None
    if m in ('base_layer', 'pre_img_layer', 'pre_hm_layer', 'project'):
      out += [m, {'conv': '0', 'bn': '1'}[nxt]]
      i += 2
    elif m.startswith('level') and '_' in m:   # level0_0 -> level0.{0|1}
      lvl, j = m[len('level'):].split('_')
      out += [f'level{lvl}', str(3 * int(j) + {'conv': 0, 'bn': 1}[nxt])]
      i += 2
    elif m in ('conv1', 'conv2') and nxt in ('conv', 'bn'):   # BasicBlock
      out.append(('conv' if nxt == 'conv' else 'bn') + m[-1])
      i += 2
    elif m == 'root':                          # root/conv/{conv|bn} -> root.{conv|bn}
      out += ['root', mods[i + 2]]
      i += 3
    elif m.startswith(('proj_', 'node_')):
      rest = mods[i + 1:]
      if rest == ['bn']:                       # DeformConv.actf = Sequential(BN, ReLU)
        out += [m, 'actf', '0']
      elif rest[:1] == ['conv'] and rest[1:2] in (['conv'], ['bn']):   # Conv.conv Sequential
        out += [m, 'conv', {'conv': '0', 'bn': '1'}[rest[1]]]
      else:                                    # DCN: conv[.conv_offset_mask]
        out += [m, *rest]
      i = len(mods)
    else:
      out.append(m)
      i += 1
  return '.'.join(out) + '.' + _LEAF[leaf]


def torch_layout(value: np.ndarray) -> np.ndarray:
  """HWIO -> OIHW (for [k,k,1,C] up kernels: [C,1,k,k])."""
  return np.ascontiguousarray(np.transpose(value, (3, 2, 0, 1))) if value.ndim == 4 else value


def _small_config(node: str = 'conv'):
  from cftrack_jax.configs import synthetic_small  # pylint: disable=g-import-not-at-top
  cfg = synthetic_small.get_config()
  if node == 'dcn':
    cfg.model.levels, cfg.model.node = (1, 1, 1, 2, 2, 1), 'dcn'
  return cfg


@pytest.fixture(scope='module')
def trees():
  """node -> (config, our flattened ShapeDtypeStructs, random values in our layout)."""
  out = {}
  rng = np.random.default_rng(0)
  for node in ('conv', 'dcn'):
    cfg = _small_config(node)
    shapes = traverse_util.flatten_dict(network.variable_shapes(cfg), sep='/')
    values = {k: rng.standard_normal(s.shape).astype(np.float32) for k, s in shapes.items()}
    values.update({k: np.abs(v) for k, v in values.items() if k.endswith('/var')})  # >= 0
    out[node] = (cfg, shapes, values)
  return out


def centerfusion_dict(values: dict[str, np.ndarray], drop=()) -> dict[str, np.ndarray]:
  """The state dict CenterFusion would hold for our values (+ num_batches_tracked), without the
  keys starting with any of `drop`."""
  sd = {}
  for path, v in values.items():
    key = centerfusion_key(path)
    if key.startswith(tuple(drop)):
      continue
    sd[key] = torch_layout(v)
    if key.endswith('.running_mean'):
      sd[key.replace('running_mean', 'num_batches_tracked')] = np.array(100, np.int64)
  return sd


def _zeros(shapes):
  return {k: np.zeros(s.shape, s.dtype) for k, s in shapes.items()}


@pytest.mark.parametrize('node', ['conv', 'dcn'])
def test_convert_inverse_round_trip(trees, node):
  cfg, shapes, values = trees[node]
  table = DCN_TABLE if node == 'dcn' else CONV_TABLE
  for path, key in table.items():
    assert path in shapes, path
    assert centerfusion_key(path) == key
  sd = centerfusion_dict(values)
  assert len(set(sd)) == len(sd)
  variables, report = import_weights.convert(sd, cfg, fresh={})
  flat = traverse_util.flatten_dict(variables, sep='/')
  assert sorted(flat) == sorted(shapes)
  for path, v in values.items():
    np.testing.assert_array_equal(flat[path], v, err_msg=path)
    assert flat[path].dtype == shapes[path].dtype
  assert report.new == [] and report.unused == []
  assert sorted(report.loaded) == sorted(shapes)
  assert sorted(report.consumed) == sorted(k for k in sd if k.endswith('num_batches_tracked'))
  assert set(report.mapping) | set(report.consumed) == set(sd)
  for path, key in table.items():
    assert report.mapping[key] == path


def test_convert_orientations(trees):
  """Index by index: convs OIHW -> HWIO, up kernels [C,1,k,k] -> [k,k,1,C] unflipped, DCNv2's
  offset/mask channels in their order."""
  cfg, _, values = trees['dcn']
  sd = centerfusion_dict(values)
  flat = traverse_util.flatten_dict(import_weights.convert(sd, cfg, fresh={})[0], sep='/')
  up = sd['ida_up.up_2.weight']                       # [C,1,8,8]
  ours = flat['params/backbone/ida_up/up_2/kernel']   # [8,8,1,C]
  c, _, k, _ = up.shape
  for ch, i, j in [(0, 0, 1), (c - 1, k - 1, 0), (3, 2, 5)]:
    assert ours[i, j, 0, ch] == up[ch, 0, i, j]
  om = sd['dla_up.ida_0.proj_1.conv.conv_offset_mask.weight']   # [27,I,3,3]
  ours = flat['params/backbone/dla_up/ida_0/proj_1/conv/conv_offset_mask/kernel']   # [3,3,I,27]
  for o, i, y, x in [(0, 0, 0, 1), (17, 2, 1, 2), (26, om.shape[1] - 1, 2, 0)]:
    assert ours[y, x, i, o] == om[o, i, y, x]


def test_convert_tracking_from_centerfusion_layout(trees):
  """centerfusion_e60 into the tracking config: new = tracking head, pre_img_layer, pre_hm_layer;
  base.fc unused (DLA's ImageNet classifier)."""
  cfg, shapes, values = trees['conv']
  sd = centerfusion_dict(values, drop=('tracking.', 'base.pre_img_layer.', 'base.pre_hm_layer.'))
  sd['base.fc.weight'] = np.ones((1000, 128, 1, 1), np.float32)
  sd['base.fc.bias'] = np.ones((1000,), np.float32)
  fresh = _zeros(shapes)
  variables, report = import_weights.convert(sd, cfg, fresh=fresh, source='centerfusion_e60.pth')
  group = import_weights._group_ours  # pylint: disable=protected-access
  new_groups = list(dict.fromkeys(group(p) for p in report.new))
  assert new_groups == ['tracking head', 'pre_img_layer', 'pre_hm_layer']
  assert all(p.split('/')[1] == 'primary' or 'pre_' in p for p in report.new)
  assert sorted(report.unused) == ['base.fc.bias', 'base.fc.weight']
  flat = traverse_util.flatten_dict(variables, sep='/')
  for path in report.new:
    np.testing.assert_array_equal(flat[path], 0.0)
  for path in report.loaded:
    np.testing.assert_array_equal(flat[path], values[path])
  text = report.summary()
  assert 'new, not in the file' in text and 'tracking head, pre_img_layer, pre_hm_layer' in text
  assert 'base.fc' in text and 'ImageNet classifier' in text
  assert 'centerfusion_e60.pth' in text


def test_convert_centernet_baseline_layout(trees):
  """centernet_baseline_e170: velocity / nuscenes_att as primary-stage heads (image features
  only), no secondary heads: those are unused, the secondary heads new."""
  cfg, shapes, values = trees['conv']
  sd = centerfusion_dict(values, drop=tuple(f'{h}.' for h in (
      'tracking', 'dep_sec', 'rot_sec', 'velocity', 'nuscenes_att', 'base.pre_img_layer',
      'base.pre_hm_layer')))
  rng = np.random.default_rng(1)
  feats, hidden = cfg.model.channels[2], cfg.model.head_conv
  for h, c in (('velocity', 3), ('nuscenes_att', 8)):
    sd[f'{h}.0.weight'] = rng.standard_normal((hidden, feats, 3, 3)).astype(np.float32)
    sd[f'{h}.0.bias'] = np.zeros(hidden, np.float32)
    sd[f'{h}.2.weight'] = rng.standard_normal((c, hidden, 1, 1)).astype(np.float32)
    sd[f'{h}.2.bias'] = np.zeros(c, np.float32)
  _, report = import_weights.convert(sd, cfg, fresh=_zeros(shapes))
  assert sorted(report.unused) == sorted(f'{h}.{i}.{w}' for h in ('velocity', 'nuscenes_att')
                                         for i in (0, 2) for w in ('weight', 'bias'))
  assert {p.split('/')[1] for p in report.new} == {'secondary', 'primary', 'backbone'}
  assert {p.split('/')[2] for p in report.new if '/primary/' in p} == {'tracking'}
  text = report.summary()
  print(text)
  assert 'tracking head, secondary heads (dep_sec, rot_sec, velocity, nuscenes_att), ' \
      'pre_img_layer, pre_hm_layer' in text
  assert 'velocity head: a primary-stage head' in text
  assert 'nuscenes_att head: a primary-stage head' in text


def test_convert_refuses_misfits(trees):
  cfg, _, values = trees['conv']
  sd = centerfusion_dict(values)
  bad = dict(sd, **{'hm.2.weight': np.zeros((3, cfg.model.head_conv, 1, 1), np.float32)})
  with pytest.raises(import_weights.WeightsError) as e:
    import_weights.convert(bad, cfg, fresh={}, source='nuScenes_3Ddetection_e140.pth')
  msg = str(e.value)
  assert 'nuScenes_3Ddetection_e140.pth' in msg and 'hm.2.weight' in msg
  assert f'(3, {cfg.model.head_conv}, 1, 1) in the file' in msg
  assert f'params/primary/hm/conv1/kernel is (10, {cfg.model.head_conv}, 1, 1) here' in msg
  assert 'data.num_classes' in msg
  dcn_cfg, _, dcn_values = trees['dcn']
  with pytest.raises(import_weights.WeightsError, match=r"neck nodes are 'dcn'.*"
                     r"model.node is 'conv'.*--config.model.node=dcn"):
    cfg2 = _small_config('conv')
    cfg2.model.levels = dcn_cfg.model.levels
    import_weights.convert(centerfusion_dict(dcn_values), cfg2, fresh={})


def test_state_dict_unwraps_and_strips_module():
  w = np.ones((2, 2), np.float32)
  assert list(import_weights.state_dict({'epoch': 3, 'state_dict': {'module.hm.0.weight': w,
                                                                     'module_list.x': w}})) \
      == ['hm.0.weight', 'module_list.x']
  assert list(import_weights.state_dict({'hm.0.weight': w})) == ['hm.0.weight']
  assert import_weights.epoch_of({'epoch': 60, 'state_dict': {}}) == 60
  with pytest.raises(import_weights.WeightsError, match='not a model checkpoint'):
    import_weights.state_dict({'epoch': 3, 'model': 'x'})
  with pytest.raises(import_weights.WeightsError, match='twice'):
    import_weights.state_dict({'state_dict': {'module.a': w, 'a': w}})


def test_convert_module_prefixed_file(trees):
  cfg, _, values = trees['conv']
  sd = {'module.' + k: v for k, v in centerfusion_dict(values).items()}
  variables, report = import_weights.convert(import_weights.state_dict({'state_dict': sd}), cfg,
                                             fresh={})
  assert report.new == [] and report.unused == []
  flat = traverse_util.flatten_dict(variables, sep='/')
  np.testing.assert_array_equal(flat['params/primary/hm/conv0/kernel'],
                                values['params/primary/hm/conv0/kernel'])


# --------------------------------------------------------------------------------- the command line

def test_cli_import_end_to_end(tmp_path, trees, capsys):
  """A legacy-format CenterFusion-layout file -> cftrack import -> the folder that track and
  train read."""
  from cftrack_jax.evaluation import track  # pylint: disable=g-import-not-at-top
  from cftrack_jax.training import checkpoint  # pylint: disable=g-import-not-at-top
  _, _, values = trees['conv']
  sd = centerfusion_dict(values, drop=('tracking.', 'base.pre_img_layer.', 'base.pre_hm_layer.'))
  sd['base.fc.weight'] = np.ones((4, 128, 1, 1), np.float32)
  sd['base.fc.bias'] = np.ones((4,), np.float32)
  pth = tmp_path / 'centerfusion_e60.pth'
  save_legacy(pth, {'epoch': 60, 'state_dict': torch_state_dict(
      {f'module.{k}': v for k, v in sd.items()})})
  out = tmp_path / 'runs' / 'imported'
  argv = ['import', '--checkpoint', str(pth), '--config', str(ROOT / 'cftrack_jax/configs/synthetic_small.py'),
          '--out', str(out), '--config.seed=0']
  assert cli.main(argv) == 0
  printed = capsys.readouterr().out
  assert 'loaded centerfusion_e60.pth, epoch 60' in printed
  assert 'tracking head, pre_img_layer, pre_hm_layer' in printed and 'base.fc' in printed
  assert sorted(p.name for p in out.parent.iterdir()) == ['imported']   # no temporary left

  record = json.loads((out / 'import.json').read_text())
  assert record['epoch'] == 60 and record['source_name'] == 'centerfusion_e60.pth'
  assert record['step'] == 0 and len(record['sha256']) == 64
  assert sorted(record['unused']) == ['base.fc.bias', 'base.fc.weight']
  config = json.loads((out / 'config.json').read_text())
  assert config['model']['channels'] == list(_small_config().model.channels)

  variables = track.load_variables(str(out))   # what `cftrack track --checkpoint W` loads
  flat = traverse_util.flatten_dict(variables, sep='/')
  assert sorted(flat) == sorted(values)
  for path in record['loaded']:
    np.testing.assert_array_equal(flat[path], values[path], err_msg=path)
  np.testing.assert_array_equal(flat['batch_stats/backbone/base/pre_img_layer/bn/var'], 1.0)
  assert np.abs(flat['params/primary/tracking/conv0/kernel']).max() > 0   # a real fresh init
  arrays, step = checkpoint.read_arrays(out)   # what --config.init_from=W reads
  assert step == 0 and set(arrays) == set(flat)

  cfg = ml_collections.ConfigDict(config)   # resuming W: the trainer's TrainState structure
  target = import_weights.train_state(jax.tree.map(np.zeros_like, variables), cfg)
  ckpt = checkpoint.Checkpointer(out, 3, 'loss', async_save=False)
  try:
    restored = ckpt.restore_latest(target)
  finally:
    ckpt.close()
  assert restored.step == 0 and int(restored.state.step) == 0
  np.testing.assert_array_equal(restored.state.params['primary']['hm']['conv0']['kernel'],
                                values['params/primary/hm/conv0/kernel'])

  assert cli.main(argv) == 2   # W exists now: refused, one line
  assert 'cftrack import: error: --out' in capsys.readouterr().err
  broken = tmp_path / 'broken.pth'
  broken.write_bytes(pth.read_bytes()[:-100])
  assert cli.main([*argv[:2], str(broken), *argv[3:5], '--out', str(tmp_path / 'w2')]) == 2
  err = capsys.readouterr().err
  assert 'cftrack import: error:' in err and 'broken.pth' in err and 'truncated' in err
  assert not (tmp_path / 'w2').exists()
