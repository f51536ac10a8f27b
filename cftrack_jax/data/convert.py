"""Streaming, resumable conversion of nuScenes into the compact per-sample cache.

Layout (one small file per (sample, camera), never one giant JSON):

  CACHE/meta.json                                the reader options the cache follows
  CACHE/<scene>/<camera>/<frame:03d>_<token>.npz  one SampleRecord + the original image bytes
  CACHE/<scene>/<camera>/index.json              the sequence, written after all its samples

Each .npz is written to a temporary name and `os.replace`d into place, so a killed run loses only
the samples in flight, and a second run skips every finished file (a sequence whose index is
written costs a directory scan, its files are not read). The index of a sequence is the
pipeline's proof that the sequence is complete. meta.json records CACHE_FORMAT, the layout of the
files: a cache of another format is refused by the readers and converted afresh by `convert`.
The files are deterministic (the .npz members carry a fixed zip timestamp): the same dataset and
settings give the same bytes, whichever run, worker or host wrote them.

Parallel conversion. `workers` processes convert whole sequences, forked from the process that
read the devkit tables, so the tables are read once and shared (copy-on-write), not once per
worker. In a process where JAX already runs (`train` and `track` convert on demand) a fork would
copy JAX's threads, so the conversion moves into one fresh process that reads the tables and
forks the workers. `shard=(I, N)` converts every N-th scene from the I-th (in table order): N
hosts writing into one shared folder, in any order, make the cache that one run makes, byte for
byte. Each sequence has one writer (its scene's shard), and meta.json's content is the same
from every shard (written atomically; temporary names carry the host and process id).

Format history:
  1  the first layout. Each sample's `meta` member holds the reader's `stats`, among them what
     the fixed sizes cut from the sample: `truncated_radar` (radar points beyond
     cfg.data.max_pc, the farthest) and `truncated_boxes` (ground-truth boxes beyond
     cfg.data.max_objs, after the occlusion filter); pipeline.lost_counts reads them.
  2  adds the boxes' `num_pts` (lidar + radar points of each annotation).

  cftrack convert --dataroot D --version v1.0-mini --out CACHE --cameras CAM_FRONT \
      --config synthetic_small [--workers N] [--shard I/N]
"""

from __future__ import annotations

import collections
from concurrent import futures
import dataclasses
import json
import multiprocessing
import os
import pathlib
import socket
import sys
import time
from typing import Sequence
import zipfile

import numpy as np

from cftrack_jax.core import config_util
from cftrack_jax.core import types
from cftrack_jax.core.errors import DataError
from cftrack_jax.data import nuscenes_reader

CACHE_FORMAT = 2   # bump when the files' content changes: older caches are rebuilt
META = 'meta.json'
INDEX = 'index.json'
STALE_TMP_S = 600   # temporary files older than this are left-overs of a killed run
DEFAULT_CONFIG = 'synthetic_small'   # an installed config (cftrack_jax/configs/)


def load_config(path: str | os.PathLike | None = None):
  """`get_config()` of a config (an installed config's name or a .py file), or of DEFAULT_CONFIG
  when path is None.

  Raises config_util.ConfigError naming a file that does not exist or defines no get_config().
  """
  return config_util.load_config(DEFAULT_CONFIG if path is None else path)


# ----------------------------------------------------------------------------- images
def read_image_bytes(path: str, size: tuple[int, int]) -> np.ndarray:
  """The encoded image file as uint8 [B], after checking that it is whole and of `size` (W, H)."""
  import cv2  # pylint: disable=g-import-not-at-top
  if not os.path.isfile(path):
    raise DataError(path, 'file', 'missing camera image')
  data = np.fromfile(path, np.uint8)
  if data[:2].tobytes() == b'\xff\xd8':
    if b'\xff\xd9' not in data[-64:].tobytes():
      raise DataError(path, 'data', f'truncated JPEG ({data.size} bytes, no end-of-image marker)')
  elif data[:8].tobytes() != b'\x89PNG\r\n\x1a\n':
    raise DataError(path, 'data', 'not a JPEG or PNG image')
  small = cv2.imdecode(data, cv2.IMREAD_REDUCED_COLOR_8)
  if small is None:
    raise DataError(path, 'data', 'undecodable image')
  expect = (-(-size[1] // 8), -(-size[0] // 8))
  if small.shape[:2] != expect:
    raise DataError(path, 'size', f'image is about {small.shape[1] * 8}x{small.shape[0] * 8}, '
                    f'sample_data says {size[0]}x{size[1]}')
  return data


_REDUCED = {1: 'IMREAD_COLOR', 2: 'IMREAD_REDUCED_COLOR_2', 4: 'IMREAD_REDUCED_COLOR_4',
            8: 'IMREAD_REDUCED_COLOR_8'}


def decode_image(data: np.ndarray, name: str = '<cache>', reduce: int = 1) -> np.ndarray:
  """Encoded bytes [B] -> BGR uint8 [ceil(H/reduce), ceil(W/reduce), 3].

  reduce in {1, 2, 4, 8} decodes at a fraction of the size (libjpeg's DCT scaling: cheaper, and
  an area-like prefilter); pixel i of the reduced image covers full-res [reduce*i, reduce*(i+1)).
  """
  import cv2  # pylint: disable=g-import-not-at-top
  img = cv2.imdecode(data, getattr(cv2, _REDUCED[reduce]))
  if img is None:
    raise DataError(name, 'image', 'undecodable image bytes')
  return img


# ----------------------------------------------------------------------------- records on disk
# One record per box slot: the types.Boxes fields as a structured dtype.
BOXES_DTYPE = np.dtype([(name, dtype, shape) for name, (shape, dtype, _)
                        in nuscenes_reader.BOX_LAYOUT.items()])


def record_arrays(rec: nuscenes_reader.SampleRecord, image: np.ndarray) -> dict:
  """The members of a cache file: arrays, the boxes as one structured array, meta as JSON."""
  boxes = np.zeros(len(rec.boxes.mask), BOXES_DTYPE)
  for name in nuscenes_reader.BOX_LAYOUT:
    boxes[name] = getattr(rec.boxes, name)
  meta = dict(image_size=list(rec.image_size), timestamp=rec.timestamp,
              sample_token=rec.sample_token, scene_name=rec.scene_name, camera=rec.camera,
              frame_index=rec.frame_index, stats=rec.stats)
  return dict(image=image, calib=rec.calib, cam_to_ego=rec.cam_to_ego,
              ego_to_global=rec.ego_to_global, radar=rec.radar, radar_mask=rec.radar_mask,
              boxes=boxes, meta=np.array(json.dumps(meta)))


def from_arrays(arrays: dict) -> dict:
  """record_arrays' members -> the record dict the pipeline uses.

  Keys: image [B] uint8 (encoded), calib, cam_to_ego, ego_to_global, radar, radar_mask,
  boxes (types.Boxes, NumPy), and image_size, timestamp, sample_token, scene_name, camera,
  frame_index, stats (the reader's counts, SampleRecord.stats: e.g. truncated_radar and
  truncated_boxes, what max_pc and max_objs could not hold).
  """
  out = {k: v for k, v in arrays.items() if k not in ('boxes', 'meta')}
  boxes = arrays['boxes']
  out['boxes'] = types.Boxes(**{name: np.array(boxes[name]) for name in boxes.dtype.names})
  out.update(json.loads(str(arrays['meta'])))
  return out


_ZIP_TIME = (1980, 1, 1, 0, 0, 0)   # the members' timestamp: the same bytes from every run


def write_npz(f, arrays: dict) -> None:
  """np.savez's layout (uncompressed zip of NAME.npy members), with a fixed member timestamp."""
  with zipfile.ZipFile(f, 'w', zipfile.ZIP_STORED, allowZip64=True) as zf:
    for name, value in arrays.items():
      with zf.open(zipfile.ZipInfo(f'{name}.npy', _ZIP_TIME), 'w', force_zip64=True) as member:
        np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


def _tmp_name(path: pathlib.Path) -> pathlib.Path:
  """A temporary name beside `path`, unique across the hosts writing into one shared folder."""
  return path.with_name(f'{path.name}.tmp{socket.gethostname()}-{os.getpid()}')


def save_atomic(path: pathlib.Path, arrays: dict) -> None:
  tmp = _tmp_name(path)
  with open(tmp, 'wb') as f:
    write_npz(f, arrays)
  os.replace(tmp, path)


def write_json_atomic(path: pathlib.Path, obj) -> None:
  tmp = _tmp_name(path)
  tmp.write_text(json.dumps(obj, indent=1))
  os.replace(tmp, path)


def load_record(path) -> dict:
  """A cache file -> the record dict (see from_arrays)."""
  try:
    with np.load(path) as z:
      arrays = {k: z[k] for k in z.files}
  except (OSError, ValueError, EOFError, KeyError) as e:
    raise DataError(str(path), 'file', f'unreadable cache file ({e})') from None
  return from_arrays(arrays)


def sample_file(seq: nuscenes_reader.SequenceInfo, frame: int) -> str:
  return f'{frame:03d}_{seq.sample_tokens[frame]}.npz'


def read_index(cache: str | os.PathLike) -> list[dict]:
  """Every complete sequence of a cache: dicts scene_name, camera, frames [{file, ...}], dir."""
  cache = pathlib.Path(cache)
  if not (cache / META).exists():
    raise DataError(str(cache), META, 'not a cftrack cache (run `cftrack convert` first)')
  found = json.loads((cache / META).read_text()).get('format')
  if found != CACHE_FORMAT:
    raise DataError(str(cache / META), 'format', f'cache format {found}, this cftrack reads '
                    f'{CACHE_FORMAT}: run `cftrack convert` again (it rebuilds the cache)')
  out = []
  for index in sorted(cache.glob(f'*/*/{INDEX}')):
    seq = json.loads(index.read_text())
    seq['dir'] = str(index.parent)
    out.append(seq)
  return out


# ----------------------------------------------------------------------------- conversion
def _remove_cache_files(out: pathlib.Path, before: float) -> int:
  """Deletes a cache's own files (meta, indexes, samples; nothing else) last written before the
  time `before` (not what another shard has just written in the new format); returns the count."""
  files = [out / META] + list(out.glob(f'*/*/{INDEX}')) + list(out.glob('*/*/[0-9]*_*.npz'))
  removed = 0
  for f in files:
    try:
      if f.stat().st_mtime < before:
        f.unlink()
        removed += 1
    except FileNotFoundError:   # another shard removed it first
      pass
  return removed


def _check_meta(out: pathlib.Path, dataroot, version: str,
                opts: nuscenes_reader.ReaderOptions) -> int:
  """Writes meta.json, or checks the existing one: a cache holds one dataset (resolved dataroot
  and version) read with one set of reader options, and is never added to with another. The
  files of a cache of another format are deleted (nothing in them can be reused); returns their
  number. A meta.json of before the dataroot was recorded gets it added."""
  meta = dict(format=CACHE_FORMAT, dataroot=str(pathlib.Path(dataroot).resolve()),
              version=version, reader=dataclasses.asdict(opts))
  path = out / META
  removed = 0
  if path.exists() and json.loads(path.read_text()).get('format') != CACHE_FORMAT:
    removed = _remove_cache_files(out, before=time.time())
  if path.exists():
    old = json.loads(path.read_text())
    recorded = 'dataroot' in old
    old.setdefault('dataroot', meta['dataroot'])
    for key in ('dataroot', 'version', 'reader'):
      if old.get(key) != meta[key]:
        raise DataError(str(path), key, f'cache written with {old.get(key)}, asked for '
                        f'{meta[key]}: convert into another folder (or leave cache_dir empty: '
                        'the default location is keyed by the dataset and reader settings)')
    if not recorded:
      write_json_atomic(path, old)
  else:
    write_json_atomic(path, meta)
  return removed


def shard_sequences(seqs: Sequence[nuscenes_reader.SequenceInfo], shard: tuple[int, int]
                    ) -> list[nuscenes_reader.SequenceInfo]:
  """The sequences of every shard[1]-th scene from the shard[0]-th, scenes in table order."""
  i, n = shard
  if not 0 <= i < n:
    raise ValueError(f'shard: expected (I, N) with 0 <= I < N, got {shard}')
  scenes = list(dict.fromkeys(s.scene_name for s in seqs))
  mine = set(scenes[i::n])
  return [s for s in seqs if s.scene_name in mine]


def sequence_files(seq: nuscenes_reader.SequenceInfo) -> list[str]:
  """The cache file names of a sequence's samples, in time order."""
  return [sample_file(seq, i) for i in range(len(seq.sample_tokens))]


# convert()'s stats that are not summed counts.
_NOT_COUNTS = ('sequences', 'old_format_files_removed', 'workers', 'shard', 'seconds',
               'samples_per_s')


def _complete(folder: pathlib.Path, names: Sequence[str]) -> bool:
  """Whether the sequence's index lists exactly `names` and each of them is on disk."""
  index = folder / INDEX
  if not index.exists():
    return False
  try:
    listed = [f['file'] for f in json.loads(index.read_text())['frames']]
  except (ValueError, KeyError, TypeError):
    return False
  return listed == list(names) and all((folder / n).exists() for n in names)


def convert_sequence(reader: nuscenes_reader.Reader, out: pathlib.Path,
                     seq: nuscenes_reader.SequenceInfo) -> dict:
  """Writes the missing samples of one sequence, then its index; returns its counts
  (samples_written, samples_skipped and the reader's counts of the samples written)."""
  folder = out / seq.scene_name / seq.camera
  folder.mkdir(parents=True, exist_ok=True)
  names = sequence_files(seq)
  stats = collections.Counter()
  if _complete(folder, names):
    stats['samples_skipped'] = len(names)
    return dict(stats)
  for stale in folder.glob('*.tmp*'):   # a killed run's sample in flight, not a live one's
    if time.time() - stale.stat().st_mtime > STALE_TMP_S:
      stale.unlink(missing_ok=True)
  frames = []
  for i, (token, name) in enumerate(zip(seq.sample_tokens, names)):
    path = folder / name
    if path.exists():
      stats['samples_skipped'] += 1
      timestamp = reader.timestamp(token, seq.camera)
    else:
      rec = reader.read(token, seq.camera, seq.scene_name, i)
      image = read_image_bytes(rec.image_path, rec.image_size)
      save_atomic(path, record_arrays(rec, image))
      stats['samples_written'] += 1
      stats.update(rec.stats)
      timestamp = rec.timestamp
    frames.append(dict(file=name, sample_token=token, timestamp=timestamp))
  write_json_atomic(folder / INDEX, dict(scene_name=seq.scene_name, camera=seq.camera,
                                         frames=frames))
  return dict(stats)


_FORKED = None   # (reader, out) of the parent, inherited by the forked workers


def _forked_sequence(seq):
  return len(seq.sample_tokens), convert_sequence(*_FORKED, seq)


def _jax_running() -> bool:
  """Whether this process has started JAX's backends (and its threads)."""
  bridge = sys.modules.get('jax._src.xla_bridge')
  return bridge is not None and bridge.backends_are_initialized()


def _converted(reader, out, seqs, workers: int):
  """(samples, counts) of each sequence as it finishes, in `workers` forked processes."""
  global _FORKED
  if workers <= 1:
    for seq in seqs:
      yield len(seq.sample_tokens), convert_sequence(reader, out, seq)
    return
  _FORKED = (reader, out)
  ctx = multiprocessing.get_context('fork')
  try:
    # On an error (or Ctrl-C) the sequences not started are cancelled and the running ones
    # end: what the workers finished is on disk, a killed one's sample in flight is a
    # temporary file that a rerun ignores. A worker that dies raises BrokenProcessPool.
    with futures.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
      jobs = [pool.submit(_forked_sequence, seq) for seq in seqs]
      try:
        for job in futures.as_completed(jobs):
          yield job.result()
      except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
  finally:
    _FORKED = None


def _in_fresh_process(*args, **kwargs) -> dict:
  """convert(*args, **kwargs) in a new process (spawned: none of this process's threads)."""
  ctx = multiprocessing.get_context('spawn')
  with futures.ProcessPoolExecutor(1, mp_context=ctx) as pool:
    return pool.submit(convert, *args, **kwargs).result()


def convert(dataroot: str, version: str, out: str | os.PathLike, cameras: Sequence[str],
            data_cfg, scene_names: Sequence[str] | None = None, progress: bool = True,
            nusc=None, workers: int = 1, shard: tuple[int, int] = (0, 1)) -> dict:
  """Converts (or finishes converting) a dataset into the cache at `out`.

  Args:
    dataroot, version: the nuScenes dataset; out: the cache folder; cameras: channels;
    data_cfg: cfg.data (radar_sweeps, max_pc_dist, max_pc, pc_z_offset, max_objs);
    scene_names: restrict to these scenes; nusc: an already loaded NuScenes (optional);
    workers: processes converting sequences in parallel (0: one per CPU core);
    shard: (I, N): convert only every N-th scene from the I-th (one host of N).
  Returns:
    stats: samples_written, samples_skipped, sequences, old_format_files_removed (a cache of
    another CACHE_FORMAT is rebuilt), workers, shard, seconds, samples_per_s and the summed
    reader counts (nan_radar, truncated_radar, occluded, truncated_boxes, missing_radars).
  """
  from tqdm import tqdm  # pylint: disable=g-import-not-at-top
  workers = workers or os.cpu_count() or 1
  if nusc is None:
    nusc = nuscenes_reader.load_nuscenes(version, dataroot)
  t0 = time.perf_counter()   # the devkit's table loading is not counted
  opts = nuscenes_reader.ReaderOptions.from_config(data_cfg)
  reader = nuscenes_reader.Reader(nusc, opts)
  out = pathlib.Path(out)
  out.mkdir(parents=True, exist_ok=True)
  removed = _check_meta(out, dataroot, version, opts)
  seqs = shard_sequences(reader.sequences(cameras, scene_names), shard)
  done = {(s.scene_name, s.camera) for s in seqs
          if _complete(out / s.scene_name / s.camera, sequence_files(s))}
  todo = [s for s in seqs if (s.scene_name, s.camera) not in done]
  workers = max(1, min(workers, len(todo)))
  stats = collections.Counter()
  seconds = None
  if workers > 1 and _jax_running():
    # Forking this process would copy JAX's threads: the scenes with work left are converted
    # in a fresh process (which reads the tables again and forks the workers); a finished cache
    # never gets there.
    scenes = sorted({s.scene_name for s in todo})
    child = _in_fresh_process(dataroot, version, str(out), tuple(cameras), data_cfg,
                              scene_names=scenes, progress=progress, workers=workers)
    stats.update({k: v for k, v in child.items() if k not in _NOT_COUNTS})
    seconds = child['seconds']   # its conversion alone, as in-process
    done = {k for k in done if k[0] not in scenes}   # the child counted those
    todo = []
  stats['samples_skipped'] += sum(len(s.sample_tokens) for s in seqs
                                  if (s.scene_name, s.camera) in done)
  # Closed (also on an error) before anything else is printed.
  with tqdm(total=sum(len(s.sample_tokens) for s in todo), unit='sample',
            disable=not progress or not todo, desc='convert') as bar:
    for samples, counts in _converted(reader, out, todo, workers):
      stats.update(counts)
      bar.update(samples)
  stats = {'samples_written': 0, 'samples_skipped': 0, **stats, 'sequences': len(seqs),
           'old_format_files_removed': removed, 'workers': workers,
           'shard': f'{shard[0]}/{shard[1]}'}
  stats['seconds'] = time.perf_counter() - t0 if seconds is None else seconds
  stats['samples_per_s'] = stats['samples_written'] / max(stats['seconds'], 1e-9)
  return stats


def run(args) -> int:
  """`cftrack convert`: args.dataroot, args.version, args.out, args.cameras, args.config (None:
  DEFAULT_CONFIG). A DataError or ConfigError goes up to cli.main, which prints it."""
  cfg = load_config(args.config)
  workers = getattr(args, 'workers', None)
  stats = convert(args.dataroot, args.version, args.out, tuple(args.cameras), cfg.data,
                  workers=cfg.data.convert_workers if workers is None else workers,
                  shard=getattr(args, 'shard', None) or (0, 1))
  print(json.dumps(stats, indent=1))
  return 0
