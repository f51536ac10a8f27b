"""A split's scenes batched and tracked: read, pad, stack, track, export (host side).

    results, timing = track_split(cfg, scenes, detect_fn, params, scenes_per_batch, extras)

Scenes are batched: every (scene, camera) sequence of the split is padded to the split's longest
length T, the scenes are stacked [S, C, T] in groups of `scenes_per_batch` (the last group is
padded with invalid copies), and each group is ONE call of the jitted, vmapped tracker
(tracker.track_scenes in cfg.track.mode; one compilation for the whole split). `results_dicts`
turns the outputs into nuScenes results, `lost_per_scene` counts what the fixed-size buffers
could not hold. `SplitWriter`, as track_split's on_batch, exports each batch as it ends (the
results JSON files and the recorded detections written part by part), so that memory holds one
batch's outputs whatever the split's size. `cftrack track` (cftrack_jax/evaluation/track.py) is
this with a detector, the run folder and its timing.

Layers. This module is the tracking layer's (it reads data/ and writes nuscenes/ results, both
below it); it never imports a detector (detections/, model/ through a detect_fn) nor anything
above. What a detector needs beside the frames comes in as `extras`, a function of the scene
groups of a batch: the ground truth's inputs (detections.gt.split_extras), a detections file's
boxes (`cftrack track --detections FILE`), or recorded detections (a list, one per batch). The
ground-truth boxes themselves (`annotated_boxes`, `split_scenes(with_gt=True)`) are read here:
they are the dataset's, read with data/'s reader.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import gc
import os
import pathlib
import time
from typing import Any, Callable
import zipfile

import jax
import numpy as np

from cftrack_jax.core import types
from cftrack_jax.data import cache
from cftrack_jax.data import convert
from cftrack_jax.data import nuscenes_reader
from cftrack_jax.data import pipeline
from cftrack_jax.nuscenes import export
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import scene as scene_tracking
from cftrack_jax.tracking import tracker

# A batch's extras: (the scene groups of the batch, padded to its size; the index in the split of
# its first group) -> a pytree with leaves [S,C,T,...] handed to detect_fn frame by frame.
Extras = Callable[[list, int], Any]


def stack(items):
  """Pytrees with NumPy leaves -> one pytree with a new leading axis (np.stack leaf by leaf)."""
  return jax.tree.map(lambda *a: np.stack(a), *items)


# ----------------------------------------------------------------------------- reading
def group_scenes(seqs: list[pipeline.SequenceData], cameras) -> list[list[pipeline.SequenceData]]:
  """Sequences grouped per scene, cameras in `cameras` order (every scene must have them all)."""
  by_scene: dict[str, dict[str, pipeline.SequenceData]] = {}
  for s in seqs:
    by_scene.setdefault(s.scene_name, {})[s.camera] = s
  groups = []
  for name, cams in sorted(by_scene.items()):
    missing = [c for c in cameras if c not in cams]
    if missing:
      raise tracker.TrackError(f'scene {name} has no {missing} sequence in the data')
    groups.append([cams[c] for c in cameras])
  return groups


def annotated_box_table(cfg, entries, t_max: int, nusc=None) -> dict[tuple[str, str], types.Boxes]:
  """{(scene, camera): Boxes [t_max,O]}: the ground truth read afresh from cfg.dataroot's
  annotations for entries (scene_name, camera, sample_tokens), padded to t_max frames.

  Without the occlusion filter, and with O = the most boxes in any frame of the entries when
  that exceeds cfg.data.max_objs (so that none is cut; one O for a whole split, one compile).
  Boxes only: no image is read. nusc: a loaded NuScenes (optional; one loaded here is released
  before the return: the tracker compiles and runs without the devkit's tables in memory).
  """
  if nusc is None:
    table = annotated_box_table(cfg, entries, t_max, nuscenes_reader.load_nuscenes(
        cfg.version, cfg.dataroot))
    # The devkit's NuScenes sits in a reference cycle (its explorer points back to it), which
    # only the cycle collector frees: at nuScenes val size that is ~0.9 GB held through the
    # compilation and the whole run unless collected now.
    gc.collect()
    return table

  def reader(max_objs):
    return nuscenes_reader.Reader(nusc, nuscenes_reader.ReaderOptions.from_config(
        cfg.data, occlusion_filter=False, max_objs=max_objs))

  max_objs = int(cfg.data.max_objs)
  narrow = reader(max_objs)
  rows = [[narrow.read_boxes(tok, camera, scene) for tok in tokens]
          for scene, camera, tokens in entries]
  most = max(int(b.mask.sum()) + st['truncated_boxes'] for r in rows for b, st in r)
  if most > max_objs:
    # Only the frames that were cut are read again, at the larger O; the others are padded
    # (padding sits at the end: the same boxes as reading every frame at that O).
    wide, (tail, _) = reader(most), nuscenes_reader.pad_boxes({'cls': []}, most - max_objs)
    rows = [[wide.read_boxes(tok, camera, scene) if st['truncated_boxes'] else
             (jax.tree.map(lambda a, e: np.concatenate([a, e]), b, tail), st)
             for tok, (b, st) in zip(tokens, r)]
            for (scene, camera, tokens), r in zip(entries, rows)]
    max_objs = most
  empty, _ = nuscenes_reader.pad_boxes({'cls': []}, max_objs)
  return {(scene, camera): stack([b for b, _ in seq_rows] + [empty] * (t_max - len(seq_rows)))
          for (scene, camera, _), seq_rows in zip(entries, rows)}


def annotated_boxes(cfg, seqs: list[pipeline.SequenceData], nusc=None
                    ) -> list[pipeline.SequenceData]:
  """The sequences with their ground truth read afresh (annotated_box_table)."""
  table = annotated_box_table(cfg, [(s.scene_name, s.camera, s.sample_tokens) for s in seqs],
                              seqs[0].frames.valid.shape[0], nusc)
  return [dataclasses.replace(s, boxes=table[s.scene_name, s.camera]) for s in seqs]


def _selects_some(found, cfg, split: str):
  """found, unless it is empty (a tracker.TrackError: the split selects no scene)."""
  if not found:
    raise tracker.TrackError(
        f'split {split!r} selects no scene of {cfg.dataroot} ({cfg.version})')
  return found


def load_split(cfg, split: str, source=None) -> list[pipeline.SequenceData]:
  """Every (scene, camera) sequence of `split`, from the cache (converted if needed)."""
  source = source or cache.ensure_cache(cfg, progress=False)
  return _selects_some(
      pipeline.load_sequences(source, cfg.version, split, tuple(cfg.data.cameras), cfg),
      cfg, split)


def _by_scene(seqs: list[pipeline.SequenceData], cameras, names) -> list[list]:
  """The scene groups (group_scenes) of `names`, in that order."""
  groups = {g[0].scene_name: g for g in group_scenes(seqs, cameras)}
  return [groups[n] for n in names]


@dataclasses.dataclass
class SplitScenes:
  """The scenes of a split, read one scene batch at a time (only a batch's images in memory).

  names: the scene names, sorted; tokens: every sample token of the split, in order;
  load(names) -> the scene groups of those names ([SequenceData per camera, in cfg.data.cameras
  order]), frames read (and the ground truth, for --detections gt).
  """
  names: list[str]
  tokens: list[str]
  load: Callable[[list[str]], list[list[pipeline.SequenceData]]]

  @classmethod
  def of(cls, seqs: list[pipeline.SequenceData], cameras) -> 'SplitScenes':
    """Sequences already read, as a SplitScenes."""
    return cls(names=sorted({s.scene_name for s in seqs}),
               tokens=list(dict.fromkeys(t for s in seqs for t in s.sample_tokens)),
               load=lambda names: _by_scene(seqs, cameras, names))


def split_scenes(cfg, split: str, source=None, with_gt: bool = False, nusc=None
                 ) -> SplitScenes:
  """`split` of the config's cache (converted if needed) or of `source`, read lazily.

  From a cache only its index is read here (names, tokens, the longest sequence T that every
  batch is padded to) and, with_gt, the ground-truth boxes of the whole split (no image: one
  box count O for all batches); a batch's frames are read by `load`. A dataroot source is read
  at once (pipeline.load_sequences has no index of it).
  """
  source = source or cache.ensure_cache(cfg, progress=False)
  cameras = tuple(cfg.data.cameras)
  if not (pathlib.Path(source) / convert.META).exists():
    seqs = load_split(cfg, split, source)
    return SplitScenes.of(annotated_boxes(cfg, seqs, nusc) if with_gt else seqs, cameras)
  index = _selects_some(pipeline.cached_sequences(source, split, cameras, cfg.data), cfg, split)
  t_max = max(len(s['frames']) for s in index)
  tokens = {(s['scene_name'], s['camera']): [f['sample_token'] for f in s['frames']]
            for s in index}
  table = (annotated_box_table(cfg, [k + (v,) for k, v in tokens.items()], t_max, nusc)
           if with_gt else None)

  def load(names):
    wanted = set(names)
    seqs = pipeline.load_sequences(source, cfg.version, split, cameras, cfg, t_max=t_max,
                                   index=[s for s in index if s['scene_name'] in wanted])
    if table is not None:
      seqs = [dataclasses.replace(s, boxes=table[s.scene_name, s.camera]) for s in seqs]
    return _by_scene(seqs, cameras, names)

  return SplitScenes(names=sorted({s['scene_name'] for s in index}),
                     tokens=list(dict.fromkeys(t for v in tokens.values() for t in v)),
                     load=load)


def light(seq: pipeline.SequenceData) -> pipeline.SequenceData:
  """The sequence without its images and radar (what the export needs: poses, tokens)."""
  return dataclasses.replace(seq, frames=seq.frames.replace(
      image=None, pre_image=None, pc_dep=None, radar=None, radar_mask=None))


# ----------------------------------------------------------------------------- batches
def split_batches(groups, scenes_per_batch: int) -> list[tuple[int, list]]:
  """(first, scene groups) of each scene batch: scenes_per_batch groups each (clamped to
  1..len(groups)), first = the index of its first group in the split; the last may hold fewer
  (padded with invalid copies by `padded`)."""
  spb = max(1, min(scenes_per_batch, len(groups)))
  return [(start, groups[start:start + spb]) for start in range(0, len(groups), spb)]


def padded(chunk: list, size: int) -> list:
  """chunk + copies of its last group up to `size` (the padding scenes of a batch)."""
  return chunk + [chunk[-1]] * (size - len(chunk))


def scene_batch(groups, pad_to: int, first: int = 0,
                extras: Extras | None = None) -> camera_tracking.Scene:
  """camera_tracking.Scene with leaves [S,C,T,...] of up to pad_to scenes (invalid copies pad it).

  first: the index of groups[0] in the split; extras: the Scene's `extra`, of the groups padded
  to pad_to and `first` (e.g. detections.gt.split_extras: every (scene, camera, frame) of a
  split keys its own ground-truth noise draws; all batches of a split share T); None: none.
  """
  full = padded(groups, pad_to)
  rows = []
  for g_idx, group in enumerate(full):
    cams = []
    for c, seq in enumerate(group):
      pad = g_idx >= len(groups)
      frames = seq.frames.replace(valid=np.zeros_like(seq.frames.valid)) if pad else seq.frames
      cams.append(camera_tracking.Scene(frames=frames, extra=None,
                                        id_base=camera_tracking.camera_id_base(c)))
    rows.append(stack(cams))
  batch = stack(rows)
  return batch if extras is None else batch.replace(extra=extras(full, first))


# ----------------------------------------------------------------------------- tracking
def track_split(cfg, scenes, detect_fn, params, scenes_per_batch: int,
                extras: Extras | list | None = None, track_cfg=None,
                on_batch: Callable[[list, Any, types.Detections], None] | None = None):
  """Runs the tracker over a split, `scenes_per_batch` scenes per jitted call.

  Args:
    scenes: a SplitScenes (read batch by batch), or the split's SequenceData, all read.
    extras: per scene batch, a pytree with leaves [S,C,T,...] handed to detect_fn: a list (e.g.
      recorded Detections to replay), or an `Extras` function (e.g. detections.gt.split_extras,
      the ground-truth detector's inputs); None: none.
    track_cfg: a camera_tracking.TrackConfig (default: from cfg.track).
    on_batch: called with (scene groups, outputs, Detections) of each batch as it ends (e.g.
      SplitWriter.add: the batch exported and dropped); the results list is then empty, so that
      memory holds one batch's outputs whatever the split's size.
  Returns:
    ([(scene groups, outputs, Detections [S,C,T,K])], {'compile_s', 'track_s', 'batch_host_s',
    'batch_host_hidden_s', 'export_s'}): the groups `light` (no images), the host time of
    reading and making the scene batches and how much of it ran while the device tracked the
    previous batch (a thread prefetches the next batch), the time spent in on_batch; outputs:
    tracker.track_scenes' in cfg.track.mode (camera_tracking.FrameOutput [S,C,T,M] in camera
    mode, scene_tracking.WorldOutput [S,T,M] in scene mode).
  """
  if not isinstance(scenes, SplitScenes):
    scenes = SplitScenes.of(scenes, tuple(cfg.data.cameras))
  track_cfg = track_cfg or camera_tracking.TrackConfig.from_config(cfg.track)
  batches = split_batches(scenes.names, scenes_per_batch)
  size = len(batches[0][1])
  results, compile_s, run_s = [], 0.0, 0.0
  compiled = None
  static = dict(mode=tracker.mode_of(cfg.track), merge_rule=tracker.merge_of(cfg.track),
                return_detections=True)

  def prepare(b: int):
    """The host side of batch b (frames read, detector inputs, stacking, the transfer), timed."""
    t0 = time.perf_counter()
    start, names = batches[b]
    groups = scenes.load(names)
    batch = scene_batch(groups, size, first=start, extras=extras if callable(extras) else None)
    if extras is not None and not callable(extras):
      batch = batch.replace(extra=extras[b])
    light_groups = [[light(seq) for seq in g] for g in groups]
    return jax.device_put(batch), light_groups, time.perf_counter() - t0

  host_s = wait_s = export_s = 0.0
  with concurrent.futures.ThreadPoolExecutor(1) as pool:
    pending = pool.submit(prepare, 0)
    for b in range(len(batches)):
      t0 = time.perf_counter()
      batch, groups, prep_s = pending.result()
      wait_s += time.perf_counter() - t0
      host_s += prep_s
      if b + 1 < len(batches):   # the next batch is read while the device runs this one
        pending = pool.submit(prepare, b + 1)
      t0 = time.perf_counter()
      if compiled is None:  # one compilation for the whole split (all batches share one shape)
        compiled = tracker.track_scenes_jit.lower(detect_fn, params, batch, track_cfg,
                                                  **static).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
      _, (out, dets) = compiled(params, batch, track_cfg)
      out, dets = jax.device_get((out, dets))
      run_s += time.perf_counter() - t0
      if on_batch is None:
        results.append((groups, out, dets))
      else:
        t0 = time.perf_counter()
        on_batch(groups, out, dets)
        export_s += time.perf_counter() - t0
  return results, dict(compile_s=compile_s, track_s=run_s, batch_host_s=host_s,
                       batch_host_hidden_s=max(host_s - wait_s, 0.0), export_s=export_s)


# ----------------------------------------------------------------------------- export
def _as_frame_output(dets: types.Detections) -> camera_tracking.FrameOutput:
  """Detections [T,K] as a FrameOutput (track id 0), the record export.sequence_boxes reads."""
  zeros = np.zeros_like(dets.cls)
  return camera_tracking.FrameOutput(
      id=zeros, score=dets.score, cls=dets.cls, location=dets.location, dim=dets.dim,
      rot_y=dets.rot_y, velocity=dets.velocity, attribute=dets.attribute, center=dets.center,
      bbox=dets.bbox, age=zeros, valid=dets.valid, lost=camera_tracking.Lost.zeros())


def save_detections(path, batches) -> None:
  """Writes the recorded Detections of each scene batch ([S,C,T,K] leaves) to one .npz
  (members b/field, compressed)."""
  with _DetectionsFile(path) as out:
    for b, dets in enumerate(batches):
      out.add(b, dets)


def load_detections(path) -> list[types.Detections]:
  """The inverse of save_detections."""
  with np.load(path) as z:
    by_batch: dict[int, dict] = {}
    for key in z.files:
      b, name = key.split('/', 1)
      by_batch.setdefault(int(b), {})[name] = z[key]
  return [types.Detections(**by_batch[b]) for b in sorted(by_batch)]


def _padded_tokens(seq: pipeline.SequenceData) -> list[str | None]:
  return seq.sample_tokens + [None] * (seq.frames.valid.shape[0] - seq.num_frames)


def batch_boxes(groups, out, dets, kinds=('tracking', 'detection')) -> dict[str, list[dict]]:
  """{kind: [{sample token: boxes}, one per sequence]} of one tracked scene batch (its
  groups, outputs and Detections, as track_split's results hold them)."""
  world = isinstance(out, scene_tracking.WorldOutput)
  per_kind = {k: [] for k in kinds}
  for s, group in enumerate(groups):
    if world and 'tracking' in kinds:   # one box per object and sample, global already
      per_kind['tracking'].append(export.world_sequence_boxes(
          jax.tree.map(lambda x, s=s: x[s], out), _padded_tokens(group[0]), 'tracking'))
    for c, seq in enumerate(group):
      pick = lambda x, s=s, c=c: x[s, c]
      sources = {'detection': _as_frame_output(jax.tree.map(pick, dets))}
      if not world:
        sources['tracking'] = jax.tree.map(pick, out)
      for kind in set(kinds) & set(sources):
        per_kind[kind].append(export.sequence_boxes(
            sources[kind], seq.frames.cam_to_ego, seq.frames.ego_to_global,
            _padded_tokens(seq), kind))
  return per_kind


def results_dicts(results, seqs, kinds=('tracking', 'detection'), cut: dict | None = None
                  ) -> dict[str, dict]:
  """{kind: the nuScenes results dict} of a tracked split (track_split's results), in memory:
  'tracking' the tracks, 'detection' every frame's detections; every sample of the split is
  present (export.results_dict). cut, when given, gets {kind: {token: boxes beyond the 500 of
  a sample}}."""
  all_tokens = dict.fromkeys(tok for s in seqs for tok in s.sample_tokens)
  per_kind = {k: [] for k in kinds}
  for groups, out, dets in results:
    for kind, boxes in batch_boxes(groups, out, dets, kinds).items():
      per_kind[kind] += boxes
  if cut is not None:
    cut.update({kind: {} for kind in kinds})
  return {kind: export.results_dict(per_kind[kind], all_tokens, kind,
                                    cut=None if cut is None else cut[kind]) for kind in kinds}


def write_results(results, seqs, out_dir, kinds=('tracking', 'detection'),
                  cut: dict | None = None) -> None:
  """Exports the tracked split: R/tracking_results.json (the tracks) and
  R/detection_results.json (every frame's detections), every sample of the split present;
  cut: as results_dicts'."""
  for kind, content in results_dicts(results, seqs, kinds, cut).items():
    export.write_results(pathlib.Path(out_dir) / f'{kind}_results.json', content)


class SplitWriter:
  """A tracked split written batch by batch, as track_split's on_batch: memory holds one
  batch's boxes, not the split's.

      with SplitWriter(out_dir, radar=True) as w:
        track_split(..., on_batch=w.add)
      w.lost_per_scene, w.frames, w.sequences, w.padded_frames

  Writes R/tracking_results.json and R/detection_results.json (write_results' files, byte for
  byte, for batches in the split's order; `kinds`) and R/detections.npz (save_detections'
  arrays; detections=False: not written), each
  under a temporary name until the block ends without an error (on an error none is left).
  Counts per scene what the buffers and the export lost (lost_per_scene's; radar: the
  detector reads radar points) and the frames.
  """

  def __init__(self, out_dir, kinds=('tracking', 'detection'), radar: bool = True,
               detections: bool = True):
    self.out_dir, self.kinds, self.radar = pathlib.Path(out_dir), tuple(kinds), radar
    self.detections = detections
    self.lost_per_scene: dict[str, dict[str, int]] = {}
    self.frames = self.sequences = self.padded_frames = self._batches = 0
    self._stack = contextlib.ExitStack()

  def __enter__(self) -> 'SplitWriter':
    with contextlib.ExitStack() as stack:
      self._writers = {kind: stack.enter_context(export.ResultsWriter(
          self.out_dir / f'{kind}_results.json', kind)) for kind in self.kinds}
      self._detections = (stack.enter_context(_DetectionsFile(self.out_dir / 'detections.npz'))
                          if self.detections else None)
      self._stack = stack.pop_all()
    return self

  def add(self, groups, out, dets: types.Detections) -> None:
    """Exports one tracked batch (track_split's on_batch)."""
    tokens = list(dict.fromkeys(t for group in groups for seq in group for t in seq.sample_tokens))
    cut = {}
    for kind, boxes in batch_boxes(groups, out, dets, self.kinds).items():
      cut[kind] = {}
      self._writers[kind].add(boxes, tokens, cut=cut[kind])
    if self._detections is not None:
      self._detections.add(self._batches, dets)
    self._batches += 1
    self.lost_per_scene.update(lost_per_scene([(groups, out, dets)], cut, self.radar))
    seqs = [seq for group in groups for seq in group]
    self.frames += sum(s.num_frames for s in seqs)
    self.sequences += len(seqs)
    self.padded_frames += int(np.prod(np.shape(dets.valid)[:3]))

  def __exit__(self, *exc) -> None:
    self._stack.__exit__(*exc)


class _DetectionsFile:
  """save_detections' .npz written batch by batch (members b/field.npy, compressed), as
  PATH.partial until the block ends without an error."""

  def __init__(self, path):
    self.path = pathlib.Path(path)
    self._partial = self.path.with_name(self.path.name + '.partial')

  def __enter__(self) -> '_DetectionsFile':
    self._zip = zipfile.ZipFile(self._partial, 'w', compression=zipfile.ZIP_DEFLATED,
                                allowZip64=True)
    return self

  def add(self, b: int, dets: types.Detections) -> None:
    for f in dataclasses.fields(types.Detections):
      with self._zip.open(f'{b}/{f.name}.npy', 'w', force_zip64=True) as member:
        np.lib.format.write_array(member, np.asarray(getattr(dets, f.name)),
                                  allow_pickle=False)

  def __exit__(self, exc_type, exc, tb) -> None:
    self._zip.close()
    if exc_type is None:
      os.replace(self._partial, self.path)
    else:
      self._partial.unlink()


# ----------------------------------------------------------------------------- capacities
# Every fixed-size buffer that tracking a split can fill: what it holds, and its config key
# (camera_tracking.CAPACITY for the tracker's; the reader's radar buffer,
# pipeline.SequenceData.lost).
CAPACITIES = {
    'births': ('detections that would have started a track found no track slot (each held a '
               'track matched in that frame)',
               camera_tracking.CAPACITY['births']),
    'evicted': ('coasting tracks were ended early to give their slot to a new track',
                camera_tracking.CAPACITY['evicted']),
    'detections': ("detections above track_thresh did not fit the detector's K slots",
                   camera_tracking.CAPACITY['detections']),
    'radar_points': ('radar points did not fit the per-frame radar buffer', 'data.max_pc'),
    # nuScenes' limit of a submission, not a buffer of ours: the lowest-scored boxes go.
    'tracking_export': ("tracks were left out of tracking_results.json by nuScenes' limit of "
                        f'{export.MAX_BOXES_PER_SAMPLE} boxes per sample', None),
    'detection_export': ("detections were left out of detection_results.json by nuScenes' "
                         f'limit of {export.MAX_BOXES_PER_SAMPLE} boxes per sample',
                         'decode.K'),
}


def lost_per_scene(results, cut: dict | None = None, radar: bool = True
                   ) -> dict[str, dict[str, int]]:
  """{scene name: {capacity of CAPACITIES: count}} of a tracked split (track_split's results):
  the outputs' camera_tracking.Lost summed over each scene's frames (and cameras), the radar points
  each sequence's reader could not hold (SequenceData.lost['radar_points']; 0 unless `radar`,
  a detector that reads them) and the boxes the export left out (cut: write_results')."""
  out = {}
  for groups, outs, _ in results:
    for s, group in enumerate(groups):
      counts = {name: int(np.sum(np.asarray(getattr(outs.lost, name))[s]))
                for name in ('births', 'evicted', 'detections')}
      counts['radar_points'] = int(sum(np.sum(seq.lost['radar_points']) for seq in group)
                                   if radar else 0)
      tokens = {t for seq in group for t in seq.sample_tokens}
      for kind in ('tracking', 'detection'):
        counts[f'{kind}_export'] = sum(n for t, n in (cut or {}).get(kind, {}).items()
                                       if t in tokens)
      out[group[0].scene_name] = counts
  return out


def capacity_warnings(lost: dict[str, dict[str, int]], cfg) -> list[str]:
  """One warning line per capacity that overflowed in any scene of `lost` (lost_per_scene):
  how many were lost, in which scenes, and the config key to raise (with its value)."""
  lines = []
  for name, (what, key) in CAPACITIES.items():
    hit = {scene: c[name] for scene, c in lost.items() if c.get(name)}
    if not hit:
      continue
    where = ', '.join(f'{scene} ({n})' for scene, n in list(hit.items())[:6])
    more = f' and {len(hit) - 6} more' if len(hit) > 6 else ''
    if key is None:
      advice = 'the lowest-scored ones'
    elif name.endswith('_export'):
      section, field = key.split('.')
      advice = f'the lowest-scored ones; lower --config.{key} (now {cfg[section][field]})'
    else:
      section, field = key.split('.')
      advice = f'raise --config.{key} (now {cfg[section][field]})'
    lines.append(f'warning: {sum(hit.values())} {what}, in {len(hit)} scene(s): {where}{more}; '
                 f'{advice}')
  return lines
