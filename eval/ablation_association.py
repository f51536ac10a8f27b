"""Association ablation on perturbed ground truth: which cost terms buy AMOTA / fewer id switches.

Ground-truth boxes of each (scene, camera) sequence (data.nuscenes_reader) go through
gt_detections (noise) -> tracking.track_scenes (one jitted scan per sequence, vmapped) ->
export -> the devkit's TrackingEval, once per cost variant:

  pixel           alpha only (CenterTrack's greedy)
  pixel_depth     + beta * depth^2
  pixel_velocity  + delta * velocity^2
  full            all three
  hungarian       the full cost, optimal assignment instead of greedy

Evaluation is restricted to what the cameras were given: the devkit's ground truth is cut to
the (sample, instance) pairs fed to the tracker before the devkit builds (and interpolates) its
tracks (`evaluate_tracking(restrict=...)`), because the fixtures hold fewer cameras than the 360
degree annotations cover (the real fixture has CAM_FRONT only). Ground-truth boxes without lidar
or radar points, which the devkit drops from its ground truth, are not fed either.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
from typing import Mapping, Sequence

import jax
import numpy as np

from cftrack_jax import export
from cftrack_jax import gt_detections
from cftrack_jax import tracking
from cftrack_jax.data import nuscenes_reader

# name -> (beta, delta, matcher) on top of alpha = 1 (weights in px^-2, m^-2, (m/s)^-2).
VARIANTS = {
    'pixel': (0.0, 0.0, 'greedy'),
    'pixel_depth': (25.0, 0.0, 'greedy'),
    'pixel_velocity': (0.0, 25.0, 'greedy'),
    'full': (25.0, 25.0, 'greedy'),
    'hungarian': (25.0, 25.0, 'hungarian'),
}


def load_sequences(nusc, cameras: Sequence[str], scene_names=None, max_objs: int = 64):
  """[(SequenceInfo, [SampleRecord])] with the boxes the devkit would evaluate.

  Boxes of annotations with no lidar and no radar point are masked out (the devkit's
  filter_eval_boxes removes them from the ground truth).
  """
  reader = nuscenes_reader.Reader(nusc, nuscenes_reader.ReaderOptions(max_objs=max_objs, max_pc=8))
  out = []
  for seq in reader.sequences(cameras, scene_names):
    inv = {v: k for k, v in reader._track_ids(seq.scene_name).items()}  # pylint: disable=protected-access
    records = []
    for rec in reader.read_sequence(seq):
      anns = {}
      for tok in nusc.get('sample', rec.sample_token)['anns']:
        a = nusc.get('sample_annotation', tok)
        anns[a['instance_token']] = a['num_lidar_pts'] + a['num_radar_pts']
      b = rec.boxes
      pts = np.array([anns.get(inv.get(int(t)), 0) for t in b.track_id])
      rec.boxes = b.replace(mask=b.mask & (pts > 0))
      records.append(rec)
    out.append((seq, records))
  return out


def fed_pairs(sequences, instance_of) -> set[tuple[str, str]]:
  """(sample_token, instance_token) of every box given to the tracker."""
  pairs = set()
  for seq, records in sequences:
    inv = instance_of(seq.scene_name)
    for rec in records:
      for tid in rec.boxes.track_id[rec.boxes.mask]:
        pairs.add((rec.sample_token, inv[int(tid)]))
  return pairs


def track_sequences(sequences, cfg_track: tracking.TrackConfig, noise: gt_detections.Noise,
                    input_hw=(128, 224), cameras: Sequence[str] = (), lookback: int = 3):
  """Runs every sequence through track_scenes_jit; returns per-sequence FrameOutput (NumPy)."""
  t = max(len(r) for _, r in sequences)
  scenes = []
  for n, (seq, records) in enumerate(sequences):
    cam = list(cameras).index(seq.camera) if seq.camera in cameras else 0
    scenes.append(gt_detections.gt_scene(records, input_hw, num_frames=t,
                                         id_base=int(tracking.camera_id_base(cam)),
                                         index_base=n * 100_000, lookback=lookback))
  batch = jax.tree.map(lambda *xs: np.stack(xs)[:, None], *scenes)     # [S, C=1, ...]
  _, out = tracking.track_scenes_jit(gt_detections.detect, noise, batch, cfg_track)
  out = jax.device_get(out)
  return [jax.tree.map(lambda x, i=i: x[i, 0], out) for i in range(len(scenes))]


def tracking_results(sequences, outputs, all_sample_tokens) -> dict:
  """The nuScenes tracking results dict of the tracked sequences."""
  per_seq = []
  for (_, records), out in zip(sequences, outputs):
    t = len(records)
    cut = jax.tree.map(lambda x: x[:t], out)
    per_seq.append(export.sequence_boxes(
        cut, np.stack([r.cam_to_ego for r in records]),
        np.stack([r.ego_to_global for r in records]), [r.sample_token for r in records]))
  return export.results_dict(per_seq, all_sample_tokens)


def evaluate_tracking(results: dict, dataroot, version: str, eval_set: str, out_dir,
                      restrict: set | None = None, nusc=None) -> dict:
  """The devkit's TrackingEval (tracking_nips_2019) on a results dict: its serialised metrics.

  restrict: (sample_token, instance_token) pairs. The ground truth is then rebuilt with the
  devkit's own steps (load_gt, add_center_dist, filter_eval_boxes) keeping only these pairs
  before `create_tracks`, so that the devkit's interpolation over gaps sees the same ground
  truth as the tracker did (see the module docstring). nusc: a NuScenes of dataroot (optional).
  """
  from nuscenes.eval.common.config import config_factory  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.common.data_classes import EvalBoxes  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes, load_gt  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.tracking.data_classes import TrackingBox  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.tracking.evaluate import TrackingEval  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.tracking.loaders import create_tracks  # pylint: disable=g-import-not-at-top
  os.makedirs(out_dir, exist_ok=True)
  path = os.path.join(out_dir, 'tracking_results.json')
  export.write_results(path, results)
  cfg = config_factory('tracking_nips_2019')
  with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    ev = TrackingEval(cfg, path, eval_set, str(out_dir), version, str(dataroot), verbose=False)
    if restrict is not None:
      if nusc is None:
        from nuscenes.nuscenes import NuScenes  # pylint: disable=g-import-not-at-top
        nusc = NuScenes(version, str(dataroot), verbose=False)
      gt = load_gt(nusc, eval_set, TrackingBox, verbose=False)
      gt = filter_eval_boxes(nusc, add_center_dist(nusc, gt), cfg.class_range, verbose=False)
      kept = EvalBoxes()
      for token in gt.sample_tokens:
        kept.add_boxes(token, [b for b in gt[token] if (token, b.tracking_id) in restrict])
      ev.tracks_gt = create_tracks(kept, nusc, eval_set, gt=True)
    metrics, _ = ev.evaluate()
  return metrics.serialize()


def ablation(nusc, dataroot, version: str, eval_set: str, cameras: Sequence[str], out_dir,
             noise: Mapping[str, float], variants: Mapping[str, tuple] = VARIANTS,
             base: Mapping | None = None, scene_names=None) -> dict:
  """AMOTA / IDS / MOTA per association variant on perturbed ground truth of one dataset."""
  from nuscenes.utils.splits import create_splits_scenes  # pylint: disable=g-import-not-at-top
  split = set(create_splits_scenes()[eval_set])
  seqs = load_sequences(nusc, cameras, sorted(split) if scene_names is None else scene_names)
  reader = nuscenes_reader.Reader(nusc)
  restrict = fed_pairs(seqs, lambda s: {v: k for k, v in reader._track_ids(s).items()})  # pylint: disable=protected-access
  tokens = [s['token'] for s in nusc.sample
            if nusc.get('scene', s['scene_token'])['name'] in split]
  kw = dict(num_slots=96, max_age=2, propagate=True, new_thresh=0.3, track_thresh=0.1)
  kw.update(base or {})
  nz = gt_detections.Noise.create(**noise)
  report = {}
  for name, (beta, delta, matcher) in variants.items():
    cfg = tracking.TrackConfig.from_config({}, beta=beta, delta=delta, matcher=matcher, **kw)
    outs = track_sequences(seqs, cfg, nz, cameras=cameras)
    res = tracking_results(seqs, outs, tokens)
    m = evaluate_tracking(res, dataroot, version, eval_set, os.path.join(out_dir, name), restrict,
                          nusc=nusc)
    report[name] = {k: m[k] for k in ('amota', 'amotp', 'mota', 'ids', 'frag', 'recall')}
  return report


def main(argv=None) -> int:
  """python -m eval.ablation_association [--real ROOT] [--synth ROOT] [--json FILE]"""
  import argparse  # pylint: disable=g-import-not-at-top
  from nuscenes.nuscenes import NuScenes  # pylint: disable=g-import-not-at-top
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument('--root', action='append', required=True, help='a nuScenes-layout dataroot')
  p.add_argument('--version', default='v1.0-mini')
  p.add_argument('--split', default='mini_val')
  p.add_argument('--noise', default='center_px=4,depth_m=1,velocity_mps=0.5,drop=0.1,fp=1')
  p.add_argument('--json', default='')
  args = p.parse_args(argv)
  noise = {k: v for k, v in
           ((kv.split('=')[0], float(kv.split('=')[1])) for kv in args.noise.split(',') if kv)}
  all_reports = {}
  for root in args.root:
    nusc = NuScenes(args.version, root, verbose=False)
    cams = sorted({sd['channel'] for sd in nusc.sample_data if sd['channel'].startswith('CAM')})
    with tempfile.TemporaryDirectory() as tmp:
      all_reports[root] = ablation(nusc, root, args.version, args.split, cams, tmp, noise)
  text = json.dumps(all_reports, indent=1)
  print(text)
  if args.json:
    with open(args.json, 'w') as f:
      f.write(text)
  return 0


if __name__ == '__main__':
  raise SystemExit(main())
