"""The torch-free checkpoint reader (cftrack_jax/interop/torch_file.py) on files built by hand in
torch.save's two layouts (tests/helpers/checkpoints.py; no PyTorch here)."""

from __future__ import annotations

import collections
import io
import pickle
import tarfile

import numpy as np
import pytest

from cftrack_jax.interop import torch_file
from tests.helpers import checkpoints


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
  checkpoints.SAVERS[fmt](path, checkpoints.sample_object(fmt))
  _check_sample(torch_file.load(path))


def test_reader_zip_big_endian_and_archive_name(tmp_path):
  path = tmp_path / 'model_last.pth'
  checkpoints.save_zip(path, checkpoints.sample_object('zip'), byteorder='big', name='model_last')
  _check_sample(torch_file.load(path))


def test_reader_refuses_foreign_globals(tmp_path):
  system = checkpoints.Global('os', 'system')
  evil = {'state_dict': {'x': checkpoints.Call(system, ('echo pwned',))}}
  for fmt, saver in checkpoints.SAVERS.items():
    path = tmp_path / f'evil_{fmt}.pth'
    saver(path, evil)
    with pytest.raises(torch_file.TorchFileError, match=r'evil_\w+\.pth.*os\.system'):
      torch_file.load(path)
  path = tmp_path / 'module.pth'   # torch.save(model): a pickled nn.Module class
  dla_seg = checkpoints.Global('model.networks.dla', 'DLASeg')
  checkpoints.save_legacy(path, checkpoints.Call(dla_seg, ()))
  with pytest.raises(torch_file.TorchFileError, match='model.networks.dla.DLASeg'):
    torch_file.load(path)


def test_reader_refuses_broken_files(tmp_path):
  legacy, zipped = tmp_path / 'full.pth', tmp_path / 'full_zip.pth'
  checkpoints.save_legacy(legacy, checkpoints.sample_object('legacy'))
  checkpoints.save_zip(zipped, checkpoints.sample_object('zip'))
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
  storage = checkpoints.Storage(np.zeros(4, np.float32), '0')
  checkpoints.save_zip(past, {'x': checkpoints.tensor(storage, 2, (3,), (1,))})
  with pytest.raises(torch_file.TorchFileError, match='reads past its storage'):
    torch_file.load(past)
