"""The paper's association ablation: the five association variants, and their replay on the same
network outputs (`cftrack eval --ablation association ...`).

  pixel           CenterTrack: alpha * |p + D - p_track|^2 (beta = delta = 0)
  pixel_depth     + beta * (d - d_track)^2
  pixel_velocity  + delta * |v - v_track|^2
  full            the full cost (alpha, beta, delta of the base config)
  hungarian       the full cost, optimal assignment (optax) instead of greedy

`variant_overrides` defines each variant once, on top of a base cfg.track: here the run's
config (where its beta or delta is 0, a variant is pixel by construction: the table says so
under it, `same_as_pixel`); `cftrack study gt-ablation` and the study's table
(studies/association.py) use the study config's (studies/configs/association.py).

`cftrack track --checkpoint W` records every frame's decoded detections (R/detections.npz) next
to its results. The ablation replays those detections through the same scanned tracker with
each variant, so the variants differ in nothing but the association. Each variant is exported
batch by batch as `cftrack track` exports (R/ablation/<variant>/tracking_results.json) and
scored with the devkit's TrackingEval (`evaluate.evaluate_tracking`, the split's ground truth
built once); the table goes into R/metrics.json under "ablation" and R/ablation.md.
"""

from __future__ import annotations

from collections.abc import Mapping
import json
import pathlib

import ml_collections

from cftrack_jax.data import nuscenes_reader
from cftrack_jax.detections import file
from cftrack_jax.evaluation import evaluate
from cftrack_jax.evaluation import summary
from cftrack_jax.tracking import camera
from cftrack_jax.tracking import split as split_lib

VARIANTS = ('pixel', 'pixel_depth', 'pixel_velocity', 'full', 'hungarian')
COLUMNS = ('amota', 'amotp', 'mota', 'motar', 'recall', 'ids', 'frag')


def variant_overrides(variant: str, track: Mapping) -> dict:
  """cfg.track overrides that make `track` (a cfg.track or its dict) association `variant`.

  The weights kept are track's own: pixel_depth keeps its beta, pixel_velocity its delta.
  """
  if variant not in VARIANTS:
    raise ValueError(f'unknown association variant {variant!r}; expected one of {VARIANTS}')
  return {'pixel': dict(beta=0.0, delta=0.0),
          'pixel_depth': dict(beta=float(track['beta']), delta=0.0),
          'pixel_velocity': dict(beta=0.0, delta=float(track['delta'])),
          'full': {},
          'hungarian': dict(matcher='hungarian')}[variant]


def variant_track_config(variant: str, track: Mapping) -> camera.TrackConfig:
  """camera.TrackConfig of one variant on top of `track` (e.g. the run's cfg.track)."""
  return camera.TrackConfig.from_config(track, **variant_overrides(variant, track))


def ablation_from_results(results_dir, dataroot, version: str, split: str, variants=VARIANTS,
                          nusc=None) -> dict:
  """Replays R/detections.npz with each variant; returns {variant: tracking metrics}.

  nusc: a loaded NuScenes of (dataroot, version) (default: loaded here).
  """
  results_dir = pathlib.Path(results_dir)
  run_file = results_dir / 'run.json'
  if not (results_dir / 'detections.npz').exists() or not run_file.exists():
    raise evaluate.ResultsError(
        f'{results_dir}: no detections.npz / run.json: the association ablation replays the '
        'network outputs recorded by `cftrack track --checkpoint W`')
  run = json.loads(run_file.read_text())
  cfg = ml_collections.ConfigDict(run['config'])
  cfg.dataroot, cfg.version = str(dataroot), version
  if nusc is None:
    nusc = nuscenes_reader.load_nuscenes(version, dataroot)
  scenes = split_lib.split_scenes(cfg, split)   # read one scene batch at a time
  recorded = split_lib.load_detections(results_dir / 'detections.npz')
  gt = evaluate.tracking_ground_truth(nusc, split)
  table = {}
  for variant in variants:
    out = results_dir / 'ablation' / variant
    out.mkdir(parents=True, exist_ok=True)
    # Exported batch by batch, as `cftrack track`: memory holds one batch's outputs.
    with split_lib.SplitWriter(out, kinds=('tracking',), detections=False) as written:
      split_lib.track_split(cfg, scenes, file.replay, None, run['scenes_per_batch'],
                            extras=recorded, track_cfg=variant_track_config(variant, cfg.track),
                            on_batch=written.add)
    metrics, _ = evaluate.evaluate_tracking(out / evaluate.RESULT_FILES['tracking'], nusc, split,
                                            out_dir=out, gt=gt)
    table[variant] = {k: evaluate.tracking_section(metrics)[k] for k in COLUMNS}
  return table


def same_as_pixel(track: Mapping) -> dict[str, str]:
  """{variant: why} of the variants whose cost is pixel's by construction on `track`'s weights
  (the variants keep the run's beta and delta: at 0 a term adds nothing)."""
  beta, delta = float(track['beta']), float(track['delta'])
  out = {}
  if beta == 0.0:
    out['pixel_depth'] = 'beta is 0'
  if delta == 0.0:
    out['pixel_velocity'] = 'delta is 0'
  if beta == delta == 0.0:
    out['full'] = 'beta and delta are 0'
  return out


def run_track(results_dir) -> dict:
  """The cfg.track that `cftrack track` recorded in R/run.json (the variants' base)."""
  return json.loads((pathlib.Path(results_dir) / 'run.json').read_text())['config']['track']


def format_table(table: dict, track: Mapping | None = None) -> str:
  """Markdown table: one row per variant; with the run's cfg.track, a line under it for each
  variant that is pixel by construction (same_as_pixel)."""
  rows = [[v] + [summary.cell(table[v][k], k) for k in COLUMNS] for v in table]
  text = summary.markdown_table(('association',) + COLUMNS, rows)
  if track is None:
    return text
  notes = [f"{v}: the run's {why}, so its cost is pixel's"
           for v, why in same_as_pixel(track).items() if v in table]
  return '\n\n'.join([text, '\n'.join(notes)]) if notes else text


def run(args) -> int:
  """`cftrack eval --ablation association --results R ...`."""
  table = ablation_from_results(args.results, args.dataroot, args.version, args.split)
  results_dir = pathlib.Path(args.results)
  metrics_path = results_dir / 'metrics.json'
  metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
  metrics['ablation'] = table
  metrics_path.write_text(json.dumps(metrics, indent=1) + '\n')
  text = format_table(table, run_track(results_dir))
  (results_dir / 'ablation.md').write_text(text + '\n')
  print(text)
  return 0
