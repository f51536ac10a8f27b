"""The grain input pipeline: cached samples -> fixed-shape `types.Batch` / per-sequence Frames.

Training (`make_train_iterator`): a grain DataLoader over every (sequence, frame) of the split,
shuffled with the run's seed, sharded per host (ShardOptions(process_index, process_count)), with
`cfg.data.num_workers` worker processes (0 = in-process) and grain's drop_remainder batching. Each
example is a pure function of (seed, global index) (grain's per-record rng); with workers, grain
batches each worker's slice of the index stream, so batches are reproducible for a given
(seed, num_workers), also after a resume (get_state / set_state are grain's own, and grain refuses
a state saved with another worker count).

Per example (docs/reference.md: CenterTrack §1.6, CenterFusion §1.3-1.4, §2.2-2.3):
* the previous frame is drawn uniformly from |df| < max_frame_dist of the same (scene, camera)
  sequence (it may be the frame itself or a future one); test mode takes exactly df = -1;
* flip, shift/scale (or random crop) and colour are drawn; the previous image shares the flip and
  gets its own disturbed affine (pre_shift, pre_scale) unless same_aug_pre (and df != 0);
* images are warped with trans_input; boxes stay in full-res pixels (flipped); radar is flipped,
  masked to the output map and turned into pc_dep with trans_output.

`pre_boxes` feed pre_hm and the tracking targets, which CenterTrack renders through the PREVIOUS
image's affine. To keep one affine per Batch, the 2D fields (bbox, center) of pre_boxes are
re-expressed in the current frame's full-res coordinates: pre_box' = inv(T_in) . T_in_pre (pre_box),
so that trans_input maps them exactly onto pre_image (and trans_output onto the pre output map,
both maps having the same centre and scale). Without a pre-image disturbance this is the identity.

Evaluation (`load_sequences`): whole (scene, camera) sequences, test-time affine (c = image centre,
s = max(W, H)), pre_image = the previous frame (the frame itself first), stacked and padded to T.

What the fixed sizes cut (`LOST`): the reader keeps at most cfg.data.max_pc radar points (the
nearest) and cfg.data.max_objs ground-truth boxes per frame, and every cache file records how
many it dropped (convert's format history). Those per-frame counts travel with the data, never
into jit: `SequenceData.lost` [T] per sequence, and `TrainIterator.counts()` per training batch,
which the trainer sums into metrics.jsonl and warns about (cftrack_jax/training/cftrack_task.py).
The target builder (data/targets.py) has no limit of its own: each of the O = max_objs boxes of a
frame has its own target slot; a box that an augmentation moves off the output map is masked there,
by design, not for want of room.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import types as pytypes
from typing import Sequence

import grain
import numpy as np

from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.core.errors import DataError
from cftrack_jax.data import augment
from cftrack_jax.data import convert
from cftrack_jax.data import nuscenes_reader
from cftrack_jax.data import radar as radar_lib


# ----------------------------------------------------------------------------- sequences on disk
def split_scenes(split: str | None, dataroot=None, version: str | None = None
                 ) -> set[str] | None:
  """Scene names of a devkit split (create_splits_scenes) or of a custom split of
  DATAROOT/VERSION/splits.json (the devkit's custom splits, which `cftrack eval` scores too);
  None / 'all' = every scene."""
  if split in (None, '', 'all'):
    return None
  # pylint: disable-next=g-import-not-at-top
  from nuscenes.utils import splits as nusc_splits
  splits = nusc_splits.create_splits_scenes()
  if split in splits:
    return set(splits[split])
  if dataroot is not None and (pathlib.Path(dataroot) / version / 'splits.json').is_file():
    where = pytypes.SimpleNamespace(dataroot=str(dataroot), version=version)
    try:
      return set(nusc_splits.get_scenes_of_custom_split(split, where))
    except ValueError:
      pass
  raise ValueError(f'unknown split {split!r}; expected one of {sorted(splits)}, "all" or a '
                   'custom split of DATAROOT/VERSION/splits.json')


def cached_sequences(cache_dir, split: str | None, cameras: Sequence[str], data_cfg
                     ) -> list[dict]:
  """The cache's complete sequences of a split and cameras (dicts as convert.read_index)."""
  seqs = convert.read_index(cache_dir)
  meta = json.loads((pathlib.Path(cache_dir) / convert.META).read_text())
  for key in ('max_pc', 'max_objs'):
    if meta['reader'][key] != data_cfg[key]:
      raise DataError(str(pathlib.Path(cache_dir) / convert.META), f'reader.{key}',
                      f'cache has {meta["reader"][key]}, config asks for {data_cfg[key]}')
  scenes = split_scenes(split, meta.get('dataroot'), meta.get('version'))
  return [s for s in seqs if s['camera'] in cameras
          and (scenes is None or s['scene_name'] in scenes)]


# ----------------------------------------------------------------------------- lost objects
# What the fixed sizes could not hold, per frame: key -> (the reader's count recorded in every
# cache file, nuscenes_reader.SampleRecord.stats; the cfg.data key of the size).
LOST = {'radar_points': ('truncated_radar', 'max_pc'), 'boxes': ('truncated_boxes', 'max_objs')}
# The train iterator's counts are named COUNT_PREFIX + a LOST key ('lost_boxes', ...).
COUNT_PREFIX = 'lost_'


def lost_counts(rec: dict) -> dict[str, np.int64]:
  """{LOST key: [] int64} of one record (convert.load_record): the radar points beyond
  cfg.data.max_pc and the ground-truth boxes beyond cfg.data.max_objs that the reader dropped."""
  stats = rec.get('stats') or {}
  missing = [stat for stat, _ in LOST.values() if stat not in stats]
  if missing:
    raise DataError(str(rec.get('sample_token', '<record>')), 'stats',
                    f'the record has no {missing} count (its stats: {sorted(stats)})')
  return {k: np.int64(stats[stat]) for k, (stat, _) in LOST.items()}


# ----------------------------------------------------------------------------- one example
@dataclasses.dataclass(frozen=True)
class Geometry:
  """The sizes an example is built for (from cfg.data)."""
  input_size: tuple[int, int]    # (W, H)
  down_ratio: int
  pillar_dims: tuple[float, float, float]

  @property
  def output_size(self) -> tuple[int, int]:
    return (self.input_size[0] // self.down_ratio, self.input_size[1] // self.down_ratio)

  @classmethod
  def from_config(cls, d) -> 'Geometry':
    return cls((d.input_w, d.input_h), d.down_ratio, tuple(d.pillar_dims))


def _affines(c, s, geo: Geometry) -> tuple[np.ndarray, np.ndarray]:
  return (geometry.get_affine_transform(c, s, geo.input_size),
          geometry.get_affine_transform(c, s, geo.output_size))


def _as3x3(mat: np.ndarray) -> np.ndarray:
  return np.concatenate([mat.astype(np.float64), [[0, 0, 1]]], 0)


def build_example(cur: dict, pre: dict, t0: int, geo: Geometry, rng: np.random.Generator | None,
                  aug=None) -> dict:
  """One Batch as a nested dict of NumPy arrays (types.Batch field names), plus 'lost'.

  Args:
    cur, pre: records from convert.load_record (this frame and the previous one).
    t0: the first timestamp of the (scene, camera) sequence (microseconds); geo: sizes.
    rng: the example's generator, None = test time (no augmentation); aug: cfg.data.aug.
  Returns:
    frame, boxes, pre_boxes, aug_scale, pre_dt (to_batch's input), and lost: lost_counts(cur),
    host-side counts that are no Batch field (to_batch leaves them out).
  """
  w, h = (int(v) for v in cur['image_size'])
  boxes, pre_boxes, radar = cur['boxes'], pre['boxes'], cur['radar']
  if rng is None:
    c, s, aug_s, flip = np.array([w / 2, h / 2], np.float32), float(max(w, h)), 1.0, False
    c_pre, s_pre = c, s
  else:
    flip = bool(rng.random() < aug.flip)
    c, s, aug_s = augment.draw_affine(rng, aug, w, h)
    if aug.same_aug_pre and pre is not cur:   # CenterTrack disturbs a df = 0 pair regardless
      c_pre, s_pre = c, s
    else:
      c_pre, aug_s_pre = augment.shift_scale(rng, c, s, aug.pre_shift, aug.pre_scale)
      s_pre = s * aug_s_pre
  if flip:
    boxes, pre_boxes = augment.flip_boxes(boxes, w), augment.flip_boxes(pre_boxes, w)
    radar = augment.flip_radar(radar, w)
  trans_input, trans_output = _affines(c, s, geo)
  trans_input_pre, _ = _affines(c_pre, s_pre, geo)
  pre_to_cur = (np.linalg.inv(_as3x3(trans_input)) @ _as3x3(trans_input_pre))[:2]
  pre_boxes = augment.transform_boxes_2d(pre_boxes, pre_to_cur)
  image = augment.warp_encoded(_decoder(cur), trans_input, geo.input_size, flip, w)
  pre_image = image if pre is cur and rng is None else augment.warp_encoded(
      _decoder(pre), trans_input_pre, geo.input_size, flip, w)
  if rng is not None and aug.color:
    image, pre_image = augment.color_aug(rng, image), augment.color_aug(rng, pre_image)
  calib = cur['calib'].astype(np.float32)
  _, radar_mask = radar_lib.output_points(radar, cur['radar_mask'], trans_output, geo.output_size)
  pc_dep = radar_lib.pc_dep_map(radar, radar_mask, calib, trans_output, geo.output_size,
                                geo.pillar_dims)
  frame = dict(
      image=image, pre_image=pre_image, calib=calib, trans_input=trans_input,
      trans_output=trans_output, radar=radar.astype(np.float32), radar_mask=radar_mask,
      pc_dep=pc_dep, cam_to_ego=cur['cam_to_ego'].astype(np.float32),
      ego_to_global=cur['ego_to_global'].astype(np.float32),
      timestamp=np.float32((int(cur['timestamp']) - t0) * 1e-6), valid=np.bool_(True))
  return dict(frame=frame, boxes=_boxes_dict(boxes), pre_boxes=_boxes_dict(pre_boxes),
              aug_scale=np.float32(aug_s),
              pre_dt=np.float32((int(cur['timestamp']) - int(pre['timestamp'])) * 1e-6),
              lost=lost_counts(cur))


def _decoder(rec: dict):
  return lambda r: convert.decode_image(rec['image'], str(rec['sample_token']), r)


def _boxes_dict(boxes: types.Boxes) -> dict:
  return {f.name: np.asarray(getattr(boxes, f.name)) for f in dataclasses.fields(types.Boxes)}


def to_batch(tree: dict) -> types.Batch:
  """Nested dict (as build_example, any leading dims) -> types.Batch of NumPy arrays ('lost'
  and any other key that is no Batch field are left out)."""
  return types.Batch(frame=types.Frame(**tree['frame']), boxes=types.Boxes(**tree['boxes']),
                     pre_boxes=types.Boxes(**tree['pre_boxes']), aug_scale=tree['aug_scale'],
                     pre_dt=tree.get('pre_dt'))


# ----------------------------------------------------------------------------- training
class _FrameSource:
  """grain data source: record key -> (sequence, frame) index pair (cheap, picklable)."""

  def __init__(self, entries: np.ndarray, names: Sequence[str]):
    self._entries = entries
    digest = hashlib.sha1(entries.tobytes() + '|'.join(names).encode()).hexdigest()[:16]
    self._repr = f'_FrameSource(records={len(entries)}, sha1={digest})'

  def __repr__(self) -> str:   # grain checks it when restoring an iterator state
    return self._repr

  def __len__(self) -> int:
    return len(self._entries)

  def __getitem__(self, key: int) -> np.ndarray:
    return self._entries[key]


class _MakeExample(grain.transforms.RandomMap):
  """(sequence, frame) -> the example dict, with grain's per-record generator.

  grain's IndexSampler seeds that generator with Philox(key = seed + global index), the global
  index counting across epochs, so every example is a pure function of (seed, epoch, position).
  """

  def __init__(self, seqs: list[dict], geo: Geometry, aug, max_frame_dist: int,
               train: bool = True):
    self._files = [[str(pathlib.Path(s['dir']) / f['file']) for f in s['frames']] for s in seqs]
    self._t0 = [s['frames'][0]['timestamp'] for s in seqs]
    self._geo, self._aug, self._dist, self._train = geo, aug, max_frame_dist, train

  def random_map(self, element: np.ndarray, rng: np.random.Generator) -> dict:
    seq, f = int(element[0]), int(element[1])
    files = self._files[seq]
    if self._train:
      lo, hi = max(0, f - self._dist + 1), min(len(files), f + self._dist)
      f_pre = int(rng.integers(lo, hi))
    else:
      f_pre = max(f - 1, 0)
    cur = convert.load_record(files[f])
    pre = cur if f_pre == f else convert.load_record(files[f_pre])
    return build_example(cur, pre, self._t0[seq], self._geo, rng if self._train else None,
                         self._aug)


class _MakeClip(_MakeExample):
  """(sequence, first frame) -> `clip_frames` consecutive examples stacked [T,...]: frame t's
  previous frame is frame t - 1 (the first frame's, the frame before the clip, or itself at
  the start of a sequence). One augmentation for the whole clip (every frame's generator is
  seeded alike), so that positions stay comparable from frame to frame, as the tracker sees
  them (cftrack_jax/tracking/soft.py)."""

  def __init__(self, seqs: list[dict], geo: Geometry, aug, clip_frames: int, train: bool = True):
    super().__init__(seqs, geo, aug, max_frame_dist=1, train=train)
    self._len = clip_frames

  def random_map(self, element: np.ndarray, rng: np.random.Generator) -> dict:
    seq, f0 = int(element[0]), int(element[1])
    files = self._files[seq]
    seed = int(rng.integers(2 ** 62))
    records = [convert.load_record(files[f]) for f in range(max(f0 - 1, 0), f0 + self._len)]
    if f0 == 0:
      records = records[:1] + records
    examples = [build_example(
        cur, pre, self._t0[seq], self._geo,
        np.random.default_rng(seed) if self._train else None, self._aug)
                for pre, cur in zip(records[:-1], records[1:])]
    return _stack_trees(examples)


def _stack_trees(trees: list[dict]) -> dict:
  """Nested dicts of NumPy arrays -> one nested dict with a new leading axis."""
  if isinstance(trees[0], dict):
    return {k: _stack_trees([t[k] for t in trees]) for k in trees[0]}
  return np.stack(trees)


class TrainIterator:
  """Yields types.Batch (NumPy, leading dim = per-host batch); get_state / set_state resume;
  counts() says what the fixed sizes cut from the frames of the batch last returned."""

  def __init__(self, loader: grain.DataLoader, num_examples: int):
    self._loader = loader
    self._it = iter(loader)
    self.num_examples = num_examples
    self._counts = {COUNT_PREFIX + k: 0 for k in LOST}

  def __iter__(self):
    return self

  def __next__(self) -> types.Batch:
    tree = dict(next(self._it))
    lost = tree.pop('lost')
    self._counts = {COUNT_PREFIX + k: int(np.sum(lost[k])) for k in LOST}
    return to_batch(tree)

  def counts(self) -> dict[str, int]:
    """Of the batch last returned (zeros before the first), summed over its examples (and the
    frames of clips): 'lost_radar_points', the radar points beyond cfg.data.max_pc, and
    'lost_boxes', the ground-truth boxes beyond cfg.data.max_objs (LOST)."""
    return dict(self._counts)

  def get_state(self):
    return self._it.get_state()

  def set_state(self, state) -> None:
    self._it.set_state(state)


def make_train_iterator(cfg, cache_dir, split: str | None = None, seed: int | None = None,
                        shard_index: int | None = None, shard_count: int | None = None,
                        batch_size: int | None = None, train: bool = True,
                        num_epochs: int | None = None,
                        clip_frames: int | None = None) -> TrainIterator:
  """The shuffled, sharded, augmented training stream of a converted cache.

  Args:
    cfg: the experiment config (cfg.data, cfg.batch_size, cfg.seed); cache_dir: convert's output.
    split: devkit split name (default cfg.data.train_split; 'all' = every scene).
    seed: default cfg.seed; shard_index / shard_count: default jax.process_index() / count().
    batch_size: per-host batch, default cfg.batch_size // shard_count.
    train: False = no augmentation and df = -1 (a deterministic validation stream).
    num_epochs: None = repeat forever.
    clip_frames: default cfg.loss.clip_frames (0 if absent); >= 2: each example is a clip of
      that many consecutive frames of one (scene, camera) (`_MakeClip`), Batch leaves
      [batch_size, T, ...].
  Returns: TrainIterator of types.Batch with leading dim batch_size.
  """
  import jax  # pylint: disable=g-import-not-at-top
  d = cfg.data
  split = d.train_split if split is None else split
  seed = cfg.seed if seed is None else seed
  shard_index = jax.process_index() if shard_index is None else shard_index
  shard_count = jax.process_count() if shard_count is None else shard_count
  if batch_size is None:
    if cfg.batch_size % shard_count:
      raise ValueError(f'batch_size {cfg.batch_size} is not divisible by {shard_count} hosts')
    batch_size = cfg.batch_size // shard_count
  seqs = cached_sequences(cache_dir, split, d.cameras, d)
  if clip_frames is None:
    clip_frames = int(cfg.loss.get('clip_frames', 0)) if 'loss' in cfg else 0
  clips = clip_frames >= 2
  tail = clip_frames - 1 if clips else 0       # a clip starts where all its frames exist
  entries = np.array([(i, f) for i, s in enumerate(seqs)
                      for f in range(len(s['frames']) - tail)], np.int64).reshape(-1, 2)
  if len(entries) < batch_size * shard_count:
    raise DataError(str(cache_dir), f'split {split!r}',
                    f'{len(entries)} samples, fewer than one batch ({batch_size} x {shard_count})')
  shard = grain.sharding.ShardOptions(shard_index, shard_count, drop_remainder=True)
  sampler = grain.samplers.IndexSampler(len(entries), shard_options=shard, shuffle=train,
                                        num_epochs=num_epochs, seed=seed)
  loader = grain.DataLoader(
      data_source=_FrameSource(entries, [s['dir'] for s in seqs]), sampler=sampler,
      operations=[_MakeClip(seqs, Geometry.from_config(d), d.aug, clip_frames, train) if clips
                  else _MakeExample(seqs, Geometry.from_config(d), d.aug, d.max_frame_dist,
                                    train),
                  grain.transforms.Batch(batch_size, drop_remainder=True)],
      worker_count=d.num_workers, shard_options=shard,
      # The source only hands out (sequence, frame) pairs: no read threads or prefetch needed.
      read_options=grain.ReadOptions(num_threads=1, prefetch_buffer_size=1))
  return TrainIterator(loader, len(entries))


# ----------------------------------------------------------------------------- evaluation
@dataclasses.dataclass
class SequenceData:
  """One (scene, camera) sequence at test time, padded to T frames.

  frames: types.Frame with leading [T] (valid False on padding); boxes: types.Boxes [T,O]
  (ground truth); sample_tokens: the num_frames real tokens in order.
  lost: {LOST key: [T] int64}, per frame what the reader's fixed sizes cut (0 on padding):
    'radar_points', the radar points beyond cfg.data.max_pc (not in frames.radar / pc_dep);
    'boxes', the ground-truth boxes beyond cfg.data.max_objs (not in `boxes` as read from the
    cache or dataroot, after the occlusion filter).
  """
  scene_name: str
  camera: str
  frames: types.Frame
  boxes: types.Boxes
  sample_tokens: list[str]
  num_frames: int
  lost: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)


def _stack_padded(items: list[dict], t_max: int) -> dict:
  out = {}
  for k in items[0]:
    stacked = np.stack([it[k] for it in items])
    pad = np.zeros((t_max - len(items),) + stacked.shape[1:], stacked.dtype)
    if k in ('cls', 'attribute', 'track_id'):
      pad -= 1
    out[k] = np.concatenate([stacked, pad])
  return out


def _records_from_dataroot(dataroot, version, split, cameras, data_cfg) -> list[list[dict]]:
  nusc = nuscenes_reader.load_nuscenes(version, dataroot)
  reader = nuscenes_reader.Reader(nusc, nuscenes_reader.ReaderOptions.from_config(data_cfg))
  scenes = split_scenes(split, dataroot, version)
  out = []
  for seq in reader.sequences(cameras, None if scenes is None else sorted(scenes)):
    recs = []
    for rec in reader.read_sequence(seq):
      image = convert.read_image_bytes(rec.image_path, rec.image_size)
      recs.append(convert.from_arrays(convert.record_arrays(rec, image)))
    out.append(recs)
  return out


def load_sequences(source, version: str, split: str | None, cameras: Sequence[str], cfg,
                   t_max: int | None = None, index: Sequence[dict] | None = None
                   ) -> list[SequenceData]:
  """Every (scene, camera) sequence of a split, ready for tracking / evaluation.

  Args:
    source: a convert cache folder, or a nuScenes dataroot (read directly, nothing written).
    version: the dataroot's table version (unused for a cache); split: devkit split or 'all';
    cameras: channels; cfg: the experiment config; t_max: pad length (default: longest sequence);
    index: of a cache, the entries of `cached_sequences` to read (default: all of the split),
      e.g. one scene batch at a time.
  """
  d = cfg.data
  geo = Geometry.from_config(d)
  if (pathlib.Path(source) / convert.META).exists():
    index = cached_sequences(source, split, cameras, d) if index is None else index
    seqs = [[convert.load_record(pathlib.Path(s['dir']) / f['file']) for f in s['frames']]
            for s in index]
  else:
    seqs = _records_from_dataroot(source, version, split, cameras, d)
  t_max = max((len(s) for s in seqs), default=0) if t_max is None else t_max
  out = []
  for recs in seqs:
    if len(recs) > t_max:
      raise ValueError(f'sequence {recs[0]["scene_name"]}/{recs[0]["camera"]} has {len(recs)} '
                       f'frames, more than t_max={t_max}')
    t0 = int(recs[0]['timestamp'])
    examples = [build_example(r, recs[max(i - 1, 0)], t0, geo, None)
                for i, r in enumerate(recs)]
    frames = _stack_padded([e['frame'] for e in examples], t_max)
    boxes = _stack_padded([_boxes_dict(r['boxes']) for r in recs], t_max)
    out.append(SequenceData(
        scene_name=str(recs[0]['scene_name']), camera=str(recs[0]['camera']),
        frames=types.Frame(**frames), boxes=types.Boxes(**boxes),
        sample_tokens=[str(r['sample_token']) for r in recs], num_frames=len(recs),
        lost=_stack_padded([e['lost'] for e in examples], t_max)))
  return out
