"""The paper's association ablation on the same network outputs (`cftrack eval --ablation ...`).

`cftrack track --checkpoint W` records every frame's decoded detections (R/detections.npz) next
to its results. The ablation replays those detections through the same scanned tracker with
each association variant, so the variants differ in nothing but the association:

  pixel           CenterTrack: alpha * |p + D - p_track|^2 (beta = delta = 0)
  pixel_depth     + beta * (d - d_track)^2
  pixel_velocity  + delta * |v - v_track|^2
  full            the full cost (alpha, beta, delta of the run's config)
  hungarian       the full cost, optimal assignment (optax) instead of greedy

Each variant is exported and scored with the devkit's TrackingEval; the table goes into
R/metrics.json under "ablation" and R/ablation.md.
"""

from __future__ import annotations

import json
import pathlib

import ml_collections

from cftrack_jax import file_detections
from cftrack_jax import tracking
from eval import evaluate
from eval import summary
from eval import track as track_lib

VARIANTS = ('pixel', 'pixel_depth', 'pixel_velocity', 'full', 'hungarian')
COLUMNS = ('amota', 'amotp', 'mota', 'motar', 'recall', 'ids', 'frag')


def variant_track_config(track_cfg: ml_collections.ConfigDict, variant: str):
  """tracking.TrackConfig of one variant, from the run's cfg.track (its alpha, beta, delta)."""
  if variant not in VARIANTS:
    raise ValueError(f'unknown association variant {variant!r}; expected one of {VARIANTS}')
  beta, delta = float(track_cfg.beta), float(track_cfg.delta)
  over = {'pixel': dict(beta=0.0, delta=0.0), 'pixel_depth': dict(beta=beta, delta=0.0),
          'pixel_velocity': dict(beta=0.0, delta=delta), 'full': {},
          'hungarian': dict(matcher='hungarian')}[variant]
  return tracking.TrackConfig.from_config(track_cfg, **over)


def ablation_from_results(results_dir, dataroot, version: str, split: str,
                          variants=VARIANTS) -> dict:
  """Replays R/detections.npz with each variant; returns {variant: tracking metrics}."""
  results_dir = pathlib.Path(results_dir)
  run_file = results_dir / 'run.json'
  if not (results_dir / 'detections.npz').exists() or not run_file.exists():
    raise evaluate.ResultsError(
        f'{results_dir}: no detections.npz / run.json: the association ablation replays the '
        'network outputs recorded by `cftrack track --checkpoint W`')
  run = json.loads(run_file.read_text())
  cfg = ml_collections.ConfigDict(run['config'])
  cfg.dataroot, cfg.version = str(dataroot), version
  seqs = track_lib.load_split(cfg, split)
  recorded = track_lib.load_detections(results_dir / 'detections.npz')
  table = {}
  for variant in variants:
    track_cfg = variant_track_config(cfg.track, variant)
    results, _ = track_lib.track_split(cfg, seqs, file_detections.replay, None,
                                       run['scenes_per_batch'], extras=recorded,
                                       track_cfg=track_cfg)
    out = results_dir / 'ablation' / variant
    track_lib.write_results(results, seqs, out, kinds=('tracking',))
    metrics = evaluate.evaluate(out, dataroot, version, split, out_dir=out, render=False)
    table[variant] = {k: metrics['tracking'][k] for k in COLUMNS}
  return table


def format_table(table: dict) -> str:
  """Markdown table: one row per variant."""
  rows = [[v] + [summary.cell(table[v][k], k) for k in COLUMNS] for v in table]
  return summary.markdown_table(('association',) + COLUMNS, rows)


def run(args) -> int:
  """`cftrack eval --ablation association --results R ...`."""
  table = ablation_from_results(args.results, args.dataroot, args.version, args.split)
  results_dir = pathlib.Path(args.results)
  metrics_path = results_dir / 'metrics.json'
  metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
  metrics['ablation'] = table
  metrics_path.write_text(json.dumps(metrics, indent=1) + '\n')
  text = format_table(table)
  (results_dir / 'ablation.md').write_text(text + '\n')
  print(text)
  return 0
