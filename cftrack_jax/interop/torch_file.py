"""Reads files written by `torch.save` without PyTorch: checkpoints and state dicts as NumPy.

    obj = torch_file.load('centerfusion_e60.pth')   # {'epoch': 60, 'state_dict': {...}, ...}

Two on-disk formats (torch/serialization.py):

  zip (torch >= 1.6, `_save`): a zip archive with one top folder `<name>/` holding `data.pkl`
    (the object, pickled with persistent ids for the storages), `byteorder` ('little' / 'big';
    little when absent, as torch reads it), `data/<key>` (each storage's raw bytes) and
    `version`.
  legacy (torch < 1.6, `_legacy_save`, the 2020 CenterFusion / CenterTrack releases): five
    pickles in a row, MAGIC_NUMBER, PROTOCOL_VERSION, sys_info, the object (with persistent ids)
    and the sorted list of storage keys, then per key an int64 element count and the storage's
    raw bytes (little-endian: torch's writeFileRaw swaps on a big-endian writer).

A storage's persistent id is ('storage', <torch.XStorage class>, key, location, numel) in the zip
format, with a sixth entry view_metadata (None, or (view_key, offset, numel) for the storage
views of very old files) in the legacy one. Tensors are pickled as REDUCE calls of
`torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks[, metadata])`
(parameters through `_rebuild_parameter`); here each becomes a C-contiguous NumPy copy of that
view, dtype from the storage class.

The unpickler is restricted: it resolves only the globals a checkpoint needs (`_GLOBALS`, the
storage classes `torch.<X>Storage` and, for tensors saved from a GPU (the released files:
DataParallel training), `torch.cuda.<X>Storage`, dtype objects `torch.float32`, ...; every
storage is read to the host, whatever its location tag) and refuses any other
global with a TorchFileError naming the file and the global, so reading a file never runs code
from it. The very old tar format (torch < 0.4) and TorchScript archives are refused by name.
A truncated or corrupt file fails with a TorchFileError naming it, whatever breaks inside (the
test suite fuzzes cut and bit-flipped files), and never allocates more than the file holds:
reads stop at its end, and a tensor record whose size, strides or offset do not fit its
storage is refused before any of it is built.
"""

from __future__ import annotations

import collections
import dataclasses
import io
import math
import os
import pathlib
import pickle
import struct
import sys
from typing import Any, BinaryIO
import zipfile

import ml_dtypes
import numpy as np

from cftrack_jax.core import errors

MAGIC_NUMBER = 0x1950a86a20f9469cfc6c
PROTOCOL_VERSION = 1001

# torch.<name>Storage -> element dtype (torch/storage.py _get_dtype_from_pickle_storage_type).
STORAGE_DTYPES = {
    'DoubleStorage': np.dtype(np.float64), 'FloatStorage': np.dtype(np.float32),
    'HalfStorage': np.dtype(np.float16), 'BFloat16Storage': np.dtype(ml_dtypes.bfloat16),
    'LongStorage': np.dtype(np.int64), 'IntStorage': np.dtype(np.int32),
    'ShortStorage': np.dtype(np.int16), 'CharStorage': np.dtype(np.int8),
    'ByteStorage': np.dtype(np.uint8), 'BoolStorage': np.dtype(np.bool_),
    'ComplexDoubleStorage': np.dtype(np.complex128),
    'ComplexFloatStorage': np.dtype(np.complex64),
    'UntypedStorage': np.dtype(np.uint8),
}
# torch.<name> dtype objects (pickled by name) -> NumPy dtype.
TORCH_DTYPES = {
    'float64': np.float64, 'double': np.float64, 'float32': np.float32, 'float': np.float32,
    'float16': np.float16, 'half': np.float16, 'bfloat16': ml_dtypes.bfloat16,
    'int64': np.int64, 'long': np.int64, 'int32': np.int32, 'int': np.int32,
    'int16': np.int16, 'short': np.int16, 'int8': np.int8, 'uint8': np.uint8,
    'bool': np.bool_, 'complex64': np.complex64, 'complex128': np.complex128,
}


class TorchFileError(errors.CftrackError, ValueError):
  """A file that is not a readable torch.save file (the message names the file and why)."""


# ------------------------------------------------------------------------ what the pickle names

@dataclasses.dataclass(frozen=True)
class StorageType:
  """A `torch.<name>Storage` class as the pickle names it."""
  name: str

  @property
  def dtype(self) -> np.dtype:
    return STORAGE_DTYPES[self.name]


@dataclasses.dataclass(frozen=True)
class _Storage:
  """A storage of the file: `numel` elements of `dtype` at element `offset` of record `key`."""
  key: str
  dtype: np.dtype
  numel: int
  offset: int = 0     # a legacy storage view's start in its root storage (elements)


@dataclasses.dataclass(frozen=True)
class _TensorRef:
  """A tensor to materialise once the storages are read (legacy files store them last)."""
  storage: _Storage
  offset: int
  shape: tuple[int, ...]
  stride: tuple[int, ...]


def _ints(value, what: str) -> tuple[int, ...]:
  if not isinstance(value, (tuple, list)) or not all(
      isinstance(v, int) and not isinstance(v, bool) for v in value):
    raise TorchFileError(f'a tensor {what} that is not a tuple of ints: {value!r}')
  return tuple(value)


def _fit_problem(storage: _Storage, offset: int, shape: tuple[int, ...],
                 stride: tuple[int, ...]) -> str | None:
  """Why a tensor view (element offset, size, strides) does not fit its storage, or None.

  Checked on the record alone, before any element is read or allocated: sizes, strides and the
  offset must be >= 0, the view must end inside the storage, and it may hold no more elements
  than the storage (a checkpoint's tensors never repeat storage elements; a view of (100000,
  100000) with strides (0, 0) over one element would allocate 37 GiB).
  """
  if any(d < 0 for d in shape) or any(st < 0 for st in stride) or offset < 0:
    return 'negative size, stride or offset'
  numel = math.prod(shape)
  if numel == 0:
    return None
  if numel > storage.numel:
    return f'{numel} elements, more than its storage {storage.key} holds ({storage.numel})'
  last = offset + sum((d - 1) * st for d, st in zip(shape, stride))
  if last >= storage.numel:
    return f'reads past its storage {storage.key} of {storage.numel} elements'
  return None


def _rebuild_tensor(storage, storage_offset, size, stride):
  if not isinstance(storage, _Storage):
    raise TorchFileError(f'a tensor whose storage is a {type(storage).__name__}, not a storage')
  if not isinstance(storage_offset, int) or isinstance(storage_offset, bool):
    raise TorchFileError(f'a tensor storage offset that is not an int: {storage_offset!r}')
  shape, stride = _ints(size, 'size'), _ints(stride, 'stride')
  if len(shape) != len(stride):
    raise TorchFileError(f'a tensor of size {shape} with strides {stride}')
  problem = _fit_problem(storage, storage_offset, shape, stride)
  if problem:
    raise TorchFileError(f'a tensor of size {shape}, stride {stride}, offset {storage_offset}: '
                         f'{problem}')
  return _TensorRef(storage, storage_offset, shape, stride)


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False,
                       backward_hooks=None, metadata=None):
  del requires_grad, backward_hooks, metadata
  return _rebuild_tensor(storage, storage_offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, state=None):
  del requires_grad, backward_hooks, state
  return data


@dataclasses.dataclass(frozen=True)
class _TensorClass:
  """torch.Tensor / torch.nn.Parameter, as `_rebuild_from_type_v2` names them."""
  name: str


def _rebuild_from_type_v2(func, new_type, args, state):
  del state
  if func not in (_rebuild_tensor_v2, _rebuild_tensor, _rebuild_parameter) or not isinstance(
      new_type, _TensorClass):
    raise TorchFileError(f'_rebuild_from_type_v2 of {func!r} as {new_type!r}')
  return func(*args)


# (module, name) -> what the restricted unpickler returns for that global.
_GLOBALS = {
    ('collections', 'OrderedDict'): collections.OrderedDict,
    ('torch._utils', '_rebuild_tensor'): _rebuild_tensor,
    ('torch._utils', '_rebuild_tensor_v2'): _rebuild_tensor_v2,
    ('torch._utils', '_rebuild_parameter'): _rebuild_parameter,
    ('torch._utils', '_rebuild_parameter_with_state'): _rebuild_parameter,
    ('torch._tensor', '_rebuild_from_type_v2'): _rebuild_from_type_v2,
    ('torch', 'Tensor'): _TensorClass('Tensor'),
    ('torch.nn.parameter', 'Parameter'): _TensorClass('Parameter'),
    ('torch', 'Size'): tuple,
    ('builtins', 'set'): set, ('builtins', 'frozenset'): frozenset,
    ('__builtin__', 'set'): set, ('__builtin__', 'frozenset'): frozenset,
}


def _resolve(module: str, name: str) -> Any:
  """The object a checkpoint's global stands for, or None when it is not allowed."""
  found = _GLOBALS.get((module, name))
  if found is None and module in ('torch', 'torch.cuda') and name in STORAGE_DTYPES:
    found = StorageType(name)   # torch.cuda.FloatStorage: a tensor saved from a GPU
  elif found is None and module == 'torch' and name in TORCH_DTYPES:
    found = np.dtype(TORCH_DTYPES[name])
  return found


def _text(value) -> str:
  return value.decode('ascii') if isinstance(value, bytes) else value


class _Unpickler(pickle.Unpickler):
  """pickle.Unpickler resolving only `_resolve`'s globals; storages -> `_Storage`s."""

  def __init__(self, file: BinaryIO, path: str, storages: dict[str, _Storage]):
    super().__init__(file, encoding='utf-8')
    self._path = path
    self._storages = storages

  def find_class(self, module, name):
    found = _resolve(module, name)
    if found is None:
      raise TorchFileError(
          f'{self._path}: refusing to load the global {module}.{name} (only tensors, storages '
          'and plain containers of a checkpoint are read; nothing from the file is executed)')
    return found

  def persistent_load(self, pid):
    if not isinstance(pid, tuple) or not pid:
      raise TorchFileError(f'{self._path}: unknown persistent id {pid!r}')
    kind = _text(pid[0])
    if kind == 'module':
      raise TorchFileError(f'{self._path}: holds a pickled torch.nn.Module class (torch.save of a '
                           'whole model); save its state_dict() instead')
    if kind != 'storage' or len(pid) not in (5, 6):
      raise TorchFileError(f'{self._path}: unknown persistent id {pid[:1]!r}')
    storage_type, key, _, numel = pid[1:5]
    view = pid[5] if len(pid) == 6 else None
    if (not isinstance(storage_type, StorageType) or not isinstance(numel, int)
        or isinstance(numel, bool) or numel < 0):
      raise TorchFileError(f'{self._path}: bad storage id {pid!r}'[:300])
    key = str(_text(key))
    root = self._storages.get(key)
    if root is None:
      root = self._storages[key] = _Storage(key, storage_type.dtype, numel)
    elif root.dtype != storage_type.dtype or root.numel != numel:
      raise TorchFileError(f'{self._path}: storage {key} is named as {root.numel} '
                           f'{root.dtype} and as {numel} {storage_type.dtype} elements')
    if view is None:
      return root
    if not isinstance(view, tuple) or len(view) != 3 or not all(
        isinstance(v, int) and not isinstance(v, bool) for v in view[1:]):
      raise TorchFileError(f'{self._path}: bad storage view {view!r}'[:300])
    view_key, offset, view_numel = view
    if offset < 0 or view_numel < 0 or offset + view_numel > root.numel:
      raise TorchFileError(f'{self._path}: storage view {view!r} outside storage {key} of '
                           f'{root.numel} elements')
    return _Storage(key, root.dtype, int(view_numel), root.offset + int(offset))


# ---------------------------------------------------------------------------------- materialising

def _tensor(ref: _TensorRef, data: dict[str, np.ndarray], path: str) -> np.ndarray:
  """A C-contiguous copy of the tensor view `ref` of its storage's elements."""
  s = ref.storage
  flat = data[s.key][s.offset:s.offset + s.numel]
  if flat.dtype != s.dtype:   # two tensors viewing one storage with different dtypes
    raise TorchFileError(f'{path}: storage {s.key} is read as {flat.dtype} and {s.dtype}')
  problem = _fit_problem(dataclasses.replace(s, numel=flat.size), ref.offset, ref.shape,
                         ref.stride)
  if problem:
    raise TorchFileError(f'{path}: a tensor of size {ref.shape}, stride {ref.stride}, offset '
                         f'{ref.offset}: {problem}')
  if 0 in ref.shape:
    return np.zeros(ref.shape, s.dtype)
  view = np.lib.stride_tricks.as_strided(
      flat[ref.offset:], ref.shape, tuple(st * flat.itemsize for st in ref.stride), writeable=False)
  return np.array(view, order='C')


def _materialise(obj: Any, data: dict[str, np.ndarray], path: str, memo: dict) -> Any:
  """obj with every _TensorRef (and bare _Storage) replaced by its NumPy array."""
  if id(obj) in memo:
    return memo[id(obj)]
  if isinstance(obj, _TensorRef):
    out = _tensor(obj, data, path)
  elif isinstance(obj, _Storage):
    out = data[obj.key][obj.offset:obj.offset + obj.numel].copy()
  elif isinstance(obj, dict):
    out = type(obj)()   # dict or OrderedDict, in order
    memo[id(obj)] = out
    for k, v in obj.items():
      out[k] = _materialise(v, data, path, memo)
    return out
  elif isinstance(obj, list):
    out = []
    memo[id(obj)] = out
    out.extend(_materialise(v, data, path, memo) for v in obj)
    return out
  elif isinstance(obj, tuple):
    out = tuple(_materialise(v, data, path, memo) for v in obj)
  else:
    return obj
  memo[id(obj)] = out
  return out


def _elements(raw: bytes, storage: _Storage, little: bool, path: str, where: str) -> np.ndarray:
  """The storage's elements (native byte order) from its raw bytes."""
  nbytes = storage.numel * storage.dtype.itemsize
  if len(raw) < nbytes:
    raise TorchFileError(f'{path}: truncated or corrupt: {where} has {len(raw)} bytes, its '
                         f'{storage.numel} {storage.dtype} elements need {nbytes}')
  out = np.frombuffer(raw[:nbytes], storage.dtype)
  if storage.dtype.itemsize > 1 and little != (sys.byteorder == 'little'):
    out = out.byteswap()
  return out


# ---------------------------------------------------------------------------------------- formats

def _load_zip(path: str, fileobj: BinaryIO) -> Any:
  try:
    zf = zipfile.ZipFile(fileobj)
  except zipfile.BadZipFile as e:
    raise TorchFileError(f'{path}: truncated or corrupt zip archive ({e})') from None
  with zf:
    names = zf.namelist()
    pickles = [n for n in names if n.count('/') == 1 and n.endswith('/data.pkl')]
    if any(n.endswith('/constants.pkl') for n in names):
      raise TorchFileError(f'{path}: a TorchScript archive (torch.jit.save), not a torch.save '
                           'checkpoint')
    if len(pickles) != 1:
      raise TorchFileError(f'{path}: a zip archive without exactly one <name>/data.pkl '
                           f'(found {pickles or "none"}): not a torch.save file')
    prefix = pickles[0][:-len('data.pkl')]
    try:
      order = zf.read(prefix + 'byteorder') if prefix + 'byteorder' in names else b'little'
      if order not in (b'little', b'big'):
        raise TorchFileError(f'{path}: unknown byteorder record {order!r}')
      storages: dict[str, _Storage] = {}
      obj = _Unpickler(io.BytesIO(zf.read(pickles[0])), path, storages).load()
      data = {}
      for key, s in storages.items():
        record = f'{prefix}data/{key}'
        if record not in names:
          raise TorchFileError(f'{path}: storage record {record} is missing')
        nbytes = s.numel * s.dtype.itemsize
        size = zf.getinfo(record).file_size
        if size < nbytes:   # refused before reading: the record cannot hold the storage
          raise TorchFileError(f'{path}: truncated or corrupt: {record} has {size} bytes, its '
                               f'{s.numel} {s.dtype} elements need {nbytes}')
        with zf.open(record) as member:
          raw = member.read(nbytes)
        data[key] = _elements(raw, s, order == b'little', path, record)
    except TorchFileError:
      raise
    except Exception as e:  # pylint: disable=broad-except (a corrupt archive: see `load`)
      raise _corrupt(path, e) from None
  return _materialise(obj, data, path, {})


class _Bounded:
  """A binary file whose reads never ask for more than the bytes left in it: a corrupt length
  in a pickle (a BINUNICODE of 4 GiB) or a storage header reads what is there (and is then
  found truncated) instead of allocating what it claims."""

  def __init__(self, f: BinaryIO):
    self._f = f
    self._size = os.fstat(f.fileno()).st_size

  def _left(self) -> int:
    return max(self._size - self._f.tell(), 0)

  def read(self, n: int | None = -1) -> bytes:
    left = self._left()
    return self._f.read(left if n is None or n < 0 else min(n, left))

  def readinto(self, buf) -> int:
    data = self.read(len(memoryview(buf).cast('B')))
    memoryview(buf).cast('B')[:len(data)] = data
    return len(data)

  def readline(self, limit: int = -1) -> bytes:
    return self._f.readline(limit)

  def peek(self, n: int = 1) -> bytes:
    return self._f.peek(n)[:self._left()]

  def tell(self) -> int:
    return self._f.tell()


def _load_legacy(path: str, f: BinaryIO) -> Any:
  storages: dict[str, _Storage] = {}
  f = _Bounded(f)
  try:
    magic = _Unpickler(f, path, storages).load()
    if magic != MAGIC_NUMBER:
      raise TorchFileError(f'{path}: not a torch.save file (neither a zip archive nor the legacy '
                           'format: no magic number)')
    version = _Unpickler(f, path, storages).load()
    if version != PROTOCOL_VERSION:
      raise TorchFileError(f'{path}: legacy torch.save protocol version {version!r}, expected '
                           f'{PROTOCOL_VERSION}')
    sys_info = _Unpickler(f, path, storages).load()
    obj = _Unpickler(f, path, storages).load()
    keys = _Unpickler(f, path, storages).load()
  except TorchFileError:
    raise
  except Exception as e:  # pylint: disable=broad-except (a corrupt pickle: see `load`)
    raise _corrupt(path, e) from None
  if not isinstance(keys, list):
    raise TorchFileError(f'{path}: the storage key list is a {type(keys).__name__}')
  del sys_info   # the storages' bytes are little-endian whatever the writer's byte order
  data = {}
  for key in keys:
    key = str(key)
    s = storages.get(key)
    if s is None:
      raise TorchFileError(f'{path}: storage {key} is listed but no tensor refers to it')
    head = f.read(8)
    if len(head) < 8:
      raise TorchFileError(f'{path}: truncated: storage {key} of {len(keys)} is missing')
    # The element count: little-endian since torch 1.5, native before (only a big-endian
    # writer differs), so take the order whose count is the one the persistent id gave.
    counts = {struct.unpack('<q', head)[0], struct.unpack('>q', head)[0]}
    if s.numel not in counts:
      raise TorchFileError(f'{path}: storage {key} has {min(counts)} elements in its header, '
                           f'{s.numel} in its id: corrupt file')
    data[key] = _elements(f.read(s.numel * s.dtype.itemsize), s, True, path, f'storage {key}')
  missing = sorted(set(storages) - set(data))
  if missing:
    raise TorchFileError(f'{path}: storages {missing[:5]} are referred to but not stored')
  return _materialise(obj, data, path, {})


def _corrupt(path: str, e: BaseException) -> TorchFileError:
  """The TorchFileError of an exception raised while reading `path` (one line, cut short)."""
  text = ' '.join(str(e).split())
  text = text if len(text) <= 200 else text[:197] + '...'
  return TorchFileError(f'{path}: truncated or corrupt ({type(e).__name__}: {text})')


def load(path: str | os.PathLike) -> Any:
  """The object `torch.save` wrote to `path`, tensors as NumPy arrays (see the module doc).

  Raises TorchFileError (naming the file) for a file that is neither format, is truncated or
  corrupt, or names a global outside the checkpoint allowlist. Any failure while reading the
  file (zlib.error, struct.error, MemoryError from a corrupt length, NotImplementedError or
  RuntimeError of a zip entry's flags, ...) is a TorchFileError naming the file and the cause;
  a tensor record whose size, strides or offset do not fit its storage is refused before any
  of it is allocated (`_fit_problem`).
  """
  path = pathlib.Path(path)
  name = str(path)
  if not path.is_file():
    raise TorchFileError(f'{name}: no such file')
  try:
    f = open(path, 'rb')  # pylint: disable=consider-using-with (closed below)
  except OSError as e:
    raise TorchFileError(f'{name}: cannot read: {e.strerror}') from None
  with f:
    head = f.read(512)
    f.seek(0)
    try:
      if head.startswith(b'PK\x03\x04'):
        return _load_zip(name, f)
      if len(head) >= 262 and head[257:262] == b'ustar':
        raise TorchFileError(f'{name}: the tar format of torch < 0.4, not read here; re-save it '
                             'with a newer torch (torch.save(torch.load(f), g))')
      if not head.startswith(b'\x80'):
        raise TorchFileError(f'{name}: not a torch.save file (neither a zip archive nor the '
                             'legacy pickle format)')
      return _load_legacy(name, f)
    except TorchFileError as e:
      if str(e).startswith(name):
        raise
      raise TorchFileError(f'{name}: {e}') from None   # raised while unpickling a tensor
    except Exception as e:  # pylint: disable=broad-except (any failure reading the file)
      raise _corrupt(name, e) from None
