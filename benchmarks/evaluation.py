"""`cftrack bench eval`: the devkit's sequential TrackingEval vs our per-class process pool.

TrackingEval.evaluate accumulates the seven tracking classes one after the other (40 score
thresholds each, through motmetrics); `evaluation.evaluate.evaluate_tracking` with processes=None
runs the same per-class accumulation in a pool, one class per task, and aggregates it as the
devkit does. Both score the same results file: the ground truth of a synthetic dataset
(`cftrack synth`, written once under runs/bench/) in the submission format, built straight from
the devkit's sample_annotation records (global boxes, tracking_id = instance token, velocity from
nusc.box_velocity, a random score per instance), on its mini_train split, without plots.

Figures: eval_sequential_s (processes=1, the devkit's own evaluate()), eval_parallel_s,
eval_parallel_speedup = sequential / parallel, eval_processes, eval_identical (every metric of
every class and threshold equal, NaN = NaN), eval_amota (1.0 for the ground truth), and the size
of the problem (samples, boxes, the share of the largest class: the pool cannot beat the time
of that class's accumulation). Both times include TrackingEval's loading and filtering of the
boxes and, for the pool, starting the workers: what `cftrack eval` costs the user.
"""

from __future__ import annotations

import collections
import json
import os
import pathlib
import tempfile
import time

import numpy as np
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.tracking.utils import category_to_tracking_name
from nuscenes.nuscenes import NuScenes

from benchmarks import suite
from cftrack_jax.data import nuscenes_reader
from cftrack_jax.evaluation import evaluate as ev_lib
from cftrack_jax.nuscenes import validate

SPLIT = 'mini_train'
META = dict(use_camera=True, use_lidar=False, use_radar=True, use_map=False, use_external=False)
# (scenes, samples per scene) of the synthetic dataset: the full run and --quick.
SIZES = {False: (10, 20), True: (4, 6)}


def gt_tracking_results(nusc: NuScenes, tokens, seed: int = 0) -> dict:
  """The ground truth of `tokens` as tracking results (the submission format).

  Keeps the annotations the devkit keeps (at least one lidar or radar point) of the tracking
  classes; tracking_id = instance token; velocity = nusc.box_velocity (0 where undefined).
  """
  rng = np.random.default_rng(seed)
  scores, results = {}, {}
  for token in tokens:
    boxes = []
    for ann_token in nusc.get('sample', token)['anns']:
      ann = nusc.get('sample_annotation', ann_token)
      name = category_to_tracking_name(ann['category_name'])
      if name is None or ann['num_lidar_pts'] + ann['num_radar_pts'] == 0:
        continue
      velocity = nusc.box_velocity(ann_token)[:2]
      velocity = [0.0, 0.0] if np.any(np.isnan(velocity)) else [float(v) for v in velocity]
      score = scores.setdefault(ann['instance_token'], float(rng.uniform(0.2, 1.0)))
      boxes.append(dict(sample_token=token, translation=list(ann['translation']),
                        size=list(ann['size']), rotation=list(ann['rotation']),
                        velocity=velocity, tracking_id=ann['instance_token'],
                        tracking_name=name, tracking_score=score))
    results[token] = boxes
  return dict(meta=dict(META), results=results)


def identical(a, b) -> bool:
  """Two (TrackingMetrics, TrackingMetricDataList) give the same numbers (NaN equal to NaN)."""
  (metrics_a, md_a), (metrics_b, md_b) = a, b
  if json.dumps(metrics_a.label_metrics, sort_keys=True) != json.dumps(metrics_b.label_metrics,
                                                                       sort_keys=True):
    return False
  sa, sb = md_a.serialize(), md_b.serialize()
  if sa.keys() != sb.keys():
    return False
  for cls, per_metric in sa.items():
    for name, values in per_metric.items():
      if not np.array_equal(np.asarray(values, float), np.asarray(sb[cls][name], float),
                            equal_nan=True):
        return False
  return True


def bench_eval(quick: bool = False, processes: int | None = None) -> dict:
  """Seconds of the sequential and the parallel tracking evaluation, and their ratio.

  Args:
    quick: the 4 x 6 synthetic dataset instead of 10 x 20.
    processes: the pool's size; None = evaluate_tracking's default (min(7 classes, cores)).
  Returns: flat dict (see the module docstring).
  """
  scenes, samples = SIZES[bool(quick)]
  root = suite.synthetic_root(scenes, samples)
  nusc = nuscenes_reader.load_nuscenes('v1.0-mini', root)
  tokens = validate.split_sample_tokens(nusc, SPLIT)
  results = gt_tracking_results(nusc, tokens)
  with tempfile.TemporaryDirectory(dir=root.parent) as tmp:
    tmp = pathlib.Path(tmp)
    path = tmp / 'tracking_results.json'
    path.write_text(json.dumps(results))
    t0 = time.perf_counter()
    seq = ev_lib.evaluate_tracking(path, nusc, SPLIT, tmp / 'seq', processes=1, render=False)
    t1 = time.perf_counter()
    par = ev_lib.evaluate_tracking(path, nusc, SPLIT, tmp / 'par', processes=processes,
                                   render=False)
    t2 = time.perf_counter()
  per_class = collections.Counter(b['tracking_name'] for boxes in results['results'].values()
                                  for b in boxes)
  classes = config_factory(ev_lib.TRACKING_CONFIG).class_names
  n_proc = processes if processes is not None else min(len(classes), os.cpu_count() or 1)
  return {
      'eval_sequential_s': t1 - t0,
      'eval_parallel_s': t2 - t1,
      'eval_parallel_speedup': (t1 - t0) / (t2 - t1),
      'eval_processes': int(n_proc),
      'eval_start_method': ev_lib.pool_start_method(),
      'eval_identical': identical(seq, par),
      'eval_amota': float(seq[0].compute_metric('amota', 'all')),
      'eval_samples': len(tokens),
      'eval_boxes': sum(per_class.values()),
      'eval_classes_present': len(per_class),
      'eval_largest_class': per_class.most_common(1)[0][0],
      'eval_largest_class_share': per_class.most_common(1)[0][1] / sum(per_class.values()),
      'eval_dataset': f'synthetic {scenes} scenes x {samples} samples, split {SPLIT}',
  }
