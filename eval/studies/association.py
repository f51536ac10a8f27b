"""Association ablation on perturbed ground truth: which cost terms buy AMOTA / fewer id switches.

The ground truth goes through the path of `cftrack track --detections gt` (eval/track.py):
`load_split` reads each (scene, camera) sequence of the split from the dataroot,
`annotated_boxes` reads its boxes afresh without CenterFusion's occlusion filter (a choice of
training targets) and with room for every box, and `scene_batch` feeds the boxes the devkit
evaluates (gt_detections.evaluated: none without a lidar or radar point), with each object's
last sighting looked up max_age + 1 frames back (a track that coasted max_age frames is met where
it was last seen). Then gt_detections (noise) -> tracking.track_scenes (one jitted scan per
sequence, vmapped) -> `write_results` (the command's export) -> the devkit, once per cost
variant:

  pixel           alpha only (CenterTrack's greedy)
  pixel_depth     + beta * depth^2
  pixel_velocity  + delta * velocity^2
  full            all three
  hungarian       the full cost, optimal assignment instead of greedy

Evaluation is restricted to what the cameras were given: the devkit's ground truth is cut to
the (sample, instance) pairs fed to the tracker before the devkit builds (and interpolates) its
tracks (`evaluate_tracking(restrict=...)`), because the fixtures hold fewer cameras than the 360
degree annotations cover (the real fixture has CAM_FRONT only).

`--study` (issue 4, docs/association_study.md) chooses the default weights instead: a search
over beta, delta, max_age and propagate on synthetic mini_train only (AMOTA, ties by IDS), then
the variant table and a centre-noise sweep on held-out synthetic mini_val and the real fixture:

  python -m eval.studies.association --study --synth runs/synth \\
      --real ../shared/fixtures/nuscenes_real --out runs/study/study.json

The study scores with `score`: the devkit's own loading, filtering and per-class accumulation,
on ground-truth tracks built once per split (`prepare`), identical to `evaluate_tracking`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import sys
import tempfile
import time
from typing import Mapping, Sequence

import jax
import numpy as np

from configs import synthetic_small
from cftrack_jax import export
from cftrack_jax import gt_detections
from cftrack_jax import tracking
from cftrack_jax.data import nuscenes_reader
from eval import track as track_lib

# name -> (beta, delta, matcher) on top of alpha = 1 (weights in px^-2, m^-2, (m/s)^-2).
VARIANTS = {
    'pixel': (0.0, 0.0, 'greedy'),
    'pixel_depth': (25.0, 0.0, 'greedy'),
    'pixel_velocity': (0.0, 25.0, 'greedy'),
    'full': (25.0, 25.0, 'greedy'),
    'hungarian': (25.0, 25.0, 'hungarian'),
}


@dataclasses.dataclass
class EvalSet:
  """One split of one dataset, loaded once.

  cfg: the experiment config the sequences were read with (eval/track.py's inputs);
  sequences: pipeline.SequenceData with the `annotated_boxes`; groups: them per scene
  (track_lib.group_scenes); restrict: the (sample, instance) pairs fed to the tracker; tracks_gt:
  the devkit's ground-truth tracks restricted to them (`evaluate_tracking(restrict=...)`), built
  once so that each tracker run costs only its own predictions' conversion and accumulation.
  """
  name: str
  nusc: object
  eval_set: str
  cfg: object
  sequences: list
  groups: list
  restrict: set
  tracks_gt: dict
  scenes: dict = dataclasses.field(default_factory=dict)   # lookback -> scene_batch (memo)

  @property
  def cameras(self) -> tuple:
    return tuple(self.cfg.data.cameras)


def data_config(nusc, cameras: Sequence[str]):
  """`cftrack track`'s default config (configs/synthetic_small.py) on nusc's dataroot, cameras."""
  cfg = synthetic_small.get_config()
  cfg.dataroot, cfg.version = str(nusc.dataroot), str(nusc.version)
  cfg.data.cameras = tuple(cameras)
  return cfg


def fed_pairs(sequences, instance_of) -> set[tuple[str, str]]:
  """(sample_token, instance_token) of every box given to the tracker (the `evaluated` boxes
  of pipeline.SequenceData); instance_of(scene_name): {track_id: instance_token}."""
  pairs = set()
  for seq in sequences:
    inv = instance_of(seq.scene_name)
    boxes = gt_detections.evaluated(seq.boxes)
    for f, token in enumerate(seq.sample_tokens):
      pairs.update((token, inv[int(t)]) for t in boxes.track_id[f][boxes.mask[f]])
  return pairs


def prepare(name: str, nusc, eval_set: str, cameras: Sequence[str] | None = None,
            cfg=None) -> EvalSet:
  """Loads the sequences of `eval_set` present in nusc as `cftrack track --detections gt` does
  (track_lib.load_split from the dataroot, then track_lib.annotated_boxes) and the restricted
  devkit ground truth. cameras: default every camera channel of nusc; cfg: default
  `data_config(nusc, cameras)`."""
  from nuscenes.eval.common.config import config_factory  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.common.data_classes import EvalBoxes  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes, load_gt  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.tracking.data_classes import TrackingBox  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.tracking.loaders import create_tracks  # pylint: disable=g-import-not-at-top
  from nuscenes.utils.splits import create_splits_scenes  # pylint: disable=g-import-not-at-top
  if cameras is None:
    cameras = sorted({sd['channel'] for sd in nusc.sample_data if sd['channel'].startswith('CAM')})
  split = set(create_splits_scenes()[eval_set])
  if not split & {s['name'] for s in nusc.scene}:
    raise ValueError(f'{nusc.dataroot}: scene.name: no scene of split {eval_set!r} in the dataset')
  cfg = data_config(nusc, cameras) if cfg is None else cfg
  with contextlib.redirect_stdout(io.StringIO()):
    seqs = track_lib.load_split(cfg, eval_set, source=cfg.dataroot)
  seqs = track_lib.annotated_boxes(cfg, seqs, nusc)
  reader = nuscenes_reader.Reader(nusc)
  restrict = fed_pairs(seqs, lambda s: {v: k for k, v in reader.track_ids(s).items()})
  dcfg = config_factory('tracking_nips_2019')
  with contextlib.redirect_stdout(io.StringIO()):
    gt = load_gt(nusc, eval_set, TrackingBox, verbose=False)
    gt = filter_eval_boxes(nusc, add_center_dist(nusc, gt), dcfg.class_range, verbose=False)
    kept = EvalBoxes()
    for token in gt.sample_tokens:
      kept.add_boxes(token, [b for b in gt[token] if (token, b.tracking_id) in restrict])
    tracks_gt = create_tracks(kept, nusc, eval_set, gt=True)
  groups = track_lib.group_scenes(seqs, tuple(cfg.data.cameras))
  return EvalSet(name, nusc, eval_set, cfg, seqs, groups, restrict, tracks_gt)


def track_results(es: EvalSet, cfg_track: tracking.TrackConfig,
                  noise: gt_detections.Noise) -> dict:
  """The nuScenes tracking results dict of `es` tracked on perturbed ground truth.

  track_lib.track_split's steps with all scenes in one batch: scene_batch (the gt inputs, look-back
  max_age + 1), the jitted scan (tracking.track_scenes_jit, compiled once per static config, not
  once per call), then the command's write_results, read back.
  """
  lookback = int(cfg_track.max_age) + 1
  if lookback not in es.scenes:
    es.scenes[lookback] = track_lib.scene_batch(es.groups, True, len(es.groups), lookback)
  _, (out, dets) = tracking.track_scenes_jit(gt_detections.detect, noise, es.scenes[lookback],
                                             cfg_track, return_detections=True)
  out, dets = jax.device_get((out, dets))
  with tempfile.TemporaryDirectory() as tmp:
    track_lib.write_results([(es.groups, out, dets)], es.sequences, tmp, kinds=('tracking',))
    with open(os.path.join(tmp, 'tracking_results.json')) as f:
      return json.load(f)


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
        nusc = nuscenes_reader.load_nuscenes(version, dataroot)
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
             base: Mapping | None = None) -> dict:
  """AMOTA / IDS / MOTA per association variant on perturbed ground truth of one dataset."""
  es = prepare(eval_set, nusc, eval_set, cameras)
  kw = dict(num_slots=96, max_age=2, propagate=True, new_thresh=0.3, track_thresh=0.1)
  kw.update(base or {})
  nz = gt_detections.Noise.create(**noise)
  report = {}
  for name, (beta, delta, matcher) in variants.items():
    cfg = tracking.TrackConfig.from_config({}, beta=beta, delta=delta, matcher=matcher, **kw)
    m = evaluate_tracking(track_results(es, cfg, nz), dataroot, version, eval_set,
                          os.path.join(out_dir, name), es.restrict, nusc=nusc)
    report[name] = {k: m[k] for k in ('amota', 'amotp', 'mota', 'ids', 'frag', 'recall')}
  return report


# ------------------------------------------------------------------------------------ study
# The study of issue 4: the default weights are chosen on synthetic mini_train only, then
# reported on held-out synthetic mini_val and on the real fixture (docs/association_study.md).

# A trained CenterTrack-style detector's errors on nuScenes, roughly: centre ~8 px at 1600x900,
# depth ~1.5 m, velocity ~0.5 m/s, ~10% missed, ~1 false box per frame.
STUDY_NOISE = dict(center_px=8.0, depth_m=1.5, velocity_mps=0.5, drop=0.1, fp=1.0)
STUDY_SEEDS = (0, 1)          # the held-out tables
STUDY_SEARCH_SEEDS = (0,)      # the search (each devkit evaluation of mini_train: ~25 CPU-s)
STUDY_BETAS = (0.0, 1.0, 4.0, 16.0, 64.0, 256.0)
STUDY_DELTAS = (0.0, 1.0, 4.0, 16.0, 64.0)
STUDY_AGES = (0, 1, 2)
STUDY_CENTER_PX = (4.0, 8.0, 16.0, 32.0)
STUDY_BASE = dict(num_slots=96, new_thresh=0.3, track_thresh=0.1, gate='area', alpha=1.0)
AMOTA_TIE = 1e-3   # AMOTA differences below this (mean over seeds) count as ties


def score(es: EvalSet, results: dict) -> dict:
  """The devkit's tracking metrics (serialised TrackingMetrics) of a results dict on `es`.

  The same steps as TrackingEval (load_prediction's box parsing, add_center_dist,
  filter_eval_boxes, create_tracks, TrackingEvaluation.accumulate per class, then the devkit's
  aggregation as eval.evaluate.aggregate_tracking), minus re-reading the dataset each run.
  """
  from nuscenes.eval.common.config import config_factory  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.common.data_classes import EvalBoxes  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.tracking.algo import TrackingEvaluation  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.tracking.data_classes import TrackingBox, TrackingMetricData, TrackingMetricDataList  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.tracking.loaders import create_tracks  # pylint: disable=g-import-not-at-top
  import sklearn  # pylint: disable=g-import-not-at-top
  from eval import evaluate as evaluate_lib  # pylint: disable=g-import-not-at-top
  cfg = config_factory('tracking_nips_2019')
  # The devkit calls sklearn's euclidean_distances once per frame and threshold; skipping its
  # argument validation (finite float arrays by construction) changes no number, only time.
  quiet = sklearn.config_context(skip_parameter_validation=True, assume_finite=True)
  with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()), quiet:
    pred = EvalBoxes.deserialize(results['results'], TrackingBox)
    pred = filter_eval_boxes(es.nusc, add_center_dist(es.nusc, pred), cfg.class_range,
                             verbose=False)
    tracks_pred = create_tracks(pred, es.nusc, es.eval_set, gt=False)
    md_list = TrackingMetricDataList()
    for name in cfg.class_names:
      md_list.set(name, TrackingEvaluation(
          es.tracks_gt, tracks_pred, name, cfg.dist_fcn_callable, cfg.dist_th_tp, cfg.min_recall,
          num_thresholds=TrackingMetricData.nelem, metric_worst=cfg.metric_worst,
          verbose=False).accumulate())
    return evaluate_lib.aggregate_tracking(cfg, md_list).serialize()


_RUNS: dict = {}   # (split, noise, seeds, overrides) -> run_config's result: no run twice
_CACHE_PATH = ''   # where run_study keeps _RUNS (--cache): a rerun evaluates only new rows


def run_config(es: EvalSet, seeds: Sequence[int], noise: Mapping[str, float],
               **track_kw) -> dict:
  """Mean over noise seeds of AMOTA / IDS / MOTA / recall of one tracker config on `es`.

  Memoised per process: the study's tables share rows (e.g. the chosen config appears in the
  search, the variant table and the noise sweep), and each devkit evaluation costs seconds.
  """
  kw = dict(track_kw)
  if int(kw.get('max_age', 0)) == 0:
    kw['propagate'] = False   # nothing coasts: propagate changes nothing
  key = (es.name, tuple(sorted(noise.items())), tuple(seeds), tuple(sorted(kw.items())))
  key = json.dumps(key)
  if key in _RUNS:
    return dict(_RUNS[key])
  cfg = tracking.TrackConfig.from_config(STUDY_BASE, **kw)
  rows = []
  for seed in seeds:
    nz = gt_detections.Noise.create(**dict(noise, seed=seed))
    m = score(es, track_results(es, cfg, nz))
    rows.append({k: float(m[k]) for k in ('amota', 'mota', 'ids', 'recall')})
  mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
  mean['amota_std'] = float(np.std([r['amota'] for r in rows]))
  mean['per_seed'] = [r['amota'] for r in rows]
  _RUNS[key] = mean
  if _CACHE_PATH:
    with open(_CACHE_PATH, 'w') as f:
      json.dump(_RUNS, f)
  return dict(mean)


def _best(rows: Sequence[dict], keys: Sequence[str]) -> dict:
  """The row with the best mean AMOTA; ties (within AMOTA_TIE) go to fewer IDS, then to the
  first in grid order (the smallest weights, the shorter max_age)."""
  top = max(r['amota'] for r in rows)
  tied = [r for r in rows if r['amota'] >= top - AMOTA_TIE]
  best = min(tied, key=lambda r: r['ids'])
  return {k: best[k] for k in keys}


def grid_search(es: EvalSet, seeds: Sequence[int], noise: Mapping[str, float],
                betas=STUDY_BETAS, deltas=STUDY_DELTAS, ages=STUDY_AGES,
                propagates=(False, True), mode: str = 'coordinate', base_age: int = 1,
                base_propagate: bool = True, log=print) -> dict:
  """The search on `es` (the training split), at (base_age, base_propagate):

  mode 'full': every (beta, delta) of betas x deltas; 'coordinate': beta over betas at
  delta = deltas[0], then delta over deltas at the best beta (len(betas) + len(deltas) - 1
  runs instead of their product). Then max_age x propagate at the chosen weights.
  Returns the evaluated grid points, the coasting grid and the choice.
  """
  if mode not in ('full', 'coordinate'):
    raise ValueError(f"grid_search mode must be 'full' or 'coordinate', got {mode!r}")
  weights = []

  def point(beta, delta):
    r = run_config(es, seeds, noise, beta=beta, delta=delta, max_age=base_age,
                   propagate=base_propagate)
    weights.append(dict(beta=beta, delta=delta, **r))
    log(f'  beta={beta:g} delta={delta:g}: AMOTA {r["amota"]:.4f} IDS {r["ids"]:.1f}')

  if mode == 'full':
    for beta in betas:
      for delta in deltas:
        point(beta, delta)
  else:
    for beta in betas:
      point(beta, deltas[0])
    best_beta = _best(weights, ('beta',))['beta']
    for delta in deltas[1:]:
      point(best_beta, delta)
  chosen = _best(weights, ('beta', 'delta'))
  coasting = []
  for age in ages:
    for prop in propagates if age > 0 else (False,):
      r = run_config(es, seeds, noise, max_age=age, propagate=prop, **chosen)
      coasting.append(dict(max_age=age, propagate=prop, **r))
      log(f'  max_age={age} propagate={prop}: AMOTA {r["amota"]:.4f} IDS {r["ids"]:.1f}')
  chosen.update(_best(coasting, ('max_age', 'propagate')))
  return dict(mode=mode, weights=weights, coasting=coasting, chosen=dict(alpha=1.0, **chosen))


def matched_weights(noise: Mapping[str, float]) -> dict:
  """beta, delta that weigh each term by the inverse variance of its residual, alpha = 1.

  Per axis the pixel residual p_i + D_i - p_j holds three independent center_px errors (centre,
  displacement, the track's earlier centre), the depth residual two depth_m errors, the
  velocity residual two velocity_mps errors (docs/association_study.md).
  """
  s_p = 3.0 * noise['center_px'] ** 2
  return dict(beta=s_p / (2.0 * noise['depth_m'] ** 2),
              delta=s_p / (2.0 * noise['velocity_mps'] ** 2))


def variants_of(chosen: Mapping, noise: Mapping[str, float]) -> dict:
  """The reported rows: name -> tracker overrides, from the chosen defaults.

  '+ depth' / '+ velocity' use the chosen weight of their term, or, where the search chose 0
  for it, the noise-matched weight (`matched_weights`), so that the row still shows the term.
  """
  b, d, age, prop = chosen['beta'], chosen['delta'], chosen['max_age'], chosen['propagate']
  m = matched_weights(noise)
  b1 = b if b > 0 else round(m['beta'], 1)
  d1 = d if d > 0 else round(m['delta'], 1)
  coast = max(age, 1)   # frozen vs propagated differ only for tracks allowed to coast
  return {
      'pixel (CenterTrack)': dict(beta=0.0, delta=0.0, max_age=age, propagate=prop),
      f'+ depth (beta {b1:g})': dict(beta=b1, delta=0.0, max_age=age, propagate=prop),
      f'+ velocity (delta {d1:g})': dict(beta=0.0, delta=d1, max_age=age, propagate=prop),
      f'full, chosen (beta {b:g}, delta {d:g})': dict(beta=b, delta=d, max_age=age,
                                                      propagate=prop),
      f'full, matched (beta {m["beta"]:.0f}, delta {m["delta"]:.0f})': dict(
          beta=m['beta'], delta=m['delta'], max_age=age, propagate=prop),
      'full, chosen, hungarian': dict(beta=b, delta=d, max_age=age, propagate=prop,
                                      matcher='hungarian'),
      f'full, chosen, max_age {coast}, frozen': dict(beta=b, delta=d, max_age=coast,
                                                     propagate=False),
      f'full, chosen, max_age {coast}, propagated': dict(beta=b, delta=d, max_age=coast,
                                                         propagate=True),
  }


def study(train: EvalSet, heldout: Sequence[EvalSet], seeds=STUDY_SEEDS, noise=STUDY_NOISE,
          grid: Mapping | None = None, center_px=STUDY_CENTER_PX, search_seeds=None,
          log=print) -> dict:
  """The search on `train` (noise seeds `search_seeds`, default `seeds`), then the variant table
  and the centre-noise sweep on each of `heldout` (noise seeds `seeds`). Returns the JSON-able
  report.

  The sweep varies center_px at the other noise fixed: pixel only, the chosen full cost, and
  the full cost with the weights matched to that noise level (`matched_weights`).
  """
  t0 = time.time()
  search_seeds = tuple(seeds if search_seeds is None else search_seeds)
  log(f'grid search on {train.name} ({len(train.sequences)} sequences)')
  search = grid_search(train, search_seeds, noise, log=log, **(grid or {}))
  chosen = search['chosen']
  log(f'chosen: {chosen}')
  tables, sweeps = {}, {}
  coast = dict(max_age=chosen['max_age'], propagate=chosen['propagate'])
  for es in heldout:
    log(f'variants on {es.name}')
    tables[es.name] = {}
    for name, kw in variants_of(chosen, noise).items():
      tables[es.name][name] = r = run_config(es, seeds, noise, **kw)
      log(f'  {name}: AMOTA {r["amota"]:.4f} IDS {r["ids"]:.1f}')
    sweeps[es.name] = {}
    for c in center_px:
      nz = dict(noise, center_px=c)
      sweeps[es.name][str(c)] = row = {
          'pixel': run_config(es, seeds, nz, beta=0.0, delta=0.0, **coast),
          'full': run_config(es, seeds, nz, beta=chosen['beta'], delta=chosen['delta'],
                             **coast),
          'matched': dict(run_config(es, seeds, nz, **matched_weights(nz), **coast),
                          **matched_weights(nz))}
      log(f'  center_px {c:g}: pixel {row["pixel"]["amota"]:.4f} full {row["full"]["amota"]:.4f}'
          f' matched {row["matched"]["amota"]:.4f}')
  return dict(noise=dict(noise), seeds=list(seeds), search_seeds=list(search_seeds),
              train=train.name, grid=dict(grid or {}), search=search, chosen=chosen,
              tables=tables, center_px_sweep=sweeps, seconds=time.time() - t0)


def markdown(report: Mapping) -> str:
  """The report's tables as markdown."""
  out = []
  ch = report['chosen']
  out.append(f"Noise {report['noise']}; search seeds {report['search_seeds']}, report seeds "
             f"{report['seeds']}; chosen on {report['train']}: "
             f"alpha {ch['alpha']:g}, beta {ch['beta']:g}, delta {ch['delta']:g}, "
             f"max_age {ch['max_age']}, propagate {ch['propagate']}.\n")
  s = report['search']
  betas = sorted({r['beta'] for r in s['weights']})
  deltas = sorted({r['delta'] for r in s['weights']})
  cell = {(r['beta'], r['delta']): r for r in s['weights']}
  out.append(f"Search ({s['mode']}) on {report['train']}: AMOTA (IDS), mean over seeds; rows "
             "beta [m^-2], columns delta [(m/s)^-2]; - = not evaluated\n")
  out.append('| beta \\ delta | ' + ' | '.join(f'{d:g}' for d in deltas) + ' |')
  out.append('|---' * (len(deltas) + 1) + '|')
  for b in betas:
    out.append(f'| {b:g} | ' + ' | '.join(
        f"{cell[b, d]['amota']:.4f} ({cell[b, d]['ids']:.1f})" if (b, d) in cell else '-'
        for d in deltas) + ' |')
  out.append(f"\nCoasting on {report['train']} (chosen weights)\n")
  out.append('| max_age | propagate | AMOTA | IDS |\n|---|---|---|---|')
  for r in s['coasting']:
    out.append(f"| {r['max_age']} | {r['propagate']} | {r['amota']:.4f} | {r['ids']:.1f} |")
  for name, rows in report['tables'].items():
    out.append(f'\nVariants on {name}\n')
    out.append('| variant | AMOTA | AMOTA std | IDS | MOTA | recall |\n|---|---|---|---|---|---|')
    for v, r in rows.items():
      out.append(f"| {v} | {r['amota']:.4f} | {r['amota_std']:.4f} | {r['ids']:.1f} | "
                 f"{r['mota']:.4f} | {r['recall']:.4f} |")
  for name, rows in report['center_px_sweep'].items():
    out.append(f'\nCentre noise sweep on {name} (other noise fixed, chosen coasting): '
               'AMOTA (IDS)\n')
    out.append('| center_px | pixel | full, chosen | full, matched (beta, delta) | '
               'matched - pixel |\n|---|---|---|---|---|')
    for c, r in rows.items():
      p, f, m = r['pixel'], r['full'], r['matched']
      out.append(f"| {float(c):g} | {p['amota']:.4f} ({p['ids']:.1f}) | "
                 f"{f['amota']:.4f} ({f['ids']:.1f}) | {m['amota']:.4f} ({m['ids']:.1f}; "
                 f"{m['beta']:.0f}, {m['delta']:.0f}) | {m['amota'] - p['amota']:+.4f} |")
  return '\n'.join(out) + '\n'


def _floats(text: str) -> tuple[float, ...]:
  return tuple(float(x) for x in text.split(',') if x.strip())


def run_study(args) -> int:
  """The --study entry point: writes args.out (JSON) and args.out with .md, prints the tables."""
  noise = dict(STUDY_NOISE)
  if args.noise:
    noise = _parse_noise(args.noise)
  seeds = tuple(int(s) for s in _floats(args.seeds))
  search_seeds = tuple(int(s) for s in _floats(args.search_seeds))
  grid = dict(betas=_floats(args.betas), deltas=_floats(args.deltas),
              ages=tuple(int(a) for a in _floats(args.ages)), mode=args.grid)
  log = lambda s: print(s, file=sys.stderr, flush=True)
  global _CACHE_PATH
  if args.cache:
    _CACHE_PATH = args.cache
    if os.path.exists(args.cache):
      with open(args.cache) as f:
        _RUNS.update(json.load(f))
    os.makedirs(os.path.dirname(os.path.abspath(args.cache)), exist_ok=True)
  synth = nuscenes_reader.load_nuscenes(args.version, args.synth)
  train = prepare('synthetic mini_train', synth, 'mini_train')
  heldout = [prepare('synthetic mini_val', synth, 'mini_val')]
  if args.real:
    heldout.append(prepare('real scene-0916 (CAM_FRONT)',
                           nuscenes_reader.load_nuscenes(args.version, args.real), 'mini_val'))
  report = study(train, heldout, seeds, noise, grid, _floats(args.center_px), search_seeds,
                 log=log)
  report['command'] = 'python -m eval.studies.association ' + ' '.join(args.argv)
  text = markdown(report)
  print(text)
  if args.out:
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, 'w') as f:
      json.dump(report, f, indent=1)
    with open(os.path.splitext(args.out)[0] + '.md', 'w') as f:
      f.write(text)
  log(f'study took {report["seconds"]:.0f} s')
  return 0


def _parse_noise(text: str) -> dict:
  return {k.strip(): float(v) for k, v in
          (kv.split('=', 1) for kv in text.split(',') if kv.strip())}


def build_parser():
  """The command line: the variant ablation (--root ...) or the study (--study)."""
  import argparse  # pylint: disable=g-import-not-at-top
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument('--root', action='append', default=[], help='a nuScenes-layout dataroot')
  p.add_argument('--version', default='v1.0-mini')
  p.add_argument('--split', default='mini_val')
  p.add_argument('--noise', default='', help='k=v,... (default: the ablation\'s or the study\'s)')
  p.add_argument('--json', default='')
  s = p.add_argument_group('study (docs/association_study.md)')
  s.add_argument('--study', action='store_true',
                 help='grid search on synthetic mini_train, report on mini_val and --real')
  s.add_argument('--synth', default='runs/synth', help='synthetic dataroot (mini_train/mini_val)')
  s.add_argument('--real', default=os.path.join('..', 'shared', 'fixtures', 'nuscenes_real'),
                 help="real held-out dataroot ('' to skip)")
  s.add_argument('--out', default='runs/study/study.json')
  s.add_argument('--cache', default='',
                 help='JSON file of evaluated rows, reused by a rerun (e.g. runs/study/cache.json)')
  s.add_argument('--seeds', default=','.join(map(str, STUDY_SEEDS)),
                 help='noise seeds of the held-out tables')
  s.add_argument('--search_seeds', default=','.join(map(str, STUDY_SEARCH_SEEDS)),
                 help='noise seeds of the search on mini_train')
  s.add_argument('--grid', default='coordinate', choices=('coordinate', 'full'),
                 help='beta x delta search: coordinate (beta, then delta) or the full product')
  s.add_argument('--betas', default=','.join(f'{b:g}' for b in STUDY_BETAS))
  s.add_argument('--deltas', default=','.join(f'{d:g}' for d in STUDY_DELTAS))
  s.add_argument('--ages', default=','.join(map(str, STUDY_AGES)))
  s.add_argument('--center_px', default=','.join(f'{c:g}' for c in STUDY_CENTER_PX))
  return p


def main(argv=None) -> int:
  """python -m eval.studies.association --root ROOT [--root ...] [--json FILE] | --study ..."""
  argv = sys.argv[1:] if argv is None else list(argv)
  p = build_parser()
  args = p.parse_args(argv)
  args.argv = argv
  if args.study:
    return run_study(args)
  if not args.root:
    p.error('--root is required without --study')
  noise = _parse_noise(args.noise or 'center_px=4,depth_m=1,velocity_mps=0.5,drop=0.1,fp=1')
  all_reports = {}
  for root in args.root:
    nusc = nuscenes_reader.load_nuscenes(args.version, root)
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
