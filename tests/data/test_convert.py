"""Conversion: resumable after an interruption, and clear about broken inputs."""

import argparse
import json
import os
import pathlib
import re
import shutil

import numpy as np
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import RadarPointCloud
import pytest

from cftrack_jax.data import convert
from cftrack_jax.data import nuscenes_reader as R
from cftrack_jax.data import pipeline
from cftrack_jax.data.nuscenes_reader import DataError

CAM = 'CAM_FRONT'


@pytest.fixture(scope='module')
def cfg():
  c = convert.load_config('cftrack_jax/configs/synthetic_small.py')
  c.batch_size = 2
  return c


@pytest.fixture(scope='module')
def full_cache(tmp_path_factory, real_root, real_nusc, cfg):
  out = tmp_path_factory.mktemp('full')
  stats = convert.convert(str(real_root), 'v1.0-mini', out, (CAM,), cfg.data, progress=False,
                          nusc=real_nusc)
  assert stats['samples_written'] == 41 and stats['samples_skipped'] == 0
  return out


def _cache_files(root: pathlib.Path):
  return sorted(p.relative_to(root) for p in root.rglob('*') if p.is_file())


def test_resumes_after_interruption(tmp_path, real_root, real_nusc, cfg, full_cache,
                                    monkeypatch):
  read = R.Reader.read
  calls = []

  def flaky(self, *args):
    calls.append(1)
    if len(calls) == 8:
      raise KeyboardInterrupt('killed mid-way')
    return read(self, *args)

  monkeypatch.setattr(R.Reader, 'read', flaky)
  out = tmp_path / 'cache'
  with pytest.raises(KeyboardInterrupt):
    convert.convert(str(real_root), 'v1.0-mini', out, (CAM,), cfg.data, progress=False,
                    nusc=real_nusc)
  files = _cache_files(out)
  assert len([f for f in files if f.suffix == '.npz']) == 7
  assert not any('.tmp' in f.name for f in files)
  assert not any(f.name == convert.INDEX for f in files)   # the sequence is not complete yet
  with pytest.raises(DataError, match='run `cftrack convert`'):
    pipeline.cached_sequences(tmp_path / 'nothing', None, (CAM,), cfg.data)
  monkeypatch.setattr(R.Reader, 'read', read)
  stats = convert.convert(str(real_root), 'v1.0-mini', out, (CAM,), cfg.data, progress=False,
                          nusc=real_nusc)
  assert stats['samples_skipped'] == 7 and stats['samples_written'] == 34
  assert _cache_files(out) == _cache_files(full_cache)
  for rel in _cache_files(out):
    if rel.suffix == '.npz':
      with np.load(out / rel) as a, np.load(full_cache / rel) as b:
        assert a.files == b.files
        for k in a.files:
          np.testing.assert_array_equal(a[k], b[k])
    else:
      assert (out / rel).read_text() == (full_cache / rel).read_text()


def test_cli_run_skips_finished_samples(full_cache, real_root, capsys):
  args = argparse.Namespace(dataroot=str(real_root), version='v1.0-mini', out=str(full_cache),
                            cameras=(CAM,), config='cftrack_jax/configs/synthetic_small.py')
  assert convert.run(args) == 0
  stats = json.loads(capsys.readouterr().out)
  assert stats['samples_skipped'] == 41 and stats['samples_written'] == 0


def test_cache_written_for_other_settings_is_refused(full_cache, real_root, real_nusc, cfg):
  other = cfg.data.copy_and_resolve_references()
  other.max_pc = 64
  with pytest.raises(DataError, match='max_pc'):
    convert.convert(str(real_root), 'v1.0-mini', full_cache, (CAM,), other, progress=False,
                    nusc=real_nusc)
  with pytest.raises(DataError, match='reader.max_pc'):
    pipeline.cached_sequences(full_cache, None, (CAM,), other)


# ----------------------------------------------------------------------------- broken inputs
@pytest.fixture
def broken_root(tmp_path, real_root):
  """A copy of the real fixture: tables copied (editable), sensor files symlinked."""
  root = tmp_path / 'nuscenes'
  shutil.copytree(real_root / 'v1.0-mini', root / 'v1.0-mini')
  os.chmod(root / 'v1.0-mini', 0o755)
  for p in (root / 'v1.0-mini').iterdir():
    os.chmod(p, 0o644)
  shutil.copytree(real_root / 'maps', root / 'maps')
  for d in (real_root / 'samples').iterdir():
    (root / 'samples' / d.name).mkdir(parents=True)
    for f in d.iterdir():
      (root / 'samples' / d.name / f.name).symlink_to(f)
  return root


def _first(root, channel):
  nusc = NuScenes('v1.0-mini', str(root), verbose=False)
  sample = nusc.get('sample', nusc.scene[0]['first_sample_token'])
  sd = nusc.get('sample_data', sample['data'][channel])
  return nusc, sample, root / sd['filename']


def _replace(path: pathlib.Path, data: bytes):
  path.unlink()
  path.write_bytes(data)


def _read_pcd(path: pathlib.Path):
  raw = path.read_bytes()
  end = raw.index(b'DATA binary\n') + len(b'DATA binary\n')
  header = raw[:end].decode()
  fields = dict(line.split(' ', 1) for line in header.splitlines() if line[0] != '#')
  kinds = {'F': 'f', 'I': 'i', 'U': 'u'}
  dtype = np.dtype([(n, kinds[t] + s) for n, s, t in zip(
      fields['FIELDS'].split(), fields['SIZE'].split(), fields['TYPE'].split())])
  n = int(fields['WIDTH'])
  # The real files carry trailing bytes after the points (the devkit's reader needs them).
  return header, np.frombuffer(raw[end:end + n * dtype.itemsize], dtype).copy(), raw[
      end + n * dtype.itemsize:]


def _convert(root, cfg, tmp_path):
  return convert.convert(str(root), 'v1.0-mini', tmp_path / 'out', (CAM,), cfg.data,
                         progress=False)


@pytest.mark.parametrize('damage,message', [
    ('missing', 'missing camera image'),
    ('truncated', 'truncated JPEG'),
    ('garbage', 'not a JPEG or PNG'),
])
def test_broken_image_names_the_file(broken_root, cfg, tmp_path, damage, message):
  _, _, path = _first(broken_root, CAM)
  data = path.read_bytes()
  if damage == 'missing':
    path.unlink()
  else:
    _replace(path, data[:len(data) // 2] if damage == 'truncated' else b'hello' * 100)
  with pytest.raises(DataError, match=message) as e:
    _convert(broken_root, cfg, tmp_path)
  assert str(path) in str(e.value)


@pytest.mark.parametrize('damage,message', [
    ('missing', 'missing radar point cloud'),
    ('truncated', 'truncated'),
    ('header', 'DATA|WIDTH|SIZE|header'),
])
def test_broken_pcd_names_the_file(broken_root, cfg, tmp_path, damage, message):
  _, _, path = _first(broken_root, 'RADAR_FRONT')
  data = path.read_bytes()
  if damage == 'missing':
    path.unlink()
  elif damage == 'truncated':
    header, points, _ = _read_pcd(path)
    _replace(path, data[:len(header) + points.nbytes // 2])
  else:
    _replace(path, b'# .PCD v0.7\nVERSION 0.7\nFIELDS x\n' + os.urandom(64))
  with pytest.raises(DataError, match=message) as e:
    _convert(broken_root, cfg, tmp_path)
  assert str(path) in str(e.value)


def test_empty_pcd_is_zero_points(broken_root, real_nusc, cfg):
  _, sample, path = _first(broken_root, 'RADAR_FRONT')
  header, _, _ = _read_pcd(path)
  front = R.load_radar_sweep(str(path.resolve()))
  header = re.sub(r'WIDTH \d+', 'WIDTH 0', re.sub(r'POINTS \d+', 'POINTS 0', header))
  _replace(path, header.encode())
  opts = R.ReaderOptions.from_config(cfg.data, max_pc=1000, radar_sweeps=1)
  nusc = NuScenes('v1.0-mini', str(broken_root), verbose=False)
  broken = R.Reader(nusc, opts).read(sample['token'], CAM, 'scene-0916', 0)
  whole = R.Reader(real_nusc, opts).read(sample['token'], CAM, 'scene-0916', 0)
  assert front.shape[1] > 10
  assert broken.stats['radar_raw'] == whole.stats['radar_raw'] - front.shape[1]
  assert broken.radar_mask.sum() < whole.radar_mask.sum()
  assert np.all(R.load_radar_sweep(str(path)).shape == (18, 0))


def test_nan_radar_points_are_dropped_and_counted(broken_root, cfg):
  _, sample, path = _first(broken_root, 'RADAR_FRONT')
  header, points, tail = _read_pcd(path)
  points['vx_comp'][1:] = np.nan    # the devkit reads a NaN first point as an empty cloud
  _replace(path, header.encode() + points.tobytes() + tail)
  pc = RadarPointCloud.from_file(str(path))
  pc.remove_close(1.0)
  expect = int(np.isnan(pc.points[8]).sum())
  assert expect > 5
  opts = R.ReaderOptions.from_config(cfg.data, radar_sweeps=1)
  nusc = NuScenes('v1.0-mini', str(broken_root), verbose=False)
  rec = R.Reader(nusc, opts).read(sample['token'], CAM, 'scene-0916', 0)
  assert rec.stats['nan_radar'] == expect
  assert np.isfinite(rec.radar).all()


def test_sample_without_annotations_and_scene_of_one_sample(broken_root, cfg, tmp_path):
  tables = broken_root / 'v1.0-mini'
  samples = json.loads((tables / 'sample.json').read_text())
  first = next(s for s in samples if s['prev'] == '')
  anns = json.loads((tables / 'sample_annotation.json').read_text())
  gone = {a['token'] for a in anns if a['sample_token'] == first['token']}
  for a in anns:
    if a['prev'] in gone:
      a['prev'] = ''
  anns = [a for a in anns if a['token'] not in gone]
  (tables / 'sample_annotation.json').write_text(json.dumps(anns))
  for s in samples:
    if s['token'] == first['token']:
      s['next'] = ''
  (tables / 'sample.json').write_text(json.dumps(samples))
  stats = _convert(broken_root, cfg, tmp_path)
  assert stats['samples_written'] == 1 and stats['sequences'] == 1
  (seq,) = pipeline.load_sequences(tmp_path / 'out', 'v1.0-mini', 'all', (CAM,), cfg)
  assert seq.num_frames == 1 and not seq.boxes.mask.any()
  np.testing.assert_array_equal(seq.frames.pre_image[0], seq.frames.image[0])
  with pytest.raises(DataError, match='fewer than one batch'):
    pipeline.make_train_iterator(cfg, tmp_path / 'out', split='all', shard_index=0,
                                 shard_count=1)
  cfg1 = cfg.copy_and_resolve_references()
  cfg1.batch_size = 1
  batch = next(pipeline.make_train_iterator(cfg1, tmp_path / 'out', split='all', shard_index=0,
                                            shard_count=1))
  assert batch.frame.image.shape[0] == 1 and not batch.boxes.mask.any()


# ----------------------------------------------------------------------------- lost objects
TINY = dict(max_pc=4, max_objs=2)


@pytest.fixture(scope='module')
def tiny(tmp_path_factory, synth_root, synth_nusc, cfg):
  """The shared synthetic world converted with max_pc=4 and max_objs=2, and per (scene, frame)
  the radar points and boxes the reader finds with limits nothing reaches."""
  c = cfg.copy_and_resolve_references()
  c.data.update(TINY)
  out = tmp_path_factory.mktemp('tiny')
  convert.convert(str(synth_root), 'v1.0-mini', out, (CAM,), c.data, progress=False,
                  nusc=synth_nusc)
  reader = R.Reader(synth_nusc, R.ReaderOptions.from_config(c.data, max_pc=10 ** 6,
                                                             max_objs=10 ** 4))
  found = {}
  for seq in reader.sequences((CAM,)):
    for i, token in enumerate(seq.sample_tokens):
      radar, mask, _ = R.radar_in_camera(synth_nusc, synth_nusc.get('sample', token), CAM,
                                         reader.opts)
      boxes, stats = reader.read_boxes(token, CAM, seq.scene_name)
      assert stats['truncated_boxes'] == 0 and not mask.all()   # the limits were not reached
      found[seq.scene_name, i] = dict(radar_points=int(mask.sum()), boxes=int(boxes.mask.sum()))
  return c, out, found


def _lost(found, limits):
  """What limits {radar_points: n, boxes: n} cut from counts {radar_points: n, boxes: n}."""
  return {k: max(0, found[k] - limits[k]) for k in found}


def test_cache_records_what_max_pc_and_max_objs_cut(tiny):
  c, out, found = tiny
  limits = dict(radar_points=TINY['max_pc'], boxes=TINY['max_objs'])
  # Every frame has more points and boxes than that.
  assert all(f['radar_points'] > TINY['max_pc'] and f['boxes'] > TINY['max_objs']
             for f in found.values())
  seen = 0
  for seq in convert.read_index(out):
    for i, frame in enumerate(seq['frames']):
      rec = convert.load_record(pathlib.Path(seq['dir']) / frame['file'])
      want = _lost(found[seq['scene_name'], i], limits)
      assert {k: int(v) for k, v in pipeline.lost_counts(rec).items()} == want
      assert rec['stats']['truncated_radar'] == want['radar_points']
      assert rec['stats']['truncated_boxes'] == want['boxes']
      kept = found[seq['scene_name'], i]
      assert rec['radar_mask'].sum() == min(kept['radar_points'], TINY['max_pc'])
      assert rec['boxes'].mask.sum() == min(kept['boxes'], TINY['max_objs'])
      seen += 1
  assert seen == len(found)


def test_load_sequences_exposes_what_was_cut(tiny, synth_root):
  c, out, found = tiny
  limits = dict(radar_points=TINY['max_pc'], boxes=TINY['max_objs'])
  longest = max(i for _, i in found) + 1
  cached = pipeline.load_sequences(out, 'v1.0-mini', 'all', (CAM,), c, t_max=longest + 2)
  direct = pipeline.load_sequences(synth_root, 'v1.0-mini', 'all', (CAM,), c,
                                   t_max=longest + 2)
  direct = {s.scene_name: s for s in direct}   # in table order, the cache's by name
  assert sorted(direct) == sorted(s.scene_name for s in cached)
  for seq in cached:
    other = direct[seq.scene_name]
    assert sorted(seq.lost) == ['boxes', 'radar_points']
    for k, v in seq.lost.items():
      assert v.shape == (longest + 2,) and v.dtype == np.int64, k
      want = [_lost(found[seq.scene_name, i], limits)[k] for i in range(seq.num_frames)]
      np.testing.assert_array_equal(v, want + [0] * (longest + 2 - seq.num_frames), err_msg=k)
      np.testing.assert_array_equal(other.lost[k], v, err_msg=k)   # the dataroot's, the same
  assert sum(s.lost['boxes'].sum() for s in cached) > 0


def test_train_batches_count_what_was_cut(tiny, small_cfg_factory):
  c, out, _ = tiny
  seqs = pipeline.load_sequences(out, 'v1.0-mini', 'all', (CAM,), c)
  lost = {pipeline.COUNT_PREFIX + k: v for k, v in seqs[0].lost.items()}
  # In order (train=False): the first batch is frames 0 and 1 of the first sequence.
  it = pipeline.make_train_iterator(c, out, split='all', shard_index=0, shard_count=1,
                                    train=False, num_epochs=1)
  assert it.counts() == {'lost_radar_points': 0, 'lost_boxes': 0}   # before the first batch
  next(it)
  assert it.counts() == {k: int(v[:2].sum()) for k, v in lost.items()}
  assert it.counts()['lost_boxes'] > 0
  # Clips of 3 frames from frames 0 and 1: frames 0-2 and 1-3.
  it = pipeline.make_train_iterator(c, out, split='all', shard_index=0, shard_count=1,
                                    train=False, num_epochs=1, clip_frames=3)
  next(it)
  assert it.counts() == {k: int(v[:3].sum() + v[1:4].sum()) for k, v in lost.items()}
  # The default sizes of the small config hold every point and box of the synthetic world.
  small = small_cfg_factory()
  it = pipeline.make_train_iterator(small, small.cache_dir, split='all', shard_index=0,
                                    shard_count=1)
  next(it)
  assert it.counts() == {'lost_radar_points': 0, 'lost_boxes': 0}


# ----------------------------------------------------------------------------- workers and shards
def _bytes(root: pathlib.Path) -> dict:
  """Every cache file's bytes (temporary files of a killed run left out)."""
  return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob('*')
          if p.is_file() and '.tmp' not in p.name}


def test_shards_in_any_order_make_the_one_run_cache_byte_for_byte(tmp_path, synth_root,
                                                                    synth_nusc, cfg):
  one = tmp_path / 'one'
  stats = convert.convert(str(synth_root), 'v1.0-mini', one, (CAM,), cfg.data, progress=False,
                          nusc=synth_nusc)
  assert stats['sequences'] == 4 and stats['workers'] == 1
  import jax  # pylint: disable=g-import-not-at-top
  jax.devices()   # JAX runs here: the workers run in a fresh process, which forks them
  shared = tmp_path / 'shared'
  last = convert.convert(str(synth_root), 'v1.0-mini', shared, (CAM,), cfg.data, progress=False,
                         workers=2, shard=(1, 2))
  assert (last['sequences'], last['workers'], last['shard']) == (2, 2, '1/2')
  assert last['samples_written'] == 11
  first = convert.convert(str(synth_root), 'v1.0-mini', shared, (CAM,), cfg.data,
                          progress=False, nusc=synth_nusc, shard=(0, 2))   # finishes second
  assert first['samples_written'] == stats['samples_written'] - 11
  assert _bytes(shared) == _bytes(one)
  assert len(convert.read_index(shared)) == 4
  # A finished cache is a directory scan: no sample is read or loaded again.
  again = convert.convert(str(synth_root), 'v1.0-mini', shared, (CAM,), cfg.data,
                          progress=False, nusc=synth_nusc)
  assert again['samples_skipped'] == stats['samples_written'] and again['samples_written'] == 0


def test_a_killed_parallel_conversion_resumes(tmp_path, real6_root, real6_nusc, cfg):
  """SIGKILL of `cftrack convert --workers 2` and its workers mid-way; the rerun finishes the
  cache that one uninterrupted run writes."""
  import signal  # pylint: disable=g-import-not-at-top
  import subprocess  # pylint: disable=g-import-not-at-top
  import sys  # pylint: disable=g-import-not-at-top
  import time  # pylint: disable=g-import-not-at-top
  cams = ('CAM_FRONT', 'CAM_BACK')
  killed = tmp_path / 'killed'
  argv = [sys.executable, '-m', 'cftrack_jax.cli', 'convert', '--dataroot', str(real6_root),
          '--out', str(killed), '--cameras', ','.join(cams), '--workers', '2']
  proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                          start_new_session=True)
  deadline = time.time() + 120
  while len(list(killed.glob('*/*/*.npz'))) < 8 and proc.poll() is None:
    assert time.time() < deadline
    time.sleep(0.02)
  os.killpg(proc.pid, signal.SIGKILL)
  proc.wait()
  written = len(list(killed.glob('*/*/*.npz')))
  assert 8 <= written < 82 and len(list(killed.glob(f'*/*/{convert.INDEX}'))) < 2
  stats = convert.convert(str(real6_root), 'v1.0-mini', killed, cams, cfg.data, progress=False,
                          nusc=real6_nusc, workers=2)
  assert stats['samples_skipped'] == written and stats['samples_written'] == 82 - written
  one = tmp_path / 'one'
  convert.convert(str(real6_root), 'v1.0-mini', one, cams, cfg.data, progress=False,
                  nusc=real6_nusc)
  assert _bytes(killed) == _bytes(one)


def test_shard_flag_names_a_bad_value(capsys):
  from cftrack_jax import cli  # pylint: disable=g-import-not-at-top
  for bad in ('3/2', '1', 'a/b'):
    with pytest.raises(SystemExit) as e:
      cli.main(['convert', '--dataroot', 'x', '--out', 'y', '--shard', bad])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert '--shard: expected I/N' in err and repr(bad) in err
