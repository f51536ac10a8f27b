"""Trained detectors scored on held-out synthetic worlds: devkit metrics with their spread.

    cftrack study heldout --workdir W --checkpoint NAME=RUN [--checkpoint NAME2=RUN2 ...]
        [--config.seeds=1,2,3] [--config.scenes=12] [--config.cameras=CAM_FRONT,...]
        [--config.mode=scene] [--config.overrides=track.num_slots=256] [--config.ablation=NAME]

The demo world's mini_val (two scenes) is too small to tell detectors or association variants
apart. This writes one world per seed (`cftrack synth --preset P --scenes N --seed S --split
heldout`: the demo's world is seed 0, so these are held out from its training scenes), then for
each checkpoint (a `cftrack train` run folder) and world runs what a user runs:

    cftrack track --checkpoint RUN --dataroot WORLD --split heldout [--config.track.mode=...]
    cftrack eval --results R --dataroot WORLD --split heldout [--ablation association]

and keeps each (checkpoint, world)'s devkit metrics in W/heldout.json (a rerun computes only the
rows it lacks, and again every row an earlier call scored another way: another checkpoint folder
under the name, world, mode, overrides or ablation). The summary, W/heldout.md and the JSON's
'summary', gives every metric as the mean and the sample standard deviation over the worlds,
the paired world-by-world difference of each checkpoint to config.baseline (default the
first), the per-class AP, and for the checkpoints of config.ablation the association variants
on the network's own recorded detections (cftrack_jax/evaluation/ablation.py), with their
paired difference to the first. The worlds' caches sit in W/cache-WORLD.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

from cftrack_jax.data import nuscenes_reader
from cftrack_jax.data import synth
from cftrack_jax.evaluation import ablation as ablation_lib
from cftrack_jax.evaluation import evaluate
from cftrack_jax.evaluation import summary as summary_lib
from cftrack_jax.evaluation import track as track_lib
from studies import configs as study_configs

SPLIT = 'heldout'
VERSION = 'v1.0-mini'
DETECTION = ('map', 'nds', 'mate', 'mave')
TRACKING = ('amota', 'amotp', 'mota', 'recall', 'ids', 'frag')


def checkpoints(specs) -> dict[str, str]:
  """--checkpoint NAME=RUN (repeated) -> {NAME: RUN}, in order; a malformed one raises."""
  out = {}
  for spec in specs or ():
    name, sep, run = spec.partition('=')
    if not sep or not name or not run:
      raise ValueError(f'--checkpoint: expected NAME=RUN (a cftrack train run folder), got '
                       f'{spec!r}')
    if name in out:
      raise ValueError(f'--checkpoint: the name {name!r} is given twice')
    if not (pathlib.Path(run) / 'config.json').exists():
      raise ValueError(f'--checkpoint {spec}: {run} has no config.json (is it a cftrack train '
                       'run folder?)')
    out[name] = run
  if not out:
    raise ValueError('give at least one --checkpoint NAME=RUN')
  return out


def world_name(c, seed: int) -> str:
  return (f'world-{c.preset}-{len(c.cameras)}cam-{c.scenes}x{c.samples_per_scene}-s{seed}')


def world(c, work: pathlib.Path, seed: int) -> pathlib.Path:
  """The held-out world of `seed`, written once (every scene in the custom split SPLIT)."""
  data = work / world_name(c, seed)
  if not (data / VERSION / 'splits.json').exists():
    synth.write_dataset(data, scenes=c.scenes, samples_per_scene=c.samples_per_scene,
                        cameras=tuple(c.cameras), seed=seed, preset=c.preset)
    synth.write_custom_split(data, SPLIT)
  return data


def settings(c, run: str, seed: int, ablation: bool) -> dict:
  """What a row is scored with (its checkpoint, world, tracking mode and overrides, ablation):
  a row of WORKDIR/heldout.json is reused only by a call that would score it the same way."""
  return dict(checkpoint=str(run), world=world_name(c, seed), mode=c.mode,
              overrides=list(c.overrides), ablation=bool(ablation))


def score(c, run: str, data: pathlib.Path, out: pathlib.Path, ablation: bool, nusc) -> dict:
  """track + eval (+ the association ablation) of checkpoint `run` on the world `data`."""
  overrides = [f'--config.cache_dir={data.parent / ("cache-" + data.name)}',
               f'--config.data.cameras={",".join(c.cameras)}']
  if c.mode:
    overrides.append(f'--config.track.mode={c.mode}')
  overrides += [f'--config.{o}' for o in c.overrides]
  cfg = track_lib.run_config(run, None, overrides, str(data), VERSION)
  timing = track_lib.track(cfg, out, checkpoint=run, split=SPLIT, nusc=nusc)
  m = evaluate.evaluate(out, data, VERSION, SPLIT, nusc=nusc, render=False)
  row = {k: m['detection'][k] for k in DETECTION}
  row.update({k: m['tracking'][k] for k in TRACKING})
  row['per_class_ap'] = m['detection']['per_class_ap']
  row['lost'] = timing['lost']
  if ablation:
    row['ablation'] = ablation_lib.ablation_from_results(out, data, VERSION, SPLIT, nusc=nusc)
  return row


def spread(values) -> dict:
  """{'mean', 'std' (sample, ddof 1; 0 for one value), 'n'} of the finite values."""
  v = np.array([x for x in values if x is not None and np.isfinite(x)], float)
  if not len(v):
    return dict(mean=None, std=None, n=0)
  return dict(mean=float(v.mean()), std=float(v.std(ddof=1)) if len(v) > 1 else 0.0,
              n=int(len(v)))


def summarize(rows: dict, names, seeds, baseline: str = '') -> dict:
  """{name: {metric: spread, 'per_class_ap': {cls: spread}, 'delta': {metric: spread of the
  world-by-world difference to the first name}, 'ablation' and 'ablation_delta': {variant:
  {metric: spread}}}} over the worlds of `seeds`; baseline: the name the differences are to
  ('': the first)."""
  out = {}
  for name in names:
    got = [rows[f'{name}/{s}'] for s in seeds if f'{name}/{s}' in rows]
    if not got:
      continue
    entry = {k: spread([r[k] for r in got]) for k in DETECTION + TRACKING}
    entry['per_class_ap'] = {cls: spread([r['per_class_ap'][cls] for r in got])
                             for cls in got[0]['per_class_ap']}
    with_ablation = [r['ablation'] for r in got if 'ablation' in r]
    if with_ablation:
      entry['ablation'] = {v: {k: spread([a[v][k] for a in with_ablation])
                               for k in ablation_lib.COLUMNS} for v in with_ablation[0]}
      # Paired: each variant against the first (pixel) on the same world's detections, whose
      # differences spread far less than the worlds themselves do.
      base = next(iter(with_ablation[0]))
      entry['ablation_delta'] = {v: {k: spread([_minus(a[v][k], a[base][k])
                                                for a in with_ablation])
                                     for k in ablation_lib.COLUMNS} for v in with_ablation[0]}
    out[name] = entry
  first = baseline or next(iter(out), None)
  if first and first not in out:
    raise ValueError(f'baseline {first!r} is not one of the checkpoints {sorted(out)}')
  for name, entry in out.items():   # paired: each checkpoint against the first, world by world
    both = [s for s in seeds if f'{name}/{s}' in rows and f'{first}/{s}' in rows]
    entry['delta'] = {k: spread([_minus(rows[f'{name}/{s}'][k], rows[f'{first}/{s}'][k])
                                 for s in both]) for k in DETECTION + TRACKING}
  return out


def _minus(a, b):
  return None if a is None or b is None else a - b


def _cell(s: dict, key: str) -> str:
  if s['mean'] is None:
    return '-'
  if key in ('ids', 'frag'):
    return f'{s["mean"]:.1f} ± {s["std"]:.1f}'
  return f'{s["mean"]:.3f} ± {s["std"]:.3f}'


def markdown(summary: dict, c, baseline: str = '') -> str:
  """The summary as markdown tables (mean ± std over the worlds)."""
  n = max((e['map']['n'] for e in summary.values()), default=0)
  lines = [f'{n} held-out worlds ({c.preset} preset, {c.scenes} scenes x {c.samples_per_scene} '
           f'key frames, {",".join(c.cameras)}, split {SPLIT!r}); mean ± std over the worlds.', '']
  keys = ('map', 'nds', 'mate', 'mave', 'amota', 'mota', 'recall', 'ids')
  lines.append(summary_lib.markdown_table(
      ('checkpoint',) + keys, [[name] + [_cell(e[k], k) for k in keys]
                               for name, e in summary.items()]))
  if len(summary) > 1:
    first = baseline or next(iter(summary))
    dkeys = ('map', 'nds', 'mate', 'mave', 'amota', 'mota', 'recall', 'ids')
    lines += ['', f'Paired differences to {first} on the same worlds:', '',
              summary_lib.markdown_table(('checkpoint',) + tuple(f'd {k}' for k in dkeys), [
                  [name] + [_cell(e['delta'][k], k) for k in dkeys]
                  for name, e in summary.items() if name != first])]
  classes = next(iter(summary.values()))['per_class_ap'] if summary else {}
  lines += ['', 'Per-class AP:', '', summary_lib.markdown_table(
      ('checkpoint',) + tuple(classes), [[name] + [f'{e["per_class_ap"][k]["mean"]:.3f}'
                                                   for k in classes]
                                         for name, e in summary.items()])]
  for name, e in summary.items():
    if 'ablation' in e:
      cols = ('amota', 'mota', 'recall', 'ids', 'frag')
      delta = e['ablation_delta']
      base = next(iter(delta))
      lines += ['', f'Association ablation, {name}\'s recorded detections (d: the paired '
                f'difference to {base} on the same world):', '',
                summary_lib.markdown_table(('association',) + cols + ('d amota', 'd ids'), [
                    [v] + [_cell(a[k], k) for k in cols]
                    + [_cell(delta[v]['amota'], 'amota'), _cell(delta[v]['ids'], 'ids')]
                    for v, a in e['ablation'].items()])]
  return '\n'.join(lines) + '\n'


def run(args: argparse.Namespace) -> int:
  c = study_configs.load(args)
  try:
    runs = checkpoints(args.checkpoint)
    if c.baseline and c.baseline not in runs:
      raise ValueError(f'--config.baseline={c.baseline}: not one of the --checkpoint names '
                       f'{list(runs)}')
  except ValueError as e:
    print(f'cftrack study heldout: error: {e}')
    return 2
  work = pathlib.Path(args.workdir)
  work.mkdir(parents=True, exist_ok=True)
  path = work / 'heldout.json'
  rows = json.loads(path.read_text())['rows'] if path.exists() else {}
  seeds = tuple(int(s) for s in c.seeds)
  for seed in seeds:
    data = world(c, work, seed)
    nusc = None
    for name, run_dir in runs.items():
      key = f'{name}/{seed}'
      ablation = 'all' in c.ablation or name in c.ablation
      scored_with = settings(c, run_dir, seed, ablation)
      if rows.get(key, {}).get('settings') == scored_with:
        continue   # an earlier call scored it the same way; any other row is scored again
      nusc = nusc or nuscenes_reader.load_nuscenes(VERSION, str(data))
      rows[key] = dict(score(c, run_dir, data, work / name / world_name(c, seed), ablation,
                             nusc), checkpoint=run_dir, world=str(data), settings=scored_with)
      path.write_text(json.dumps(dict(rows=rows), indent=1) + '\n')
      print(f'[heldout] {key}: ' + json.dumps({k: rows[key][k] for k in ('map', 'amota', 'ids')}),
            flush=True)
  summary = summarize(rows, runs, seeds, c.baseline)
  path.write_text(json.dumps(dict(rows=rows, summary=summary), indent=1) + '\n')
  text = markdown(summary, c, c.baseline)
  (work / 'heldout.md').write_text(text)
  print(text)
  return 0
