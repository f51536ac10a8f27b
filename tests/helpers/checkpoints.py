"""CenterFusion checkpoints built by hand (no PyTorch): torch.save's two file layouts, and the
state dicts by the inverse of the import mapping, written independently of
cftrack_jax/interop/import_weights.py from CenterFusion's module names.

Used by tests/interop/ (the reader and `cftrack import`) and tests/cli/test_bad_input.py.
"""

from __future__ import annotations

import collections
import io
import pickle
import struct
import zipfile

from flax import traverse_util
import numpy as np

from cftrack_jax.configs import synthetic_small
from cftrack_jax.interop import torch_file
from cftrack_jax.model import network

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


def sample_object(keys: str):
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


# ----------------------------------------------------------- the inverse mapping, written by hand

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


def small_config(node: str = 'conv'):
  """cftrack_jax/configs/synthetic_small.py with neck nodes `node` ('dcn': levels 1,1,1,2,2,1)."""
  cfg = synthetic_small.get_config()
  if node == 'dcn':
    cfg.model.levels, cfg.model.node = (1, 1, 1, 2, 2, 1), 'dcn'
  return cfg


def random_trees(nodes=('conv', 'dcn')) -> dict:
  """node -> (config, our flattened ShapeDtypeStructs, random values in our layout: variances
  >= 0), drawn in the order of `nodes` from one seed (nothing is compiled)."""
  out = {}
  rng = np.random.default_rng(0)
  for node in nodes:
    cfg = small_config(node)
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


def zeros(shapes) -> dict[str, np.ndarray]:
  """Zero arrays of the flattened ShapeDtypeStructs `shapes` (a `fresh` init for convert)."""
  return {k: np.zeros(s.shape, s.dtype) for k, s in shapes.items()}
