"""Broken input gives one clear line naming the file, field and value (issue 10, "bad input").

One test (or a few) per row of the issue's table, in its order, then the command line's common
error handling. The real fixture is read-only: `broken_root` copies only the tables a test
breaks into tmp_path and symlinks everything else; a sensor file to break is replaced by a copy.
No network is compiled here.
"""

import json
import os
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.geometry_utils import BoxVisibility

from cftrack_jax import cli
from cftrack_jax import file_detections
from cftrack_jax.data import convert
from cftrack_jax.data import nuscenes_reader
from cftrack_jax.data.nuscenes_reader import DataError
from eval import validate
from train import config_util

ROOT = pathlib.Path(__file__).resolve().parents[1]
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
  return ['train', '--config', str(ROOT / 'configs' / 'synthetic_small.py'), '--workdir',
          str(workdir), *overrides]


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
  # convert.DEFAULT_CONFIG is a module of the installed package, not a path: it imports in a
  # fresh interpreter started elsewhere, with neither its folder nor PYTHONPATH on sys.path.
  code = ('import sys; sys.path = [p for p in sys.path if p not in ("", ".")]; '
          f'import {convert.DEFAULT_CONFIG} as c; print(c.get_config().data.max_pc)')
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
