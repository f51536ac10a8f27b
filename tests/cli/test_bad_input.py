"""Broken input gives one clear line naming the file, field and value (issue 10, "bad input";
issue 22, its second round, with Ctrl-C).

One test (or a few) per row of each issue's table, in its order, then (issue 10) the command
line's common error handling. The real fixture is read-only: `broken_root` copies only the
tables a test breaks into tmp_path and symlinks everything else; a sensor file to break is
replaced by a copy. No network is compiled here (the Ctrl-C test runs `cftrack track` on
perturbed ground truth in a subprocess: the tracker's compilation is one of its moments).
"""

import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.geometry_utils import BoxVisibility
import pytest

from cftrack_jax import cli
from cftrack_jax.core import config_util
from cftrack_jax.core import errors
from cftrack_jax.core import interrupts
from cftrack_jax.data import convert
from cftrack_jax.data import nuscenes_reader
from cftrack_jax.data.nuscenes_reader import DataError
from cftrack_jax.detections import file as file_detections
from cftrack_jax.nuscenes import validate
from tests.helpers import checkpoints

ROOT = pathlib.Path(__file__).resolve().parents[2]
CAM = 'CAM_FRONT'


# ----------------------------------------------------------------------------- helpers
def _make_root(tmp_path, real_root, tables=()) -> pathlib.Path:
  """A dataroot of symlinks to the real fixture; the named tables (e.g. 'sample_data') copied,
  writable. Sensor folders are real folders of symlinks, so that one file can be replaced."""
  root = tmp_path / 'nuscenes'
  (root / 'v1.0-mini').mkdir(parents=True)
  for table in (real_root / 'v1.0-mini').iterdir():
    dst = root / 'v1.0-mini' / table.name
    if table.stem in tables:
      dst.write_bytes(table.read_bytes())
    else:
      dst.symlink_to(table)
  for entry in real_root.iterdir():
    if entry.name not in ('v1.0-mini', 'samples'):
      (root / entry.name).symlink_to(entry)
  for channel in (real_root / 'samples').iterdir():
    (root / 'samples' / channel.name).mkdir(parents=True)
    for f in channel.iterdir():
      (root / 'samples' / channel.name / f.name).symlink_to(f)
  return root


@pytest.fixture
def broken_root(tmp_path, real_root):
  return lambda tables=(): _make_root(tmp_path, real_root, tables)


def _first_sample(nusc) -> dict:
  return nusc.get('sample', nusc.scene[0]['first_sample_token'])


def _replace(path: pathlib.Path, data: bytes) -> None:
  path.unlink()   # a symlink into the fixture: never write through it
  path.write_bytes(data)


def _convert_cli(root, tmp_path, capsys, *flags) -> tuple[int, str, str]:
  code = cli.main([*flags, 'convert', '--dataroot', str(root), '--out', str(tmp_path / 'out')])
  out, err = capsys.readouterr()
  return code, out, err


def _one_error_line(err: str, command: str) -> str:
  """The last stderr line, checked to be `cftrack <command>: error: ...` (after any progress)."""
  last = err.rstrip('\n').split('\n')[-1]
  assert last.startswith(f'cftrack {command}: error: '), err
  assert 'Traceback' not in err and err.count('error:') == 1, err
  return last


# ----------------------------------------------------------------------------- nuScenes tables
def test_truncated_table_is_named_not_valid_json(broken_root, tmp_path, capsys):
  root = broken_root(('sample_data',))
  table = root / 'v1.0-mini' / 'sample_data.json'
  table.write_bytes(table.read_bytes()[:5000])
  code, out, err = _convert_cli(root, tmp_path, capsys)
  line = _one_error_line(err, 'convert')
  assert code == 2 and not out
  assert f'{table}: json: not valid JSON' in line


def test_missing_table_and_table_folder(broken_root, tmp_path):
  root = broken_root()
  (root / 'v1.0-mini' / 'sample.json').unlink()
  with pytest.raises(DataError, match='sample.json: file: missing nuScenes table'):
    nuscenes_reader.load_nuscenes('v1.0-mini', root)
  with pytest.raises(DataError, match='v1.0-trainval: version: no such table folder'):
    nuscenes_reader.load_nuscenes('v1.0-trainval', root)


def test_negative_annotation_size_is_refused_naming_the_token(broken_root, real_nusc, tmp_path,
                                                              capsys):
  sample = _first_sample(real_nusc)
  _, boxes, _ = real_nusc.get_sample_data(sample['data'][CAM], box_vis_level=BoxVisibility.ANY)
  token = boxes[0].token
  root = broken_root(('sample_annotation',))
  table = root / 'v1.0-mini' / 'sample_annotation.json'
  anns = json.loads(table.read_text())
  bad = next(a for a in anns if a['token'] == token)
  bad['size'] = [bad['size'][0], -bad['size'][1], bad['size'][2]]
  table.write_text(json.dumps(anns))
  code, _, err = _convert_cli(root, tmp_path, capsys)
  line = _one_error_line(err, 'convert')   # after the progress bar, which was closed first
  assert code == 2
  assert f"sample_annotation.json: sample_annotation[{token!r}].size: {bad['size']!r}" in line
  assert 'must be 3 finite numbers > 0' in line
  assert not list((tmp_path / 'out').rglob('*.npz'))   # nothing was written with it


# ----------------------------------------------------------------------------- radar PCD
def _front_radar(root) -> pathlib.Path:
  nusc = NuScenes('v1.0-mini', str(root), verbose=False)
  sd = nusc.get('sample_data', _first_sample(nusc)['data']['RADAR_FRONT'])
  return root / sd['filename']


def _edit_header(path: pathlib.Path, old: str, new: str) -> None:
  raw = path.read_bytes()
  end = raw.index(b'DATA binary\n')
  header = raw[:end].decode()
  assert old in header
  _replace(path, header.replace(old, new).encode() + raw[end:])


def test_pcd_size_that_disagrees_with_type_is_refused(broken_root, tmp_path, capsys):
  root = broken_root()
  path = _front_radar(root)
  _edit_header(path, 'SIZE 4 4 4 1 2', 'SIZE 4 4 8 1 2')   # z: F with 8 bytes, stored in 4
  code, _, err = _convert_cli(root, tmp_path, capsys)
  line = _one_error_line(err, 'convert')
  assert code == 2
  assert (f'{path}: SIZE of z: TYPE F SIZE 8 COUNT 1; a nuScenes radar scan has TYPE F SIZE 4 '
          'COUNT 1') in line


@pytest.mark.parametrize('old,new,field', [
    ('TYPE F F F I I', 'TYPE F F F F I', 'TYPE of dyn_prop'),
    ('COUNT 1 1 1', 'COUNT 1 1 2', 'COUNT of z'),
    ('FIELDS x y z', 'FIELDS y x z', 'FIELDS'),
    ('SIZE 4 4 4 1 2 4 4 4 4 4 1 1 1 1 1 1 1 1', 'SIZE 4 4 4 1 2 4 4 4 4 4 1 1 1 1 1 1 1', 'SIZE'),
    ('HEIGHT 1', 'HEIGHT 2', 'WIDTH/HEIGHT/POINTS'),
    ('VERSION 0.7', 'VERSIO 0.7', 'VERSION'),
])
def test_pcd_header_of_another_layout_names_the_field(broken_root, old, new, field):
  path = _front_radar(broken_root())
  assert nuscenes_reader.load_radar_sweep(str(path)).shape[0] == 18   # the real header passes
  _edit_header(path, old, new)
  with pytest.raises(DataError) as e:
    nuscenes_reader.load_radar_sweep(str(path))
  assert e.value.path == str(path) and e.value.field == field, e.value


# ----------------------------------------------------------------------------- detections files
def _box(**kw) -> dict:
  box = dict(sample_token='tok', translation=[600.0, 1600.0, 1.0], size=[1.9, 4.5, 1.6],
             rotation=[1.0, 0.0, 0.0, 0.0], velocity=[0.0, 0.0], detection_name='car',
             detection_score=0.5, attribute_name='')
  box.update(kw)
  return box


def _detections_file(tmp_path, results: dict) -> pathlib.Path:
  path = tmp_path / 'dets.json'
  path.write_text(json.dumps({'meta': {}, 'results': results}))   # NaN is written as NaN
  return path


def test_nan_translation_names_token_index_and_field(tmp_path):
  path = _detections_file(tmp_path, {'tok': [_box(), _box(translation=[float('nan'), 0, 0])]})
  with pytest.raises(file_detections.DetectionsFileError) as e:
    file_detections.load_results(path)
  assert str(e.value) == (f"{path}: results['tok'][1].translation = [nan, 0, 0]: must be 3 "
                          'finite numbers (global x, y, z in m)')


@pytest.mark.parametrize('field,value,why', [
    ('size', [1.9, -4.5, 1.6], 'every extent must be > 0'),
    ('detection_score', float('nan'), 'must be a number in [0, 1]'),
    ('velocity', [0.0], 'must be 2 numbers'),
    ('detection_name', 'tank', 'is not a detection class'),
])
def test_other_bad_box_values_are_named(tmp_path, field, value, why):
  path = _detections_file(tmp_path, {'tok': [_box(**{field: value})]})
  with pytest.raises(file_detections.DetectionsFileError,
                     match=rf"results\['tok'\]\[0\]\.{field} = .*: {re.escape(why)}"):
    file_detections.load_results(path)


def test_zero_rotation_is_refused_with_the_tolerance(tmp_path):
  path = _detections_file(tmp_path, {'tok': [_box(rotation=[0, 0, 0, 0])]})
  with pytest.raises(file_detections.DetectionsFileError,
                     match=r"results\['tok'\]\[0\]\.rotation = \[0, 0, 0, 0\]: not a unit "
                     r'quaternion \(norm 0, allowed 1 \+- 0.001\)'):
    file_detections.load_results(path)
  tol = file_detections.QUATERNION_TOL
  assert tol == validate.QUATERNION_TOL   # what `cftrack eval` accepts
  q = np.array([1.0, 2.0, 3.0, 4.0])
  ok = _detections_file(tmp_path, {'tok': [_box(rotation=list(q / np.linalg.norm(q) * 1.0005))]})
  assert file_detections.load_results(ok)['tok']
  far = _detections_file(tmp_path, {'tok': [_box(rotation=list(q / np.linalg.norm(q) * 1.002))]})
  with pytest.raises(file_detections.DetectionsFileError, match='not a unit quaternion'):
    file_detections.load_results(far)


def test_no_token_in_the_split_is_an_error(tmp_path):
  results = {'a': [_box(sample_token='a')], 'b': []}
  with pytest.raises(file_detections.DetectionsFileError,
                     match=r'dets.json: none of its 2 sample tokens is in the split \(3 samples\)'
                     r': a, b'):
    file_detections.check_tokens(results, ['x', 'y', 'z'], tmp_path / 'dets.json')


def test_some_foreign_tokens_are_counted_on_a_warning_line(tmp_path, capsys):
  results = {'x': [], 'a': [_box(sample_token='a')]}
  assert file_detections.check_tokens(results, ['x', 'y'], 'dets.json') is results
  err = capsys.readouterr().err
  assert err == ('warning: dets.json: 1 of its 2 sample tokens are not in the split and are '
                 'ignored: a\n')


@pytest.fixture(scope='module')
def track_cache(tmp_path_factory):
  return tmp_path_factory.mktemp('track_cache')


def _track_cli(real_root, tmp_path, track_cache, detections) -> list[str]:
  return ['track', '--detections', str(detections), '--dataroot', str(real_root),
          '--out', str(tmp_path / 'tracked'), f'--config.cache_dir={track_cache}']


def test_track_refuses_a_file_of_another_split(real_root, tmp_path, track_cache, capsys):
  path = _detections_file(tmp_path, {'not-a-token': [_box(sample_token='not-a-token')]})
  assert cli.main(_track_cli(real_root, tmp_path, track_cache, path)) == 2
  line = _one_error_line(capsys.readouterr().err, 'track')
  assert f'{path}: none of its 1 sample tokens is in the split' in line


def test_track_refuses_a_nan_translation(real_root, tmp_path, track_cache, capsys):
  src = json.loads((real_root / 'results' /
                    'trelpy_pointpillars_lidar_det_scene-0916.json').read_text())['results']
  token = next(t for t, boxes in src.items() if len(boxes) > 2)
  src[token][2]['translation'][1] = float('nan')
  path = _detections_file(tmp_path, src)
  assert cli.main(_track_cli(real_root, tmp_path, track_cache, path)) == 2
  line = _one_error_line(capsys.readouterr().err, 'track')
  assert f"results[{token!r}][2].translation = [" in line and 'must be 3 finite numbers' in line


# ----------------------------------------------------------------------------- cftrack train
def _train_argv(workdir, *overrides) -> list[str]:
  return ['train', '--config', str(ROOT / 'cftrack_jax' / 'configs' / 'synthetic_small.py'),
          '--workdir', str(workdir), *overrides]


@pytest.mark.parametrize('override,message', [
    ('--config.batch_size=0', 'config key batch_size = 0: must be an integer >= 1'),
    ('--config.total_steps=-5', 'config key total_steps = -5: must be an integer >= 0'),
])
def test_bad_run_length_is_a_config_error(tmp_path, capsys, override, message):
  with pytest.raises(config_util.ConfigError, match=message):
    config_util.parse_train_argv(_train_argv(tmp_path / 'run', override)[1:])
  assert cli.main(_train_argv(tmp_path / 'run', override)) == 2
  assert message in _one_error_line(capsys.readouterr().err, 'train')
  assert not (tmp_path / 'run').exists()


def test_workdir_that_is_a_file_is_named(tmp_path, capsys):
  path = tmp_path / 'file'
  path.write_text('x')
  assert cli.main(_train_argv(path)) == 2
  line = _one_error_line(capsys.readouterr().err, 'train')
  assert f"--workdir {str(path)!r}: a file, not a folder" in line
  with pytest.raises(config_util.ConfigError, match=rf'\({path} is\)'):
    config_util.check_workdir(path / 'run')
  config_util.check_workdir(tmp_path / 'new' / 'run')   # a folder yet to be made is fine


# ----------------------------------------------------------------------------- default config
def test_default_config_resolves_from_any_folder(real_root, tmp_path, capsys, monkeypatch):
  monkeypatch.chdir(tmp_path)   # no configs/ folder here
  assert cli.build_parser().parse_args(['convert', '--dataroot', 'D', '--out', 'O']).config is None
  assert cli.main(['convert', '--dataroot', str(real_root), '--out', 'cache']) == 0
  assert json.loads(capsys.readouterr().out)['samples_written'] == 41
  # convert.DEFAULT_CONFIG names an installed config, not a path: it loads in a fresh
  # interpreter started elsewhere, with neither the checkout nor PYTHONPATH on sys.path.
  code = ('import sys; sys.path = [p for p in sys.path if p not in ("", ".")]; '
          'from cftrack_jax.data import convert; print(convert.load_config(None).data.max_pc)')
  out = subprocess.run([sys.executable, '-c', code], cwd=tmp_path, capture_output=True,
                       text=True, check=True, env={**os.environ, 'PYTHONPATH': ''}).stdout
  assert out.strip() == str(convert.load_config(None).data.max_pc)
  with pytest.raises(config_util.ConfigError, match="config file 'nope.py' does not exist"):
    convert.load_config('nope.py')


# ----------------------------------------------------------------------------- the command line
def test_debug_shows_the_traceback(broken_root, tmp_path, capsys):
  root = broken_root(('sample_data',))
  table = root / 'v1.0-mini' / 'sample_data.json'
  table.write_text('{')
  with pytest.raises(DataError, match='not valid JSON'):
    cli.main(['--debug', 'convert', '--dataroot', str(root), '--out', str(tmp_path / 'out')])
  with pytest.raises(config_util.ConfigError, match='batch_size = 0'):
    cli.main(['--debug', *_train_argv(tmp_path / 'run', '--config.batch_size=0')])
  assert not capsys.readouterr().err


def test_unknown_errors_are_not_swallowed(monkeypatch, tmp_path):
  def boom(*_, **__):
    raise ZeroDivisionError('a bug, not bad input')
  monkeypatch.setattr(convert, 'convert', boom)
  with pytest.raises(ZeroDivisionError):
    cli.main(['convert', '--dataroot', str(tmp_path), '--out', str(tmp_path / 'out')])


def test_every_project_error_is_one_cftrack_error(monkeypatch, tmp_path, capsys):
  """One base class: every error class of the project (cftrack_jax/, benchmarks/, studies/)
  derives from errors.CftrackError, which the command line prints as one line (status 2);
  each keeps the builtin base its callers catch. The dataset readers' and the trainer's
  DataError are one class."""
  import ast  # pylint: disable=g-import-not-at-top
  import importlib  # pylint: disable=g-import-not-at-top

  from cftrack_jax.training import trainer  # pylint: disable=g-import-not-at-top
  found = []
  for path in sorted([*(ROOT / 'cftrack_jax').rglob('*.py'), *(ROOT / 'benchmarks').glob('*.py'),
                      *(ROOT / 'studies').glob('*.py')]):
    module = '.'.join(path.relative_to(ROOT).with_suffix('').parts).replace('.__init__', '')
    found += [(module, node.name) for node in ast.parse(path.read_text()).body
              if isinstance(node, ast.ClassDef) and node.name.endswith('Error')]
  assert len(found) >= 15, found
  for module, name in found:
    cls = getattr(importlib.import_module(module), name)
    assert issubclass(cls, errors.CftrackError), (module, name)
    assert issubclass(cls, (ValueError, RuntimeError)) or cls is errors.CftrackError, name
  assert [n for _, n in found].count('DataError') == 1
  assert trainer.DataError is nuscenes_reader.DataError is errors.DataError
  assert str(errors.DataError('scene.json', 'name', 'missing')) == 'scene.json: name: missing'
  assert str(errors.DataError('batch at step 2: shape')) == 'batch at step 2: shape'

  def refuse(*_, **__):
    raise errors.CftrackError('not usable')
  monkeypatch.setattr(convert, 'convert', refuse)
  assert cli.main(['convert', '--dataroot', str(tmp_path), '--out', str(tmp_path / 'out')]) == 2
  assert _one_error_line(capsys.readouterr().err, 'convert') == (
      'cftrack convert: error: not usable')


# ============================================================================= issue 22
# "Bad input, second round": one test (or a few) per row, in the order.

# ----------------------------------------------------------------------------- scene cameras
def _track_gt_argv(root, out, *flags) -> list[str]:
  return ['track', '--detections', 'gt', '--dataroot', str(root), '--out', str(out), *flags]


@pytest.mark.parametrize('value,message', [
    ('CAM_FRONT,CAM_FRONT', "config key data.cameras = ('CAM_FRONT', 'CAM_FRONT'): 'CAM_FRONT' "
     'appears 2 times; list each camera once'),
    ('CAM_FRONT,CAM_BACK,CAM_FRONT', "'CAM_FRONT' appears 2 times"),
    ('', 'config key data.cameras = (): must name at least one camera channel'),
])
def test_duplicate_or_no_cameras_are_refused_at_parsing(synth_root, tmp_path, capsys, value,
                                                        message):
  from cftrack_jax.configs import synthetic_small  # pylint: disable=g-import-not-at-top
  override = f'--config.data.cameras={value}'
  with pytest.raises(config_util.ConfigError, match=re.escape(message)):
    config_util.apply_overrides(synthetic_small.get_config(), [override])
  argv = _track_gt_argv(synth_root, tmp_path / 'tracked', override, '--config.track.mode=scene')
  assert cli.main(argv) == 2
  line = _one_error_line(capsys.readouterr().err, 'track')
  assert message in line and 'split' not in line   # the key, not the split, is named
  assert not (tmp_path / 'tracked').exists()


# ----------------------------------------------------------------------------- the noise
@pytest.mark.parametrize('text,message', [
    ('center_px=nan', 'noise center_px must be a finite number, got nan'),
    ('depth_m=nan', 'noise depth_m must be a finite number, got nan'),
    ('fp=nan', 'noise fp must be a finite number, got nan'),
    ('seed=nan', 'noise seed must be a finite number, got nan'),
    ('fp=-1', 'noise fp must be >= 0'),
])
def test_non_finite_noise_is_refused_naming_the_key(text, message):
  from cftrack_jax.detections import gt as gt_detections  # pylint: disable=g-import-not-at-top
  with pytest.raises(ValueError, match=re.escape(message)):
    gt_detections.Noise.parse(text)


def test_many_false_boxes_get_their_slots_or_are_refused():
  """fp=500: as many false-box slots as the draws need (2 fp), not 8 without a word; fewer slots
  than fp asked for are refused."""
  from cftrack_jax.detections import gt as gt_detections  # pylint: disable=g-import-not-at-top
  assert gt_detections.Noise.parse('fp=500').num_fp_slots == 1000
  with pytest.raises(ValueError, match=r'fp=500 false boxes per frame do not fit 8 false-box'):
    gt_detections.Noise.parse('fp=500', num_fp_slots=8)


def test_track_refuses_nan_noise_on_one_line(real_root, tmp_path, track_cache, capsys):
  argv = _track_gt_argv(real_root, tmp_path / 'tracked', '--noise', 'seed=nan',
                        f'--config.cache_dir={track_cache}')
  assert cli.main(argv) == 2
  line = _one_error_line(capsys.readouterr().err, 'track')
  assert 'noise seed must be a finite number, got nan' in line
  assert not (tmp_path / 'tracked').exists()


# ----------------------------------------------------------------------------- clip training
@pytest.mark.parametrize('value', ['1', '-2'])
def test_clip_frames_of_one_or_negative_is_refused(tmp_path, capsys, value):
  override = f'--config.loss.clip_frames={value}'
  message = (f'config key loss.clip_frames = {value}: must be 0 (the frame-pair loss) or an '
             'integer >= 2')
  with pytest.raises(config_util.ConfigError, match=re.escape(message)):
    config_util.parse_train_argv(_train_argv(tmp_path / 'run', override)[1:])
  assert cli.main(_train_argv(tmp_path / 'run', override)) == 2
  assert message in _one_error_line(capsys.readouterr().err, 'train')
  assert not (tmp_path / 'run').exists()


def _longest_train_scene(root) -> int:
  from nuscenes.utils import splits  # pylint: disable=g-import-not-at-top
  names = set(splits.create_splits_scenes()['mini_train'])
  scenes = json.loads((root / 'v1.0-mini' / 'scene.json').read_text())
  return max(s['nbr_samples'] for s in scenes if s['name'] in names)


def test_clip_longer_than_every_scene_names_the_key_before_writing(synth_root, tmp_path, capsys):
  longest = _longest_train_scene(synth_root)
  workdir = tmp_path / 'run'
  argv = _train_argv(workdir, f'--config.dataroot={synth_root}',
                     f'--config.loss.clip_frames={longest + 1}')
  assert cli.main(argv) == 2
  line = _one_error_line(capsys.readouterr().err, 'train')
  assert (f'config key loss.clip_frames = {longest + 1}: longer than every scene of '
          f"data.train_split 'mini_train' in {synth_root} (the longest has {longest} samples)"
          in line), line
  assert not workdir.exists()   # no config.json left behind
  cfg = config_util.parse_train_argv(  # as long as the longest scene: a clip
      _train_argv(workdir, f'--config.dataroot={synth_root}',
                  f'--config.loss.clip_frames={longest}')[1:]).config
  assert cfg.loss.clip_frames == longest and not workdir.exists()


# ----------------------------------------------------------------------------- repeated tokens
_DUPLICATED = ('{"meta": {"use_camera": true, "use_lidar": false, "use_radar": true, '
               '"use_map": false, "use_external": false}, "results": {"a": [BOX], "b": [], '
               '"a": []}}')


def _duplicated_file(tmp_path, name: str, box: dict) -> pathlib.Path:
  path = tmp_path / name
  path.write_text(_DUPLICATED.replace('BOX', json.dumps(box)))
  return path


def test_a_sample_token_listed_twice_is_refused_by_every_reader(tmp_path):
  from cftrack_jax.nuscenes import results_format  # pylint: disable=g-import-not-at-top
  from cftrack_jax.viz import scene as viz_scene  # pylint: disable=g-import-not-at-top
  dets = _duplicated_file(tmp_path, 'dets.json', _box(sample_token='a'))
  tracks = _duplicated_file(tmp_path, 'tracking_results.json', dict(
      _box(sample_token='a'), tracking_id='1', tracking_name='car', tracking_score=0.5))
  why = "results: sample token 'a' appears more than once"
  with pytest.raises(file_detections.DetectionsFileError, match=f'{dets}: {why}'):
    file_detections.load_results(dets)                     # track --detections FILE
  with pytest.raises(validate.ResultsError, match=f'{tracks}: {why}'):
    validate.validate_file(tracks, 'tracking', ['a', 'b'], ['car'])   # eval
  with pytest.raises(viz_scene.VizError, match=f'{tracks}: {why}'):
    viz_scene.load_results(tmp_path)                       # viz
  field = tmp_path / 'field.json'   # a box with a field twice: named too
  field.write_text('{"results": {"a": [{"size": [1, 1, 1], "size": [2, 2, 2]}]}}')
  with pytest.raises(ValueError, match=r"results\['a'\]\[0\] has the field 'size' twice"):
    results_format.load_json(field)


def test_track_refuses_a_repeated_sample_token_on_one_line(real_root, tmp_path, track_cache,
                                                          capsys):
  src = json.loads((real_root / 'results' /
                    'trelpy_pointpillars_lidar_det_scene-0916.json').read_text())['results']
  token = next(iter(src))
  text = json.dumps({'meta': {}, 'results': src})
  path = tmp_path / 'dets.json'
  path.write_text(text[:-2] + f', {json.dumps(token)}: []' + text[-2:])   # the token again
  assert cli.main(_track_cli(real_root, tmp_path, track_cache, path)) == 2
  line = _one_error_line(capsys.readouterr().err, 'track')
  assert f'{path}: results: sample token {token!r} appears more than once' in line


# ----------------------------------------------------------------------------- cftrack import
@pytest.fixture(scope='module')
def small_net():
  """(config, flattened variable shapes, random values: variances >= 0) of the 'conv' network
  (tests/helpers/checkpoints.py; nothing is compiled)."""
  return checkpoints.random_trees(('conv',))['conv']


@pytest.mark.parametrize('case', ['foreign', 'empty', 'heads only'])
def test_import_refuses_a_file_that_fills_little_of_the_network(small_net, case):
  from cftrack_jax.interop import import_weights  # pylint: disable=g-import-not-at-top
  cfg, shapes, values = small_net
  sd = {'foreign': {'encoder.layer1.weight': np.ones((4, 4), np.float32)}, 'empty': {},
        'heads only': checkpoints.centerfusion_dict(values, drop=('base.', 'dla_up.', 'ida_up.')),
        }[case]
  why = {'foreign': "none of its 1 tensors matches an array of this network (e.g. "
                    "encoder.layer1.weight)",
         'empty': 'its state dict is empty', 'heads only': 'arrays from its'}[case]
  with pytest.raises(import_weights.WeightsError) as e:
    import_weights.convert(sd, cfg, fresh=checkpoints.zeros(shapes), source='x.pth')
  msg = str(e.value)
  assert msg.startswith('x.pth: fills ') and why in msg, msg
  assert f'less than the {import_weights.MIN_SHARE:.0%} required' in msg and \
      '--allow-partial' in msg
  _, report = import_weights.convert(sd, cfg, fresh=checkpoints.zeros(shapes), source='x.pth',
                                     allow_partial=True)
  assert len(report.new) == len(shapes) - len(report.loaded)


@pytest.mark.parametrize('key,bad,message', [
    ('hm.0.weight', float('nan'), 'hm.0.weight holds 1 non-finite value(s)'),
    ('base.level0.1.weight', float('inf'), 'base.level0.1.weight holds 1 non-finite value(s)'),
    ('base.base_layer.1.running_var', -1.0,
     'base.base_layer.1.running_var (a BatchNorm running_var) holds 1 negative value(s), the '
     'least -1'),
])
def test_import_refuses_non_finite_weights_and_negative_variances(small_net, key, bad, message):
  from cftrack_jax.interop import import_weights  # pylint: disable=g-import-not-at-top
  cfg, shapes, values = small_net
  sd = checkpoints.centerfusion_dict(values)
  sd[key] = sd[key].copy()
  sd[key].reshape(-1)[3] = bad
  with pytest.raises(import_weights.WeightsError, match=re.escape(f'x.pth: {message}')):
    import_weights.convert(sd, cfg, fresh=checkpoints.zeros(shapes), source='x.pth',
                           allow_partial=True)


def _import_argv(pth, out, *flags) -> list[str]:
  return ['import', '--checkpoint', str(pth), '--config',
          str(ROOT / 'cftrack_jax' / 'configs' / 'synthetic_small.py'), '--out', str(out), *flags]


def test_cli_import_refuses_a_foreign_file_unless_allow_partial(tmp_path, capsys, monkeypatch):
  from cftrack_jax.interop import import_weights  # pylint: disable=g-import-not-at-top
  pth = tmp_path / 'other.pth'
  checkpoints.save_zip(pth, {'state_dict': checkpoints.torch_state_dict(
      {'encoder.w': np.ones(3, np.float32)}, keys='zip')})
  out = tmp_path / 'W'
  assert cli.main(_import_argv(pth, out)) == 2
  line = _one_error_line(capsys.readouterr().err, 'import')
  assert 'other.pth: fills 0 of the network' in line and 'none of its 1 tensors' in line
  assert not out.exists() and list(tmp_path.iterdir()) == [pth]   # nothing left behind
  with pytest.raises(SystemExit):
    cli.main(['import', '--help'])
  assert "less than 50% of the network's" in ' '.join(capsys.readouterr().out.split())
  assert import_weights.MIN_SHARE == 0.5   # the share the help states

  class Report:
    def summary(self):
      return 'imported'

  seen = {}
  monkeypatch.setattr(import_weights, 'import_checkpoint',
                      lambda *a, allow_partial=False, **k: seen.update(allow=allow_partial)
                      or Report())
  assert cli.main(_import_argv(pth, out, '--allow-partial')) == 0   # the flag reaches it
  assert seen == {'allow': True}


def test_cli_import_checks_that_out_is_writable_before_the_work(tmp_path, capsys):
  out = pathlib.Path('/proc') / 'cftrack-test' / 'W'   # no folder can be made there, even as root
  assert cli.main(_import_argv(tmp_path / 'absent.pth', out)) == 2
  line = _one_error_line(capsys.readouterr().err, 'import')
  assert line.startswith(f'cftrack import: error: --out {out}: cannot create a folder in /proc')
  # (the missing checkpoint was never opened: the folder is checked first)


# ----------------------------------------------------------------------------- the reader
def test_reader_fuzzed_files_fail_only_with_its_own_error(tmp_path):
  """Cut and bit-flipped copies of tests/helpers/checkpoints.py's sample checkpoints (both
  formats), with a fixed seed: each one loads or raises TorchFileError naming the file, nothing
  else (the first reader let MemoryError, OverflowError, NotImplementedError, zlib.error ...
  through)."""
  from cftrack_jax.interop import torch_file  # pylint: disable=g-import-not-at-top
  sources = {}
  for fmt, saver in checkpoints.SAVERS.items():
    saver(tmp_path / f'{fmt}.pth', checkpoints.sample_object(fmt))
    sources[fmt] = (tmp_path / f'{fmt}.pth').read_bytes()
  rng = np.random.default_rng(22)
  path = tmp_path / 'fuzzed.pth'
  outcomes = {'loaded': 0, 'refused': 0}
  for i in range(600):
    raw = bytearray(sources[('zip', 'legacy')[i % 2]])
    if i % 3 == 0:
      raw = raw[:rng.integers(len(raw))]
    else:
      for j in rng.integers(len(raw), size=rng.choice([1, 2, 3, 8])):
        raw[j] ^= 1 << int(rng.integers(8))
    path.write_bytes(bytes(raw))
    try:
      torch_file.load(path)
      outcomes['loaded'] += 1
    except torch_file.TorchFileError as e:
      assert str(e).startswith(f'{path}: ') and '\n' not in str(e), (i, str(e))
      outcomes['refused'] += 1
  assert outcomes['refused'] > 400, outcomes


def test_reader_refuses_a_view_larger_than_its_storage_before_allocating(tmp_path):
  from cftrack_jax.interop import torch_file  # pylint: disable=g-import-not-at-top
  cases = {   # (shape, stride, offset) over a storage of 4 elements
      'huge': ((100000, 100000), (0, 0), 0,
               '10000000000 elements, more than its storage 0 holds (4)'),
      'past': ((3,), (1,), 2, 'reads past its storage 0 of 4 elements'),
      'negative': ((2,), (-1,), 3, 'negative size, stride or offset'),
  }
  for name, (shape, stride, offset, why) in cases.items():
    for fmt, saver in checkpoints.SAVERS.items():
      path = tmp_path / f'{name}_{fmt}.pth'
      storage = checkpoints.Storage(np.zeros(4, np.float32), '0')
      saver(path, {'x': checkpoints.tensor(storage, offset, shape, stride)})
      with pytest.raises(torch_file.TorchFileError, match=re.escape(why)) as e:
        torch_file.load(path)
      assert str(e.value).startswith(f'{path}: '), e.value


# ----------------------------------------------------------------------------- a run's config
@pytest.mark.parametrize('content,why', [
    ('{"data": {"cameras": ["CAM_FRONT"]}, "model": {', 'not valid JSON'),
    ('[]', "a JSON list, not the object of a run's config"),
    ('"x"', "a JSON str, not the object of a run's config"),
    ('{"seed": 0}', "not a run's config: no data, model, track section(s)"),
])
def test_track_checkpoint_with_a_broken_config_json_names_the_file(real_root, tmp_path, capsys,
                                                                   content, why):
  workdir = tmp_path / 'W'
  workdir.mkdir()
  (workdir / 'config.json').write_text(content)
  argv = ['track', '--checkpoint', str(workdir), '--dataroot', str(real_root), '--out',
          str(tmp_path / 'tracked')]
  assert cli.main(argv) == 2
  line = _one_error_line(capsys.readouterr().err, 'track')
  assert f'{workdir / "config.json"}: {why}' in line, line


# ----------------------------------------------------------------------------- Ctrl-C
_INTERRUPTED = 'cftrack track: interrupted'


def _interrupt_run(argv, env=None, when=None, delay_s=0.0, timeout_s=120.0):
  """Runs argv in its own session and sends SIGINT to its process group (as a terminal's
  Ctrl-C) `delay_s` after the first stderr line containing `when` (None: after the start).
  Returns (exit status, seconds from the signal to the exit, stderr)."""
  proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT,
                          env={**os.environ, **(env or {})}, start_new_session=True)
  lines, seen = [], threading.Event()

  def read():
    for raw in proc.stderr:
      lines.append(raw.decode(errors='replace'))
      if when is None or when in lines[-1]:
        seen.set()

  reader = threading.Thread(target=read, daemon=True)
  reader.start()
  try:
    if when is None:
      seen.set()
    assert seen.wait(timeout_s), ''.join(lines)[-3000:]
    time.sleep(delay_s)
    os.killpg(proc.pid, signal.SIGINT)
    sent = time.monotonic()
    proc.wait(timeout=60)
    after_s = time.monotonic() - sent
  finally:
    if proc.poll() is None:
      os.killpg(proc.pid, signal.SIGKILL)
  reader.join(10)
  return proc.returncode, after_s, ''.join(lines)


def _ours(err: str) -> list[str]:
  """stderr without JAX's compile log (JAX_LOG_COMPILES) lines."""
  return [line for line in err.splitlines() if line and not line.startswith('WARNING:jax')]


def test_ctrl_c_stops_track_early_and_during_compilation(synth_root, small_cfg_factory,
                                                         tmp_path):
  """One SIGINT while importing / reading (2 s in: before the fix JAX's gc callback swallowed
  it and the run went on) and one as XLA compiles the tracker (before: a traceback, then a
  segfault, exit 139): exit 130 within a few seconds, the one line, no traceback, no --out."""
  cache = small_cfg_factory().cache_dir
  for name, when, delay in (('early', None, 2.0),
                            ('compiling', 'MLIR module conversion jit(track_scenes)', 0.0)):
    out = tmp_path / name
    argv = [sys.executable, '-m', 'cftrack_jax.cli',
            *_track_gt_argv(synth_root, out, f'--config.cache_dir={cache}')]
    # Without the persistent compilation cache: the second press must land in a real compile.
    code, after_s, err = _interrupt_run(
        argv, {'JAX_LOG_COMPILES': '1', 'JAX_ENABLE_COMPILATION_CACHE': '0'}, when, delay)
    assert code == 130, (name, code, err[-3000:])
    assert _ours(err) == [_INTERRUPTED], (name, err[-3000:])
    assert 'Traceback' not in err and after_s < interrupts.GRACE_S + 3, (name, after_s)
    assert not out.exists(), name


_SCRIPT = '''
import ctypes, gc, sys, time
from cftrack_jax.core import interrupts
mode = sys.argv[1]
if mode == 'gc':   # most of the time in a gc callback, where an exception is dropped
  gc.callbacks.append(lambda phase, info: time.sleep(0.3))
handler = interrupts.Interrupts('test', install=True, grace_s=float(sys.argv[2]))
libc = ctypes.CDLL(None)
mutex = ctypes.create_string_buffer(64)
with handler:
  try:
    print('ready', file=sys.stderr, flush=True)
    if mode == 'gc':
      while True:
        gc.collect()
        time.sleep(0.1)
    else:          # stuck in C with the GIL released, as in a long XLA call: no handler runs
      libc.pthread_mutex_lock(mutex)
      libc.pthread_mutex_lock(mutex)
  except KeyboardInterrupt:
    handler.interrupted()
'''


@pytest.mark.parametrize('mode,grace_s', [('gc', 10.0), ('stuck', 1.0)])
def test_ctrl_c_is_not_swallowed_and_ends_a_stuck_process(tmp_path, mode, grace_s):
  """A press that lands in a gc callback is raised again outside it (well within the grace
  period, so by the main thread); a main thread stuck in C is ended by the watchdog when the
  grace period is over."""
  script = tmp_path / 'script.py'
  script.write_text(_SCRIPT)
  # 'stuck': the press comes 0.5 s after 'ready', once the main thread is inside the lock.
  code, after_s, err = _interrupt_run([sys.executable, str(script), mode, str(grace_s)],
                                      {'PYTHONPATH': str(ROOT)}, when='ready',
                                      delay_s=0.5 if mode == 'stuck' else 0.0)
  assert code == 130 and err.splitlines() == ['ready', 'cftrack test: interrupted'], err
  if mode == 'gc':
    assert after_s < 3.0, after_s
  else:
    assert grace_s - 0.2 < after_s < grace_s + 3.0, after_s


def test_interrupted_command_leaves_no_half_written_out(tmp_path, capsys, monkeypatch):
  """In-process (the KeyboardInterrupt comes back to the caller): what the command wrote into
  --out is removed, a folder it made entirely; files that were there before and that it left
  alone stay."""
  from cftrack_jax.evaluation import track  # pylint: disable=g-import-not-at-top
  out = tmp_path / 'out'

  def interrupted_run(args):
    pathlib.Path(args.out).mkdir(exist_ok=True)
    (pathlib.Path(args.out) / 'tracking_results.json').write_text('{"par')
    (pathlib.Path(args.out) / 'plots').mkdir()
    raise KeyboardInterrupt

  monkeypatch.setattr(track, 'run', interrupted_run)
  argv = ['track', '--detections', 'gt', '--dataroot', 'D', '--out', str(out)]
  with pytest.raises(KeyboardInterrupt):
    cli.main(argv)
  assert capsys.readouterr().err == f'{_INTERRUPTED}\n' and not out.exists()

  out.mkdir()   # a folder of an earlier run
  (out / 'notes.txt').write_text('mine')
  (out / 'tracking_results.json').write_text('{"old": 1}')
  os.utime(out / 'tracking_results.json', ns=(0, 0))
  with pytest.raises(KeyboardInterrupt):
    cli.main(argv)
  assert sorted(p.name for p in out.iterdir()) == ['notes.txt']   # rewritten and new: gone
  assert interrupts.GUARDED == ('synth', 'track', 'viz', 'import')


def test_unsafe_frames_are_gc_callbacks_and_finalizers():
  import gc  # pylint: disable=g-import-not-at-top
  seen = []

  def callback(phase, info):
    del phase, info
    seen.append(interrupts.unsafe_frame(sys._getframe()))  # pylint: disable=protected-access

  class Finalized:
    def __del__(self):
      seen.append(interrupts.unsafe_frame(sys._getframe()))  # pylint: disable=protected-access

  gc.callbacks.append(callback)
  try:
    gc.collect()
  finally:
    gc.callbacks.remove(callback)
  Finalized()
  assert seen and all(seen)
  assert not interrupts.unsafe_frame(sys._getframe())  # pylint: disable=protected-access


# ----------------------------------------------------------------------------- convert: sizes
def test_bad_size_of_an_annotation_no_camera_sees_is_refused(broken_root, real_nusc, tmp_path,
                                                             capsys):
  """The README's rule holds for every annotation of a converted sample, not only for the
  boxes a tracked camera sees."""
  sample = _first_sample(real_nusc)
  _, boxes, _ = real_nusc.get_sample_data(sample['data'][CAM], box_vis_level=BoxVisibility.ANY)
  seen = {b.token for b in boxes}
  token = next(t for t in sample['anns'] if t not in seen)   # behind or beside CAM_FRONT
  root = broken_root(('sample_annotation',))
  table = root / 'v1.0-mini' / 'sample_annotation.json'
  anns = json.loads(table.read_text())
  bad = next(a for a in anns if a['token'] == token)
  bad['size'] = [bad['size'][0], 0.0, bad['size'][2]]
  table.write_text(json.dumps(anns))
  code, _, err = _convert_cli(root, tmp_path, capsys)
  line = _one_error_line(err, 'convert')
  assert code == 2
  assert f"sample_annotation.json: sample_annotation[{token!r}].size: {bad['size']!r}" in line
  assert not list((tmp_path / 'out').rglob('*.npz'))
  readme = (ROOT / 'docs' / 'cli.md').read_text()   # the command line's bad-input list
  assert 'an annotation of a converted sample whose `size` is not three positive numbers' in \
      ' '.join(readme.split())
