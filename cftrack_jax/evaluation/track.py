"""`cftrack track`: the scanned tracker over every scene of a split, exported for the devkit.

    cftrack track (--checkpoint W | --detections gt) [--noise k=v,...] --dataroot D --version V
                  --split S --out R [--config configs/X.py] [--config.key=value ...]

The split is read, batched and tracked by cftrack_jax/tracking/split.py (`track_split`: every
(scene, camera) sequence padded to the split's longest length T, the scenes stacked [S, C, T] in
groups of `--scenes-per-batch`, each group ONE call of the jitted, vmapped tracker,
tracking/tracker.py's `track_scenes` in cfg.track.mode: 'camera', one tracker per (scene,
camera), or 'scene', one world-frame tracker per scene over all its cameras, the paper config's
default). This module is the command: its config, its detector (a checkpoint's network, the
perturbed ground truth or a detections file) and the run folder it writes:

  R/tracking_results.json   nuScenes tracking submission (7 classes, ids unique per scene)
  R/detection_results.json  nuScenes detection submission (10 classes, the per-frame detections)
  R/timing.json             ms/frame: network, fusion, association (+ decode and state update),
                            host I/O and the part of it hidden behind the device (the next
                            scene batch is made while the device runs the current one), and
                            the compile time

`--detections gt` replays the ground truth that the devkit evaluates (split.annotated_boxes): the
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
import json
import pathlib
import sys
import time

from flax import traverse_util
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from cftrack_jax.configs import synthetic_small
from cftrack_jax.core import config_util
from cftrack_jax.detections import file as file_detections
from cftrack_jax.detections import gt as gt_detections
from cftrack_jax.model import fusion
from cftrack_jax.model import inference
from cftrack_jax.tracking import association_loss
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import split as split_lib
from cftrack_jax.tracking import tracker
from cftrack_jax.training import checkpoint as ckpt_lib


# ----------------------------------------------------------------------------- inputs
def run_config(checkpoint: str | None, config_path: str | None, overrides, dataroot: str,
               version: str) -> ml_collections.ConfigDict:
  """The checkpoint's resolved config (W/config.json), else the config file, + overrides.

  A checkpoint's cache_dir is kept only when it tracks the dataset it was trained on.
  """
  if checkpoint:
    path = pathlib.Path(checkpoint) / 'config.json'
    if not path.exists():
      raise tracker.TrackError(f'--checkpoint {checkpoint}: no config.json (is it a cftrack train '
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


def file_extras(results: dict, cfg) -> split_lib.Extras:
  """A detections file as track_split's extras: (scene groups, first) -> Detections [S,C,T,K],
  K sized from the file (cfg.decode.K, or the most boxes of any of its samples when that is
  more)."""
  image_wh = (cfg.data.image_w, cfg.data.image_h)
  k = max(int(cfg.decode.K), max((len(v) for v in results.values()), default=0))
  one = lambda seq: file_detections.sequence_detections(
      results, seq.frames, seq.sample_tokens, image_wh, k)
  return lambda groups, first: split_lib.stack([split_lib.stack([one(seq) for seq in group])
                                                for group in groups])


def detector(cfg, scenes: split_lib.SplitScenes, checkpoint: str | None, detections: str | None,
             noise: str, step: int | None = None):
  """(cfg, detect_fn, detector_params, extras) of the detections source of `cftrack track`.

  detector_params is detect_fn's first argument: the network's variables (--checkpoint; cfg
  then carries the run's learned association weights), a gt_detections.Noise (--detections
  gt; the extras: the ground truth's inputs, each object's last sighting max_age + 1 frames
  back), or None (a detections file, whose Detections per scene batch are the extras). step:
  the checkpoint's step to use (default: its latest).
  """
  if checkpoint:
    cfg, variables = use_learned_weights(cfg, load_variables(checkpoint, step))
    return cfg, inference.make_detect_fn(cfg), variables, None
  if detections == 'gt':
    lookback = camera_tracking.TrackConfig.from_config(cfg.track).max_age + 1
    extras = gt_detections.split_extras(lookback, tracker.mode_of(cfg.track) == 'scene')
    return cfg, gt_detections.detect, gt_detections.Noise.parse(noise), extras
  results = file_detections.check_tokens(file_detections.load_results(detections),
                                         scenes.tokens, detections)
  return cfg, file_detections.replay, None, file_extras(results, cfg)


# ----------------------------------------------------------------------------- the command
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
    raise tracker.TrackError('give exactly one of --checkpoint W and --detections gt|FILE.json')
  out_dir = pathlib.Path(out_dir)
  t0 = time.perf_counter()
  scenes = split_lib.split_scenes(cfg, split, source, with_gt=detections == 'gt', nusc=nusc)
  load_s = time.perf_counter() - t0
  cfg, detect_fn, detector_params, extras = detector(cfg, scenes, checkpoint, detections, noise,
                                                     step)
  created = not out_dir.exists()
  out_dir.mkdir(parents=True, exist_ok=True)
  try:   # each batch exported as it ends (memory: one batch's outputs, whatever the split)
    with split_lib.SplitWriter(out_dir, radar=bool(checkpoint)) as written:   # radar: a network
      _, timing = split_lib.track_split(cfg, scenes, detect_fn, detector_params,
                                        scenes_per_batch, extras=extras, on_batch=written.add)
  except BaseException:
    if created and not any(out_dir.iterdir()):
      out_dir.rmdir()   # a run that fails leaves nothing (and an earlier run's files as they were)
    raise
  t0 = time.perf_counter()
  lost = written.lost_per_scene
  lost_total = {name: sum(c[name] for c in lost.values()) for name in split_lib.CAPACITIES}
  (out_dir / 'run.json').write_text(json.dumps(dict(
      config=cfg.to_dict(), checkpoint=checkpoint, detections=detections, noise=noise,
      split=split, scenes_per_batch=scenes_per_batch, scenes=scenes.names, lost=lost_total,
      lost_per_scene=lost), indent=1, default=list) + '\n')
  for line in split_lib.capacity_warnings(lost, cfg):
    print(f'cftrack track: {line}', file=sys.stderr)
  io_s = load_s + time.perf_counter() - t0
  per_frame = lambda sec: sec / max(written.frames, 1) * 1e3
  timing = dict(
      frames=written.frames, sequences=written.sequences, padded_frames=written.padded_frames,
      compile_s=timing['compile_s'], track_ms_per_frame=per_frame(timing['track_s']),
      host_io_ms_per_frame=per_frame(io_s + timing['batch_host_s'] + timing['export_s']),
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
  except (tracker.TrackError, config_util.ConfigError, ckpt_lib.CheckpointError, ValueError) as e:
    if getattr(args, 'debug', False):
      raise
    print(f'cftrack track: error: {e}', file=sys.stderr)
    return 2
  print(json.dumps({k: v for k, v in timing.items() if k != 'lost_per_scene'}, indent=1))
  print(f'cftrack track: wrote {args.out}/tracking_results.json, detection_results.json, '
        'timing.json')
  return 0
