"""The mapping of CenterFusion's state dicts into ours and `cftrack import` (no PyTorch here: the
files are built by hand in torch.save's two layouts, the state dicts by the inverse of the
mapping, written independently in tests/helpers/checkpoints.py from CenterFusion's module names;
the reader itself: test_torch_file.py)."""

from __future__ import annotations

import json
import pathlib

from flax import traverse_util
import jax
import ml_collections
import numpy as np
import pytest

from cftrack_jax import cli
from cftrack_jax.interop import import_weights
from cftrack_jax.training import run_folder
from tests.helpers import checkpoints

ROOT = pathlib.Path(__file__).resolve().parents[2]

# ------------------------------------------------------------ the mapping, by hand (two tables)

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
# The 'conv' node (cftrack_jax/configs/synthetic_small.py): torch's Conv = Sequential(conv, BN).
CONV_TABLE = {
    'params/backbone/ida_up/proj_1/conv/conv/kernel': 'ida_up.proj_1.conv.0.weight',
    'batch_stats/backbone/dla_up/ida_2/node_3/conv/bn/mean':
        'dla_up.ida_2.node_3.conv.1.running_mean',
}

@pytest.fixture(scope='module')
def trees():
  """node -> (config, our flattened ShapeDtypeStructs, random values in our layout)."""
  return checkpoints.random_trees()


@pytest.mark.parametrize('node', ['conv', 'dcn'])
def test_convert_inverse_round_trip(trees, node):
  cfg, shapes, values = trees[node]
  table = DCN_TABLE if node == 'dcn' else CONV_TABLE
  for path, key in table.items():
    assert path in shapes, path
    assert checkpoints.centerfusion_key(path) == key
  sd = checkpoints.centerfusion_dict(values)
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
  sd = checkpoints.centerfusion_dict(values)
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
  sd = checkpoints.centerfusion_dict(values, drop=('tracking.', 'base.pre_img_layer.',
                                                   'base.pre_hm_layer.'))
  sd['base.fc.weight'] = np.ones((1000, 128, 1, 1), np.float32)
  sd['base.fc.bias'] = np.ones((1000,), np.float32)
  fresh = checkpoints.zeros(shapes)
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
  sd = checkpoints.centerfusion_dict(values, drop=tuple(f'{h}.' for h in (
      'tracking', 'dep_sec', 'rot_sec', 'velocity', 'nuscenes_att', 'base.pre_img_layer',
      'base.pre_hm_layer')))
  rng = np.random.default_rng(1)
  feats, hidden = cfg.model.channels[2], cfg.model.head_conv
  for h, c in (('velocity', 3), ('nuscenes_att', 8)):
    sd[f'{h}.0.weight'] = rng.standard_normal((hidden, feats, 3, 3)).astype(np.float32)
    sd[f'{h}.0.bias'] = np.zeros(hidden, np.float32)
    sd[f'{h}.2.weight'] = rng.standard_normal((c, hidden, 1, 1)).astype(np.float32)
    sd[f'{h}.2.bias'] = np.zeros(c, np.float32)
  _, report = import_weights.convert(sd, cfg, fresh=checkpoints.zeros(shapes))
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
  sd = checkpoints.centerfusion_dict(values)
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
    cfg2 = checkpoints.small_config('conv')
    cfg2.model.levels = dcn_cfg.model.levels
    import_weights.convert(checkpoints.centerfusion_dict(dcn_values), cfg2, fresh={})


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
  sd = {'module.' + k: v for k, v in checkpoints.centerfusion_dict(values).items()}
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
  sd = checkpoints.centerfusion_dict(values, drop=('tracking.', 'base.pre_img_layer.',
                                                   'base.pre_hm_layer.'))
  sd['base.fc.weight'] = np.ones((4, 128, 1, 1), np.float32)
  sd['base.fc.bias'] = np.ones((4,), np.float32)
  pth = tmp_path / 'centerfusion_e60.pth'
  checkpoints.save_legacy(pth, {'epoch': 60, 'state_dict': checkpoints.torch_state_dict(
      {f'module.{k}': v for k, v in sd.items()})})
  out = tmp_path / 'runs' / 'imported'
  argv = ['import', '--checkpoint', str(pth), '--config',
          str(ROOT / 'cftrack_jax/configs/synthetic_small.py'),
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
  assert config['model']['channels'] == list(checkpoints.small_config().model.channels)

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
  target = run_folder.state_from_variables(jax.tree.map(np.zeros_like, variables), cfg)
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
