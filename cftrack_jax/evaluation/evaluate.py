"""`cftrack eval`: the nuScenes devkit's TrackingEval and DetectionEval, in-process.

A results folder R holds `tracking_results.json` and/or `detection_results.json` in the nuScenes
submission format (written by `cftrack track`). Evaluation

1. checks each file against the split (`nuscenes.validate`), so that an incomplete or malformed
   file is refused with a message naming the samples, boxes and fields at fault instead of a
   bare devkit assert;
2. runs the devkit's own evaluators, TrackingEval (config tracking_nips_2019) and DetectionEval
   (detection_cvpr_2019), on one NuScenes instance;
3. writes R/metrics.json (the layout of docs/design.md §11; NaN, e.g. the AMOTA of a class without
   ground truth, is written as null), R/summary.md (`evaluation.summary`), the devkit's plots in
   R/plots/{tracking,detection}/ and the devkit's own metrics_summary.json and
   metrics_details.json in R/devkit/{tracking,detection}/.

`evaluate_tracking` is the one way tracking is scored here (`cftrack eval`, the demo, the
association ablation and study of studies/): TrackingEval's own steps on a results file
or a results dict in memory, with the ground truth optionally cut to the (sample, instance)
pairs a tracker was given and optionally built once for many runs of one split
(`tracking_ground_truth`). Tracking is the slow part: TrackingEval.evaluate accumulates the
seven classes one after the other, each sweeping 40 score thresholds through motmetrics.
`evaluate_tracking` can run the same per-class `TrackingEvaluation.accumulate` in a process
pool instead (each worker receives only its class's boxes) and then aggregates the per-class
metric data exactly as the devkit's evaluate() does (`aggregate_tracking`), so the numbers
equal the sequential devkit run's; `processes=1` is the devkit's sequential evaluate() itself.
"""

from __future__ import annotations

import collections
from collections.abc import Collection, Mapping
from concurrent import futures
import contextlib
import dataclasses
import io
import json
import math
import multiprocessing
import os
import pathlib
import sys
import time
from typing import Any

import numpy as np
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import add_center_dist
from nuscenes.eval.common.loaders import filter_eval_boxes
from nuscenes.eval.common.loaders import get_samples_of_custom_split
from nuscenes.eval.common.loaders import load_gt
from nuscenes.eval.common.loaders import load_gt_of_sample_tokens
from nuscenes.eval.detection.data_classes import DetectionMetricDataList
from nuscenes.eval.detection.data_classes import DetectionMetrics
from nuscenes.eval.detection.evaluate import DetectionEval
from nuscenes.eval.tracking.algo import TrackingEvaluation
from nuscenes.eval.tracking.constants import AVG_METRIC_MAP
from nuscenes.eval.tracking.constants import MOT_METRIC_MAP
from nuscenes.eval.tracking.data_classes import TrackingBox
from nuscenes.eval.tracking.data_classes import TrackingConfig
from nuscenes.eval.tracking.data_classes import TrackingMetricData
from nuscenes.eval.tracking.data_classes import TrackingMetricDataList
from nuscenes.eval.tracking.data_classes import TrackingMetrics
from nuscenes.eval.tracking.evaluate import TrackingEval
from nuscenes.eval.tracking.loaders import create_tracks
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.splits import is_predefined_split
import sklearn

from cftrack_jax.data import nuscenes_reader
from cftrack_jax.evaluation import summary as summary_lib
from cftrack_jax.nuscenes import validate
from cftrack_jax.nuscenes.validate import ResultsError

TRACKING_CONFIG = 'tracking_nips_2019'
PARALLEL_MIN_SCENES = 20   # processes=None: sequential below this many scenes (mini splits)
DETECTION_CONFIG = 'detection_cvpr_2019'
RESULT_FILES = {'tracking': 'tracking_results.json', 'detection': 'detection_results.json'}
TRACKING_KEYS = ('amota', 'amotp', 'mota', 'motp', 'motar', 'recall', 'ids', 'frag')
TP_KEYS = {'mate': 'trans_err', 'mase': 'scale_err', 'maoe': 'orient_err', 'mave': 'vel_err',
           'maae': 'attr_err'}

__all__ = ['ResultsError', 'TrackingGroundTruth', 'aggregate_tracking', 'evaluate',
           'evaluate_detection', 'evaluate_tracking', 'run', 'tracking_ground_truth']


# ----------------------------------------------------------------------------- entry points
def run(args) -> int:
  """`cftrack eval --results R --dataroot D --version V --split S`: evaluate, print the tables.

  Optional attributes of `args`: `out` (default R) and `processes` (see `evaluate`).
  Returns 0, or 2 after printing why the results were refused.
  """
  out = getattr(args, 'out', None) or args.results
  try:
    evaluate(args.results, args.dataroot, args.version, args.split, out_dir=out,
             processes=getattr(args, 'processes', None))
  except ResultsError as e:
    print(f'cftrack eval: refused: {e}', file=sys.stderr)
    return 2
  print((pathlib.Path(out) / 'summary.md').read_text())
  print(f'cftrack eval: wrote {out}/metrics.json, summary.md, plots/ and devkit/')
  return 0


def evaluate(results_dir: str | os.PathLike, dataroot: str | os.PathLike, version: str,
             split: str, out_dir: str | os.PathLike | None = None, processes: int | None = None,
             *, nusc: NuScenes | None = None, render: bool = True,
             verbose: bool = False) -> dict[str, Any]:
  """Evaluates the results files in `results_dir` on `split`; returns metrics.json's content.

  Args:
    results_dir: folder with tracking_results.json and/or detection_results.json.
    dataroot, version: the nuScenes release (e.g. 'v1.0-mini') the results belong to.
    split: the devkit's eval_set: 'mini_val', 'mini_train', 'val', ... or a custom split of
      DATAROOT/VERSION/splits.json.
    out_dir: where metrics.json, summary.md, plots/ and devkit/ go (default results_dir).
    processes: worker processes for the seven tracking classes; None = one per class up to
      the CPU count on splits of PARALLEL_MIN_SCENES scenes or more, else 1; 1 = the devkit's
      sequential TrackingEval.evaluate.
    nusc: an already loaded NuScenes of (dataroot, version), to save loading it again.
    render: write the devkit's plots (PDF) under out_dir/plots/.
    verbose: let the devkit print its progress and tables.
  Returns:
    {'tracking': {...}, 'detection': {...}}, a section per results file present.
  Raises:
    ResultsError: no results file, an unknown split, or a file that is incomplete or malformed
      (before any devkit code runs).
  """
  results_dir = pathlib.Path(results_dir)
  out_dir = pathlib.Path(out_dir) if out_dir is not None else results_dir
  paths = {kind: results_dir / name for kind, name in RESULT_FILES.items()
           if (results_dir / name).is_file()}
  if not paths:
    raise ResultsError(f'{results_dir}: holds neither {" nor ".join(RESULT_FILES.values())}')
  if nusc is None:
    nusc = nuscenes_reader.load_nuscenes(version, dataroot, verbose=verbose)
  elif (nusc.version, os.path.abspath(nusc.dataroot)) != (version, os.path.abspath(dataroot)):
    raise ValueError(f'the NuScenes given is {nusc.version} at {nusc.dataroot}, not {version} '
                     f'at {dataroot}')

  tokens = validate.split_sample_tokens(nusc, split)
  configs = {'tracking': config_factory(TRACKING_CONFIG),
             'detection': config_factory(DETECTION_CONFIG)}
  for kind, path in paths.items():
    cfg = configs[kind]
    names = cfg.tracking_names if kind == 'tracking' else cfg.class_names
    validate.validate_file(path, kind, tokens, names, cfg.max_boxes_per_sample)

  metrics = {}
  if 'tracking' in paths:
    tm, _ = evaluate_tracking(paths['tracking'], nusc, split, out_dir, processes=processes,
                              render=render, verbose=verbose, config=configs['tracking'])
    metrics['tracking'] = tracking_section(tm)
  if 'detection' in paths:
    dm, _ = evaluate_detection(paths['detection'], nusc, split, out_dir, render=render,
                               verbose=verbose, config=configs['detection'])
    metrics['detection'] = detection_section(dm)

  out_dir.mkdir(parents=True, exist_ok=True)
  _write_json(out_dir / 'metrics.json', metrics)
  text = summary_lib.summary(metrics, f'nuScenes {version} {split}: {results_dir}')
  (out_dir / 'summary.md').write_text(text)
  return metrics


# ----------------------------------------------------------------------------- tracking
@dataclasses.dataclass(frozen=True)
class TrackingGroundTruth:
  """The devkit's ground-truth tracks of one split, built once (`tracking_ground_truth`).

  Building them (load_gt, add_center_dist, filter_eval_boxes, create_tracks with its
  interpolation) costs as much as scoring a run on a small split, so a caller that scores many
  runs of one split (studies/) passes them to each `evaluate_tracking(gt=...)`.

  version, dataroot: the NuScenes they were built from; split: the devkit's eval_set;
  sample_tokens: the split's samples in the devkit's order (every one must be in the results);
  tracks: TrackingEval's tracks_gt, {scene_token: {timestamp: [TrackingBox]}}; predefined:
  whether the split is one of the devkit's (else a custom split of splits.json); restricted:
  whether `restrict` cut the boxes.
  """
  version: str
  dataroot: str
  split: str
  sample_tokens: tuple[str, ...]
  tracks: dict
  predefined: bool
  restricted: bool


def tracking_ground_truth(nusc: NuScenes, split: str,
                          restrict: Collection[tuple[str, str]] | None = None,
                          config: TrackingConfig | None = None,
                          verbose: bool = False) -> TrackingGroundTruth:
  """TrackingEval's ground truth of `split`, by the devkit's own steps.

  Args:
    restrict: (sample_token, instance_token) pairs: only these boxes are kept, after the
      devkit's filter_eval_boxes and before create_tracks, so that the devkit's interpolation
      over gaps sees the ground truth that a tracker was given (studies/association.py
      feeds one camera's view of 360-degree annotations). None: every box.
    config: the tracking config (default tracking_nips_2019); its class_range filters the boxes.
  """
  cfg = config or config_factory(TRACKING_CONFIG)
  predefined = is_predefined_split(split)
  with _quiet(verbose):
    if predefined:
      boxes = load_gt(nusc, split, TrackingBox, verbose=verbose)
    else:
      boxes = load_gt_of_sample_tokens(nusc, get_samples_of_custom_split(split, nusc),
                                       TrackingBox, verbose=verbose)
    boxes = filter_eval_boxes(nusc, add_center_dist(nusc, boxes), cfg.class_range,
                              verbose=verbose)
    if restrict is not None:
      keep = frozenset(restrict)
      kept = EvalBoxes()
      for token in boxes.sample_tokens:
        kept.add_boxes(token, [b for b in boxes[token] if (token, b.tracking_id) in keep])
      boxes = kept
    tracks = create_tracks(boxes, nusc, split, gt=True)
  return TrackingGroundTruth(nusc.version, os.path.abspath(nusc.dataroot), split,
                             tuple(boxes.sample_tokens), tracks, predefined,
                             restrict is not None)


def evaluate_tracking(results: str | os.PathLike | Mapping[str, Any], nusc: NuScenes,
                      split: str, out_dir: str | os.PathLike | None = None,
                      processes: int | None = None, render: bool = False,
                      verbose: bool = False, config: TrackingConfig | None = None,
                      start_method: str | None = None, *,
                      restrict: Collection[tuple[str, str]] | None = None,
                      gt: TrackingGroundTruth | None = None,
                      ) -> tuple[TrackingMetrics, TrackingMetricDataList]:
  """The devkit's TrackingEval of tracking results on `split`: the one way tracking is scored.

  TrackingEval's steps on the pieces it would build from files: the predictions as its
  load_prediction reads them (from `results`, a results file or the results dict itself, no
  JSON round trip), add_center_dist, filter_eval_boxes and create_tracks on them, the ground
  truth of `tracking_ground_truth`, then its evaluate() (processes <= 1) or the same per-class
  accumulation in a process pool (`accumulate_tracking`, `aggregate_tracking`): the numbers
  are the devkit's sequential TrackingEval's either way.

  Args:
    results: path of a tracking_results.json, or its content {'meta': ..., 'results': ...}.
    nusc: the NuScenes of the split. split: the devkit's eval_set (or a custom split).
    out_dir: where the devkit's metrics_{summary,details}.json go (out_dir/devkit/tracking/)
      and, with `render`, its curves (out_dir/plots/tracking/); None: nothing is written.
    processes: worker processes for the seven classes; None = one per class up to the CPU
      count on splits of PARALLEL_MIN_SCENES scenes or more, else 1; 1 = TrackingEval.evaluate.
    config: the tracking config (default tracking_nips_2019).
    start_method: the pool's multiprocessing start method (default `pool_start_method()`).
    restrict: (sample_token, instance_token) pairs the ground truth is cut to (see
      `tracking_ground_truth`).
    gt: the split's ground truth, built once by `tracking_ground_truth` (restricted or not);
      excludes `restrict`.
  Returns:
    The devkit's (TrackingMetrics, TrackingMetricDataList).
  Raises:
    ResultsError: results without 'results', with too many boxes in a sample, or whose
      samples are not the split's (the devkit's asserts, as errors).
  """
  cfg = config or config_factory(TRACKING_CONFIG)
  if render and out_dir is None:
    raise ValueError('evaluate_tracking: render needs an out_dir for the plots')
  if gt is None:
    gt = tracking_ground_truth(nusc, split, restrict, cfg, verbose)
  elif restrict is not None:
    raise ValueError('evaluate_tracking: give restrict or gt, not both (gt holds its own '
                     'restriction: tracking_ground_truth(restrict=...))')
  elif (gt.version, gt.dataroot, gt.split) != (nusc.version, os.path.abspath(nusc.dataroot),
                                               split):
    raise ValueError(f'evaluate_tracking: the ground truth given is {gt.split} of {gt.version} '
                     f'at {gt.dataroot}, not {split} of {nusc.version} at {nusc.dataroot}')
  with _quiet(verbose):
    pred, meta = _prediction_boxes(results, cfg, gt)
    pred = filter_eval_boxes(nusc, add_center_dist(nusc, pred), cfg.class_range,
                             verbose=verbose)
    tracks_pred = create_tracks(pred, nusc, split, gt=False)
  devkit_dir, plot_dir = (None, None) if out_dir is None else _output_dirs(out_dir, 'tracking')
  ev = _DevkitTrackingEval(cfg, gt, tracks_pred, meta, devkit_dir, plot_dir, verbose)
  if processes is None:  # processes pay off on large splits only (start-up costs ~1 s each)
    small = len(gt.tracks) < PARALLEL_MIN_SCENES  # tracks: {scene: ...}
    processes = 1 if small else min(len(cfg.class_names), os.cpu_count() or 1)
  if processes <= 1:
    with _fast_distances():
      metrics, md_list = ev.evaluate()
  else:
    start = time.time()
    md_list = accumulate_tracking(cfg, gt.tracks, tracks_pred, processes, start_method)
    metrics = aggregate_tracking(cfg, md_list)
    metrics.add_runtime(time.time() - start)
  if devkit_dir is not None:
    _write_devkit_outputs(devkit_dir, metrics.serialize(), meta, md_list)
  if render:
    ev.render(md_list)
  return metrics, md_list


class _DevkitTrackingEval(TrackingEval):
  """TrackingEval on tracks built by `evaluate_tracking`: the devkit's evaluate() and render()
  as they are; its __init__, which reads the results file and the ground truth itself (and
  loads its own NuScenes), replaced by the attributes those two methods read."""

  def __init__(self, cfg: TrackingConfig, gt: TrackingGroundTruth, tracks_pred: dict,
               meta: dict, output_dir: pathlib.Path | None, plot_dir: pathlib.Path | None,
               verbose: bool):  # pylint: disable=super-init-not-called
    self.cfg = cfg
    self.eval_set = gt.split
    self.meta = meta
    self.output_dir = None if output_dir is None else str(output_dir)
    self.plot_dir = None if plot_dir is None else str(plot_dir)
    self.verbose = verbose
    self.render_classes = None
    self.sample_tokens = list(gt.sample_tokens)
    self.tracks_gt = gt.tracks
    self.tracks_pred = tracks_pred


def _prediction_boxes(results: str | os.PathLike | Mapping[str, Any], cfg: TrackingConfig,
                      gt: TrackingGroundTruth) -> tuple[EvalBoxes, dict]:
  """(EvalBoxes of TrackingBox, meta) of `results` as the devkit's loader makes them.

  load_prediction on a predefined split, load_prediction_of_sample_tokens (the split's
  samples only) on a custom one; then TrackingEval's check that the samples are the split's.
  """
  source = 'the results dict'
  if not isinstance(results, Mapping):
    source = str(results)
    with open(results) as f:
      results = json.load(f)
  if not isinstance(results.get('results'), Mapping) or 'meta' not in results:
    raise ResultsError(f"{source}: no 'results' dict and 'meta' (the nuScenes submission "
                       'format)')
  boxes = results['results']
  if not gt.predefined:
    missing = [t for t in gt.sample_tokens if t not in boxes]
    if missing:
      raise ResultsError(f'{source}: {len(missing)} samples of split {gt.split} missing, e.g. '
                         f'{missing[0]}')
    boxes = {t: boxes[t] for t in gt.sample_tokens}
  pred = EvalBoxes.deserialize(boxes, TrackingBox)
  crowded = [t for t in pred.sample_tokens if len(pred[t]) > cfg.max_boxes_per_sample]
  if crowded:
    raise ResultsError(f'{source}: {len(crowded)} samples hold more than '
                       f'{cfg.max_boxes_per_sample} boxes, e.g. {crowded[0]}')
  if set(pred.sample_tokens) != set(gt.sample_tokens):
    raise ResultsError(f"{source}: its samples are not split {gt.split}'s ("
                       f'{len(set(gt.sample_tokens) - set(pred.sample_tokens))} missing, '
                       f'{len(set(pred.sample_tokens) - set(gt.sample_tokens))} foreign)')
  return pred, results['meta']


def _quiet(verbose: bool) -> contextlib.AbstractContextManager:
  """Silences the devkit's prints and progress bars unless `verbose`."""
  if verbose:
    return contextlib.nullcontext()
  stack = contextlib.ExitStack()
  stack.enter_context(contextlib.redirect_stdout(io.StringIO()))
  stack.enter_context(contextlib.redirect_stderr(io.StringIO()))
  return stack


def _fast_distances() -> contextlib.AbstractContextManager:
  """sklearn without its argument validation while the devkit accumulates.

  TrackingEvaluation calls sklearn's euclidean_distances once per frame and score threshold;
  its inputs are finite float arrays (the results are validated, or made by our export), so
  skipping the checks changes no number, only time.
  """
  return sklearn.config_context(skip_parameter_validation=True, assume_finite=True)


def accumulate_tracking(cfg: TrackingConfig, tracks_gt, tracks_pred, processes: int,
                        start_method: str | None = None) -> TrackingMetricDataList:
  """TrackingEvaluation.accumulate of every class of `cfg`, one pool task per class.

  The classes with the most boxes (car, pedestrian) are submitted first, so that the small
  ones fill the gaps.

  Args:
    tracks_gt, tracks_pred: TrackingEval's {scene_token: {timestamp: [TrackingBox]}}.
  """
  tasks = {name: (_of_class(tracks_gt, name), _of_class(tracks_pred, name))
           for name in cfg.class_names}
  order = sorted(tasks, key=lambda name: -sum(map(_count, tasks[name])))
  method = start_method or pool_start_method()
  context = multiprocessing.get_context(method)
  if method == 'forkserver':  # the server imports the devkit once, each worker forks from it
    context.set_forkserver_preload([__name__])
  with futures.ProcessPoolExecutor(min(processes, len(tasks)), mp_context=context) as pool:
    jobs = {name: pool.submit(_accumulate_class, cfg.serialize(), name, *tasks[name])
            for name in order}
    md_list = TrackingMetricDataList()
    for name in cfg.class_names:
      md_list.set(name, jobs[name].result())
  return md_list


def aggregate_tracking(cfg: TrackingConfig, md_list: TrackingMetricDataList) -> TrackingMetrics:
  """Per-class metric data -> TrackingMetrics, step 2 of the devkit's TrackingEval.evaluate.

  The traditional metrics (MOTA, IDS, ...) are those of the threshold with the best MOTA (the
  first, i.e. highest recall, among equals); AMOTA / AMOTP average MOTAR / MOTP over the recall
  thresholds, unachieved ones counted as the config's worst value; NaN for a class without GT.
  """
  metrics = TrackingMetrics(cfg)
  for name in cfg.class_names:
    md = md_list[name]
    if not np.all(np.isnan(md.mota)):
      best = np.nanargmax(md.mota)
      for metric in MOT_METRIC_MAP.values():
        if metric:
          metrics.add_label_metric(metric, name, md.get_metric(metric)[best])
    for metric, per_threshold in AVG_METRIC_MAP.items():
      values = np.array(md.get_metric(per_threshold))
      if np.all(np.isnan(values)):
        value = np.nan
      else:
        values[np.isnan(values)] = cfg.metric_worst[metric]
        value = float(np.nanmean(values))
      metrics.add_label_metric(metric, name, value)
  return metrics


def pool_start_method() -> str:
  """'fork' while JAX is not imported, else 'forkserver' (or 'spawn' where there is none).

  Forking copies a process's memory but not its threads: once JAX has started XLA's thread
  pools, a forked child can deadlock on a lock that one of those threads held. The others
  start a fresh interpreter that imports only what the task needs (the devkit), at a cost of
  about a second per worker, and need the caller's main module to be importable (the
  `if __name__ == '__main__':` idiom in scripts).
  """
  methods = multiprocessing.get_all_start_methods()
  if 'fork' in methods and 'jax' not in sys.modules:
    return 'fork'
  return 'forkserver' if 'forkserver' in methods else 'spawn'


def _accumulate_class(cfg_dict: dict, name: str, tracks_gt, tracks_pred) -> TrackingMetricData:
  """One pool task: the devkit's TrackingEvaluation of one class (as TrackingEval builds it)."""
  cfg = TrackingConfig.deserialize(cfg_dict)  # also sets TrackingMetricData.nelem in a new process
  with _fast_distances():
    return TrackingEvaluation(tracks_gt, tracks_pred, name, cfg.dist_fcn_callable,
                              cfg.dist_th_tp, cfg.min_recall,
                              num_thresholds=TrackingMetricData.nelem,
                              metric_worst=cfg.metric_worst, verbose=False).accumulate()


def _of_class(tracks, name: str) -> dict:
  """The tracks of one class, every scene and timestamp kept (TrackingEvaluation iterates them).

  TrackingEvaluation looks only at the boxes of its class and skips frames without any, so
  this gives the same result with 1/7 of the data to send, as plain (picklable) dicts.
  """
  return {scene: collections.defaultdict(
      list, {t: [b for b in boxes if b.tracking_name == name] for t, boxes in frames.items()})
          for scene, frames in tracks.items()}


def _count(tracks) -> int:
  return sum(len(boxes) for frames in tracks.values() for boxes in frames.values())


# ----------------------------------------------------------------------------- detection
def evaluate_detection(result_path: str | os.PathLike, nusc: NuScenes, split: str,
                       out_dir: str | os.PathLike, render: bool = True, verbose: bool = False,
                       config=None) -> tuple[DetectionMetrics, DetectionMetricDataList]:
  """The devkit's DetectionEval on `result_path`: metrics, metric data, devkit files, plots."""
  cfg = config or config_factory(DETECTION_CONFIG)
  devkit_dir, plot_dir = _output_dirs(out_dir, 'detection')
  ev = DetectionEval(nusc, cfg, str(result_path), split, str(devkit_dir), verbose=verbose)
  metrics, md_list = ev.evaluate()
  _write_devkit_outputs(devkit_dir, metrics.serialize(), ev.meta, md_list)
  if render:
    ev.plot_dir = str(plot_dir)
    ev.render(metrics, md_list)
  return metrics, md_list


# ----------------------------------------------------------------------------- metrics.json
def tracking_section(metrics: TrackingMetrics) -> dict[str, Any]:
  """metrics.json's "tracking": the overall metrics of docs/design.md §11 and the
  per-class AMOTA."""
  section = {k: metrics.compute_metric(k) for k in TRACKING_KEYS}
  for k in ('ids', 'frag'):  # sums of event counts
    if math.isfinite(section[k]):
      section[k] = int(section[k])
  section['per_class_amota'] = dict(metrics.label_metrics['amota'])
  return _null_nan(section)


def detection_section(metrics: DetectionMetrics) -> dict[str, Any]:
  """metrics.json's "detection": mAP, NDS, the mean TP errors and the per-class AP."""
  tp = metrics.tp_errors
  section = {'map': metrics.mean_ap, 'nds': metrics.nd_score}
  section.update({k: tp[name] for k, name in TP_KEYS.items()})
  section['per_class_ap'] = dict(metrics.mean_dist_aps)
  return _null_nan(section)


def _null_nan(tree: Any) -> Any:
  """NaN -> None (JSON null) and NumPy scalars -> Python numbers, recursively."""
  if isinstance(tree, Mapping):
    return {k: _null_nan(v) for k, v in tree.items()}
  if isinstance(tree, (float, np.floating)):
    return None if math.isnan(tree) else float(tree)
  return tree


def _output_dirs(out_dir, kind: str) -> tuple[pathlib.Path, pathlib.Path]:
  devkit_dir = pathlib.Path(out_dir) / 'devkit' / kind
  plot_dir = pathlib.Path(out_dir) / 'plots' / kind
  plot_dir.mkdir(parents=True, exist_ok=True)
  return devkit_dir, plot_dir


def _write_devkit_outputs(devkit_dir: pathlib.Path, metrics_summary: dict, meta: dict,
                          md_list) -> None:
  """The two files the devkit's main() writes, as it writes them."""
  devkit_dir.mkdir(parents=True, exist_ok=True)
  _write_json(devkit_dir / 'metrics_summary.json', {**metrics_summary, 'meta': dict(meta)})
  _write_json(devkit_dir / 'metrics_details.json', md_list.serialize())
  with contextlib.suppress(OSError):  # the evaluators make devkit_dir/plots; plots go elsewhere
    (devkit_dir / 'plots').rmdir()


def _write_json(path: pathlib.Path, content: Any) -> None:
  with open(path, 'w') as f:
    json.dump(content, f, indent=2)
