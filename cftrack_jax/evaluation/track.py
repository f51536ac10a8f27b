"""`cftrack track`: the scanned tracker over every scene of a split, exported for the devkit.

    cftrack track (--checkpoint W | --detections gt) [--noise k=v,...] --dataroot D --version V
                  --split S --out R [--config configs/X.py] [--config.key=value ...]

Scenes are batched: every (scene, camera) sequence of the split is padded to the split's longest
length T, the scenes are stacked [S, C, T] in groups of `--scenes-per-batch` (the last group is
padded with invalid copies), and each group is ONE call of the jitted, vmapped tracker (one
compilation for the whole split): `camera_tracking.track_scenes` in camera mode (cfg.track.mode
'camera', one tracker per (scene, camera)), `scene_tracking.track_scenes` in scene mode (one
world-frame tracker per scene over all its cameras, the paper config's default). Writes

  R/tracking_results.json   nuScenes tracking submission (7 classes, ids unique per scene)
  R/detection_results.json  nuScenes detection submission (10 classes, the per-frame detections)
  R/timing.json             ms/frame: network, fusion, association (+ decode and state update),
                            host I/O and the part of it hidden behind the device (the next
                            scene batch is made while the device runs the current one), and
                            the compile time

`--detections gt` replays the ground truth that the devkit evaluates (`annotated_boxes`): the
annotations of the 10 classes in each camera's view, read from the dataset without CenterFusion's
occlusion filter (a choice of training targets, which the cache's boxes follow), padded so that
none is cut, and without the boxes that hold no lidar or radar point
(gt_detections.evaluated). With no noise, `cftrack eval` then scores AMOTA 1 and AP 1 for every
class present where the cameras tracked see every evaluated annotation and no object goes unseen
for more than cfg.track.max_age frames (the devkit interpolates its ground truth over such gaps,
a track coasts through max_age frames at most).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import pathlib
import sys
import time
from typing import Callable

from flax import traverse_util
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from cftrack_jax.configs import synthetic_small
from cftrack_jax.core import config_util
from cftrack_jax.core import errors
from cftrack_jax.core import types
from cftrack_jax.data import cache
from cftrack_jax.data import convert
from cftrack_jax.data import nuscenes_reader
from cftrack_jax.data import pipeline
from cftrack_jax.detections import file as file_detections
from cftrack_jax.detections import gt as gt_detections
from cftrack_jax.model import fusion
from cftrack_jax.model import inference
from cftrack_jax.nuscenes import export
from cftrack_jax.tracking import association_loss
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import defaults as tracker_defaults
from cftrack_jax.tracking import scene as scene_tracking
from cftrack_jax.training import checkpoint as ckpt_lib

MODES = ('camera', 'scene')


class TrackError(errors.CftrackError, ValueError):
  """Bad arguments or inputs for `cftrack track` (the message says which)."""


# ----------------------------------------------------------------------------- inputs
def run_config(checkpoint: str | None, config_path: str | None, overrides, dataroot: str,
               version: str) -> ml_collections.ConfigDict:
  """The checkpoint's resolved config (W/config.json), else the config file, + overrides.

  A checkpoint's cache_dir is kept only when it tracks the dataset it was trained on.
  """
  if checkpoint:
    path = pathlib.Path(checkpoint) / 'config.json'
    if not path.exists():
      raise TrackError(f'--checkpoint {checkpoint}: no config.json (is it a cftrack train '
                       'workdir?)')
    cfg = config_util.read_run_config(path)   # ConfigError naming the file if it is broken
    same = lambda a, b: pathlib.Path(a).resolve() == pathlib.Path(b).resolve()
    if cfg.get('cache_dir') and not (cfg.get('version') == version
                                     and same(cfg.get('dataroot', ''), dataroot)):
      # The training run's cache holds the dataset it was trained on: another dataset is
      # converted into its own keyed default location (an override below still wins).
      cfg.cache_dir = ''
  else:
    cfg = (config_util.load_config(config_path) if config_path
           else synthetic_small.get_config())  # the installed configs package
  cfg = config_util.apply_overrides(cfg, list(overrides))
  cfg.dataroot, cfg.version = dataroot, version
  return cfg


def load_variables(workdir: str, step: int | None = None) -> dict:
  """{'params', 'batch_stats'} of a training run's checkpoint `step` (default: the latest)."""
  flat, _ = ckpt_lib.read_arrays(workdir, ('params', 'batch_stats'), step=step)
  return traverse_util.unflatten_dict({tuple(k.split('/')): v for k, v in flat.items()})


def use_learned_weights(cfg, variables: dict):
  """(cfg, network variables): a run trained with the association loss keeps its learned
  alpha, beta, delta in params['association']; they replace cfg.track's unless
  cfg.track.learned_weights is False. The network's variables are returned without them."""
  params = dict(variables['params'])
  learned = params.pop(association_loss.PARAMS_KEY, None)
  variables = {**variables, 'params': params}
  if learned is None or not cfg.track.get('learned_weights', True):
    return cfg, variables
  w = association_loss.weights(np.asarray(learned['log_weights']))
  cfg = cfg.copy_and_resolve_references()
  cfg.track.alpha, cfg.track.beta, cfg.track.delta = (float(w[k]) for k in
                                                       ('alpha', 'beta', 'delta'))
  print(f'[track] the learned association weights: alpha {cfg.track.alpha:.4g} px^-2, '
        f'beta {cfg.track.beta:.4g} m^-2, delta {cfg.track.delta:.4g} (m/s)^-2')
  return cfg, variables


def group_scenes(seqs: list[pipeline.SequenceData], cameras) -> list[list[pipeline.SequenceData]]:
  """Sequences grouped per scene, cameras in `cameras` order (every scene must have them all)."""
  by_scene: dict[str, dict[str, pipeline.SequenceData]] = {}
  for s in seqs:
    by_scene.setdefault(s.scene_name, {})[s.camera] = s
  groups = []
  for name, cams in sorted(by_scene.items()):
    missing = [c for c in cameras if c not in cams]
    if missing:
      raise TrackError(f'scene {name} has no {missing} sequence in the data')
    groups.append([cams[c] for c in cameras])
  return groups


def annotated_box_table(cfg, entries, t_max: int, nusc=None) -> dict[tuple[str, str], types.Boxes]:
  """{(scene, camera): Boxes [t_max,O]}: the ground truth read afresh from cfg.dataroot's
  annotations for entries (scene_name, camera, sample_tokens), padded to t_max frames.

  Without the occlusion filter, and with O = the most boxes in any frame of the entries when
  that exceeds cfg.data.max_objs (so that none is cut; one O for a whole split, one compile).
  Boxes only: no image is read. nusc: a loaded NuScenes (optional).
  """
  if nusc is None:
    nusc = nuscenes_reader.load_nuscenes(cfg.version, cfg.dataroot)

  def read(max_objs):
    opts = nuscenes_reader.ReaderOptions.from_config(cfg.data, occlusion_filter=False,
                                                     max_objs=max_objs)
    reader = nuscenes_reader.Reader(nusc, opts)
    rows = [[reader.read_boxes(tok, camera, scene) for tok in tokens]
            for scene, camera, tokens in entries]
    most = max(int(b.mask.sum()) + st['truncated_boxes'] for r in rows for b, st in r)
    return rows, most

  max_objs = int(cfg.data.max_objs)
  rows, most = read(max_objs)
  if most > max_objs:
    max_objs = most
    rows, _ = read(max_objs)
  empty, _ = nuscenes_reader.pad_boxes({'cls': []}, max_objs)
  return {(scene, camera): _stack([b for b, _ in seq_rows] + [empty] * (t_max - len(seq_rows)))
          for (scene, camera, _), seq_rows in zip(entries, rows)}


def annotated_boxes(cfg, seqs: list[pipeline.SequenceData], nusc=None
                    ) -> list[pipeline.SequenceData]:
  """The sequences with their ground truth read afresh (annotated_box_table)."""
  table = annotated_box_table(cfg, [(s.scene_name, s.camera, s.sample_tokens) for s in seqs],
                              seqs[0].frames.valid.shape[0], nusc)
  return [dataclasses.replace(s, boxes=table[s.scene_name, s.camera]) for s in seqs]


def gt_extras(group: list[pipeline.SequenceData], index_base: int, lookback: int = 3,
              scene_mode: bool = False) -> list[gt_detections.GTInput]:
  """The gt detector's per-frame inputs [T,...] of each camera of one scene (its `evaluated`
  boxes); camera c's noise indices start at index_base + c * T.

  lookback: how many frames back an object's last sighting is looked for (the tracker's
  max_age + 1: a track that coasts max_age frames is met again where it was last seen);
  scene_mode: the sighting by any camera of the scene (gt_detections.scene_last_seen), else by
  the same camera (gt_detections.last_seen).
  """
  t = group[0].frames.valid.shape[0]
  per_frame = lambda b: [jax.tree.map(lambda x, f=f: np.asarray(x[f]), b) for f in range(t)]
  boxes = [gt_detections.evaluated(seq.boxes) for seq in group]
  frames = [per_frame(b) for b in boxes]
  if scene_mode:
    poses = np.stack([np.asarray(s.frames.ego_to_global, np.float64)
                      @ np.asarray(s.frames.cam_to_ego, np.float64) for s in group])
    seen = gt_detections.scene_last_seen(frames, poses,
                                         np.stack([s.frames.calib[0] for s in group]), lookback,
                                         sightings=[per_frame(s.boxes) for s in group])
  else:
    seen = [gt_detections.last_seen(f, lookback) for f in frames]
  return [gt_detections.GTInput(
      boxes=b, pre_boxes=_stack(p),
      index=np.arange(index_base + c * t, index_base + (c + 1) * t, dtype=np.int32))
          for c, (b, p) in enumerate(zip(boxes, seen))]


def _stack(items):
  """Pytrees with NumPy leaves -> one pytree with a new leading axis."""
  return jax.tree.map(lambda *a: np.stack(a), *items)


def split_batches(groups, scenes_per_batch: int) -> list[tuple[int, list]]:
  """(first, scene groups) of each scene batch: scenes_per_batch groups each (clamped to
  1..len(groups)), first = the index of its first group in the split; the last may hold fewer
  (padded with invalid copies by `padded`)."""
  spb = max(1, min(scenes_per_batch, len(groups)))
  return [(start, groups[start:start + spb]) for start in range(0, len(groups), spb)]


def padded(chunk: list, size: int) -> list:
  """chunk + copies of its last group up to `size` (the padding scenes of a batch)."""
  return chunk + [chunk[-1]] * (size - len(chunk))


def scene_batch(groups, with_gt: bool, pad_to: int, lookback: int = 3,
                first: int = 0, scene_mode: bool = False) -> camera_tracking.Scene:
  """camera_tracking.Scene with leaves [S,C,T,...] of up to pad_to scenes (invalid copies pad it).

  first: the index of groups[0] in the split, so that every (scene, camera, frame) of a split
  keys its own ground-truth noise draws (all batches of a split share T); scene_mode: the
  ground truth's last sightings for scene mode (gt_extras).
  """
  rows = []
  for g_idx, group in enumerate(padded(groups, pad_to)):
    t = group[0].frames.valid.shape[0]
    extras = (gt_extras(group, (first + g_idx) * len(group) * t, lookback, scene_mode)
              if with_gt else [None] * len(group))
    cams = []
    for c, (seq, extra) in enumerate(zip(group, extras)):
      pad = g_idx >= len(groups)
      frames = seq.frames.replace(valid=np.zeros_like(seq.frames.valid)) if pad else seq.frames
      cams.append(camera_tracking.Scene(frames=frames, extra=extra,
                                 id_base=camera_tracking.camera_id_base(c)))
    rows.append(_stack(cams))
  return _stack(rows)


# ----------------------------------------------------------------------------- tracking
def _selects_some(found, cfg, split: str):
  """found, unless it is empty (a TrackError: the split selects no scene)."""
  if not found:
    raise TrackError(f'split {split!r} selects no scene of {cfg.dataroot} ({cfg.version})')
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


def track_mode(cfg) -> str:
  """cfg.track.mode: 'camera' (one tracker per (scene, camera), CenterTrack's) or 'scene' (one
  world-frame tracker per scene over all its cameras, cftrack_jax/tracking/scene.py); a run of
  before scene mode has no track.mode and tracked in camera mode."""
  mode = str(cfg.track.get('mode', 'camera'))
  if mode not in MODES:
    raise TrackError(f'cfg.track.mode must be one of {MODES}, got {mode!r}')
  for name in ('smooth_location', 'smooth_velocity'):
    if mode == 'camera' and float(cfg.track.get(name, 0.0)) != 0.0:
      raise TrackError(f'cfg.track.{name} = {cfg.track[name]} needs cfg.track.mode scene: '
                       'camera mode keeps no ego motion to predict a track with')
  return mode


def track_split(cfg, scenes, detect_fn, params, scenes_per_batch: int, with_gt: bool = False,
                extras=None, track_cfg=None):
  """Runs the tracker over a split, `scenes_per_batch` scenes per jitted call.

  Args:
    scenes: a SplitScenes (read batch by batch), or the split's SequenceData, all read.
    extras: per scene batch, a pytree with leaves [S,C,T,...] handed to detect_fn (e.g.
      recorded Detections to replay): a list, or a function (groups of the batch, padded to
      scenes_per_batch) -> pytree; with_gt: build the ground-truth detector's inputs.
    track_cfg: a camera_tracking.TrackConfig (default: from cfg.track).
  Returns:
    ([(scene groups, outputs, Detections [S,C,T,K])], {'compile_s', 'track_s', 'batch_host_s',
    'batch_host_hidden_s'}): the groups `light` (no images), the host time of reading and
    making the scene batches and how much of it ran while the device tracked the previous batch
    (a thread prefetches the next batch); outputs: camera_tracking.FrameOutput [S,C,T,M] in camera
    mode, scene_tracking.WorldOutput [S,T,M] in scene mode (cfg.track.mode).
  """
  if not isinstance(scenes, SplitScenes):
    scenes = SplitScenes.of(scenes, tuple(cfg.data.cameras))
  track_cfg = track_cfg or camera_tracking.TrackConfig.from_config(cfg.track)
  batches = split_batches(scenes.names, scenes_per_batch)
  size = len(batches[0][1])
  results, compile_s, run_s = [], 0.0, 0.0
  compiled = None
  mode = track_mode(cfg)
  if mode == 'scene':
    tracker = scene_tracking.track_scenes_jit
    # A run of before scene mode has no track.merge: the paper config's rule.
    static = dict(merge_rule=str(cfg.track.get('merge', tracker_defaults.track_config().merge)))
  else:
    tracker, static = camera_tracking.track_scenes_jit, {}

  def prepare(b: int):
    """The host side of batch b (frames read, gt inputs, stacking, the transfer), timed."""
    t0 = time.perf_counter()
    start, names = batches[b]
    groups = scenes.load(names)
    batch = scene_batch(groups, with_gt, size, lookback=track_cfg.max_age + 1, first=start,
                        scene_mode=mode == 'scene')
    if extras is not None:
      batch = batch.replace(extra=extras(padded(groups, size)) if callable(extras)
                            else extras[b])
    light_groups = [[light(seq) for seq in g] for g in groups]
    return jax.device_put(batch), light_groups, time.perf_counter() - t0

  host_s = wait_s = 0.0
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
        compiled = tracker.lower(detect_fn, params, batch, track_cfg, return_detections=True,
                                 **static).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
      _, (out, dets) = compiled(params, batch, track_cfg)
      out, dets = jax.device_get((out, dets))
      if mode == 'scene':   # Detections [S,T,C,K] -> [S,C,T,K], as camera mode records them
        dets = jax.tree.map(lambda x: np.swapaxes(x, 1, 2), dets)
      run_s += time.perf_counter() - t0
      results.append((groups, out, dets))
  return results, dict(compile_s=compile_s, track_s=run_s, batch_host_s=host_s,
                       batch_host_hidden_s=max(host_s - wait_s, 0.0))


def file_extras(results: dict, cfg) -> Callable[[list], types.Detections]:
  """A detections file as track_split's extras: scene groups -> Detections [S,C,T,K], K sized
  from the file (cfg.decode.K, or the most boxes of any of its samples when that is more)."""
  image_wh = (cfg.data.image_w, cfg.data.image_h)
  k = max(int(cfg.decode.K), max((len(v) for v in results.values()), default=0))
  one = lambda seq: file_detections.sequence_detections(
      results, seq.frames, seq.sample_tokens, image_wh, k)
  return lambda groups: _stack([_stack([one(seq) for seq in group]) for group in groups])


# ----------------------------------------------------------------------------- capacities
# Every fixed-size buffer that `cftrack track` can fill: what it holds, and its config key
# (camera_tracking.CAPACITY for the tracker's; the reader's radar buffer, pipeline.SequenceData.lost).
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


def network_share(cfg, variables, seqs, reps: int = 1) -> dict:
  """ms/frame of the network forward (incl. fusion) and of the fusion alone, on the split's
  first sequence's frames batched (the same shapes the scan runs per frame)."""
  frames = jax.tree.map(jnp.asarray, seqs[0].frames)
  pre_hm = inference.zero_pre_hm(frames)
  forward = inference.forward_only(cfg)
  out = jax.block_until_ready(forward(variables, frames, pre_hm))
  t0 = time.perf_counter()
  for _ in range(reps):
    out = jax.block_until_ready(forward(variables, frames, pre_hm))
  net_ms = (time.perf_counter() - t0) / reps / frames.valid.shape[0] * 1e3
  primary = {k: v for k, v in out.items() if k != 'pc_hm'}
  fuse = jax.jit(lambda p, c, t, o: fusion.fusion_pc_hm(p, c, t, cfg, outputs=o))
  args = (frames.pc_dep, frames.calib, frames.trans_output, primary)
  jax.block_until_ready(fuse(*args))
  t0 = time.perf_counter()
  for _ in range(reps):
    jax.block_until_ready(fuse(*args))
  fusion_ms = (time.perf_counter() - t0) / reps / frames.valid.shape[0] * 1e3
  return dict(network_ms_per_frame=net_ms, fusion_ms_per_frame=fusion_ms)


def _as_frame_output(dets: types.Detections) -> camera_tracking.FrameOutput:
  """Detections [T,K] as a FrameOutput (track id 0), the record export.sequence_boxes reads."""
  zeros = np.zeros_like(dets.cls)
  return camera_tracking.FrameOutput(
      id=zeros, score=dets.score, cls=dets.cls, location=dets.location, dim=dets.dim,
      rot_y=dets.rot_y, velocity=dets.velocity, attribute=dets.attribute, center=dets.center,
      bbox=dets.bbox, age=zeros, valid=dets.valid, lost=camera_tracking.Lost.zeros())


def save_detections(path, batches) -> None:
  """Writes the recorded Detections of each scene batch ([S,C,T,K] leaves) to one .npz."""
  arrays = {f'{b}/{f.name}': np.asarray(getattr(dets, f.name))
            for b, dets in enumerate(batches) for f in dataclasses.fields(types.Detections)}
  np.savez_compressed(path, **arrays)


def load_detections(path) -> list[types.Detections]:
  """The inverse of save_detections."""
  with np.load(path) as z:
    by_batch: dict[int, dict] = {}
    for key in z.files:
      b, name = key.split('/', 1)
      by_batch.setdefault(int(b), {})[name] = z[key]
  return [types.Detections(**by_batch[b]) for b in sorted(by_batch)]


def results_dicts(results, seqs, kinds=('tracking', 'detection'), cut: dict | None = None
                  ) -> dict[str, dict]:
  """{kind: the nuScenes results dict} of a tracked split (track_split's results), in memory:
  'tracking' the tracks, 'detection' every frame's detections; every sample of the split is
  present (export.results_dict). cut, when given, gets {kind: {token: boxes beyond the 500 of
  a sample}}."""
  all_tokens = dict.fromkeys(tok for s in seqs for tok in s.sample_tokens)
  per_kind = {k: [] for k in kinds}
  padded_tokens = lambda seq: seq.sample_tokens + [None] * (seq.frames.valid.shape[0]
                                                            - seq.num_frames)
  for groups, out, dets in results:
    world = isinstance(out, scene_tracking.WorldOutput)
    for s, group in enumerate(groups):
      if world and 'tracking' in kinds:   # one box per object and sample, global already
        per_kind['tracking'].append(export.world_sequence_boxes(
            jax.tree.map(lambda x, s=s: x[s], out), padded_tokens(group[0]), 'tracking'))
      for c, seq in enumerate(group):
        pick = lambda x, s=s, c=c: x[s, c]
        sources = {'detection': _as_frame_output(jax.tree.map(pick, dets))}
        if not world:
          sources['tracking'] = jax.tree.map(pick, out)
        for kind in set(kinds) & set(sources):
          per_kind[kind].append(export.sequence_boxes(
              sources[kind], seq.frames.cam_to_ego, seq.frames.ego_to_global,
              padded_tokens(seq), kind))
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


def detector(cfg, scenes: SplitScenes, checkpoint: str | None, detections: str | None,
             noise: str, step: int | None = None):
  """(cfg, detect_fn, detector_params, extras) of the detections source of `cftrack track`.

  detector_params is detect_fn's first argument: the network's variables (--checkpoint; cfg
  then carries the run's learned association weights), a gt_detections.Noise (--detections
  gt), or None (a detections file, whose Detections per scene batch are the extras). step: the
  checkpoint's step to use (default: its latest).
  """
  if checkpoint:
    cfg, variables = use_learned_weights(cfg, load_variables(checkpoint, step))
    return cfg, inference.make_detect_fn(cfg), variables, None
  if detections == 'gt':
    return cfg, gt_detections.detect, gt_detections.Noise.parse(noise), None
  results = file_detections.check_tokens(file_detections.load_results(detections),
                                         scenes.tokens, detections)
  return cfg, file_detections.replay, None, file_extras(results, cfg)


def track(cfg, out_dir, checkpoint: str | None = None, detections: str | None = None,
          noise: str = '', split: str = 'mini_val', scenes_per_batch: int = 4,
          source=None, nusc=None, step: int | None = None) -> dict:
  """Tracks `split`, writes results, recorded detections and timing into out_dir.

  source: a cache or dataroot to read the frames from (default: the config's cache); nusc: a
  loaded NuScenes of cfg.dataroot, used by --detections gt (default: loaded here); step: the
  checkpoint's step (default: its latest).
  Returns timing.json's content.
  """
  if (checkpoint is None) == (detections is None):
    raise TrackError('give exactly one of --checkpoint W and --detections gt|FILE.json')
  out_dir = pathlib.Path(out_dir)
  t0 = time.perf_counter()
  scenes = split_scenes(cfg, split, source, with_gt=detections == 'gt', nusc=nusc)
  load_s = time.perf_counter() - t0
  cfg, detect_fn, detector_params, extras = detector(cfg, scenes, checkpoint, detections, noise,
                                                     step)
  results, timing = track_split(cfg, scenes, detect_fn, detector_params, scenes_per_batch,
                                with_gt=detections == 'gt', extras=extras)
  seqs = [seq for groups, _, _ in results for group in groups for seq in group]
  t0 = time.perf_counter()
  out_dir.mkdir(parents=True, exist_ok=True)   # only now: a run that fails leaves nothing
  cut = {}
  write_results(results, seqs, out_dir, cut=cut)
  save_detections(out_dir / 'detections.npz', [d for _, _, d in results])
  lost = lost_per_scene(results, cut, radar=bool(checkpoint))   # only a network reads radar
  lost_total = {name: sum(c[name] for c in lost.values()) for name in CAPACITIES}
  (out_dir / 'run.json').write_text(json.dumps(dict(
      config=cfg.to_dict(), checkpoint=checkpoint, detections=detections, noise=noise,
      split=split, scenes_per_batch=scenes_per_batch, scenes=scenes.names, lost=lost_total,
      lost_per_scene=lost), indent=1, default=list) + '\n')
  for line in capacity_warnings(lost, cfg):
    print(f'cftrack track: {line}', file=sys.stderr)
  io_s = load_s + time.perf_counter() - t0
  num_frames = sum(s.num_frames for s in seqs)
  per_frame = lambda sec: sec / max(num_frames, 1) * 1e3
  timing = dict(
      frames=num_frames, sequences=len(seqs),
      padded_frames=sum(int(np.prod(d.valid.shape[:3])) for _, _, d in results),
      compile_s=timing['compile_s'], track_ms_per_frame=per_frame(timing['track_s']),
      host_io_ms_per_frame=per_frame(io_s + timing['batch_host_s']),
      host_hidden_ms_per_frame=per_frame(timing['batch_host_hidden_s']),
      device=str(jax.devices()[0]), lost=lost_total, lost_per_scene=lost)
  if checkpoint:
    timing.update(network_share(cfg, detector_params, scenes.load(scenes.names[:1])[0]))
    timing['association_ms_per_frame'] = max(
        timing['track_ms_per_frame'] - timing['network_ms_per_frame'], 0.0)
  else:
    timing.update(network_ms_per_frame=0.0, fusion_ms_per_frame=0.0,
                  association_ms_per_frame=timing['track_ms_per_frame'])
  (out_dir / 'timing.json').write_text(json.dumps(timing, indent=1) + '\n')
  return timing


def run(args: argparse.Namespace) -> int:
  """`cftrack track` (flags in cftrack_jax/cli/track.py)."""
  try:
    cfg = run_config(args.checkpoint, args.config, args.overrides, args.dataroot, args.version)
    timing = track(cfg, args.out, args.checkpoint, args.detections, args.noise, args.split,
                   args.scenes_per_batch, step=args.step)
  except (TrackError, config_util.ConfigError, ckpt_lib.CheckpointError, ValueError) as e:
    if getattr(args, 'debug', False):
      raise
    print(f'cftrack track: error: {e}', file=sys.stderr)
    return 2
  print(json.dumps({k: v for k, v in timing.items() if k != 'lost_per_scene'}, indent=1))
  print(f'cftrack track: wrote {args.out}/tracking_results.json, detection_results.json, '
        'timing.json')
  return 0
