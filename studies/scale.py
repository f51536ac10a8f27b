"""How do conversion, tracking and evaluation grow with the split? A val-sized run, measured.

`cftrack study scale --workdir W [--config.sizes=15,50,150] [--config.cameras=CAM_FRONT]` writes
a synthetic world of each size (`cftrack synth`, scenes of `samples_per_scene` key frames, every
scene in one custom split 'scale' of DATAROOT/v1.0-mini/splits.json), then runs the stages as a
user runs them, each in its own process:

    synth    cftrack synth --scenes N --samples-per-scene S --cameras ...
    convert  cftrack convert --workers W --config paper_nuscenes
    track    cftrack track --detections gt --split scale (scene mode, the paper tracker)
    eval     cftrack eval --split scale (the per-class process pool on 20+ scenes)
    eval_sequential  the same with --processes 1 (the devkit's own sequential evaluation)

(eval and eval_sequential at the config's eval_sizes and sequential_eval_sizes only: the
devkit's evaluation is the slow stage)
and records each stage's wall time and peak memory into W/scale.json: peak_rss_mib, the largest
single process (os.wait4's ru_maxrss), and peak_tree_mib, the process tree together (its summed
Pss, sampled every 0.25 s: the convert workers' shared pages counted once), with the least-squares
line seconds = a + b x scenes of each stage and its extrapolation to nuScenes val (150 scenes) and
trainval (850 scenes), per camera. A rerun reuses the worlds and the rows already measured.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import threading
import time

import numpy as np

from cftrack_jax.data import synth
from studies import configs as study_configs

SPLIT = 'scale'
VERSION = 'v1.0-mini'
STAGES = ('synth', 'convert', 'track', 'eval', 'eval_sequential')
TRAINVAL_SCENES, VAL_SCENES = 850, 150


def _children(pid: int) -> list[int]:
  out = []
  for task in pathlib.Path(f'/proc/{pid}/task').glob('*/children'):
    try:
      out += [int(c) for c in task.read_text().split()]
    except OSError:
      pass
  return out


def tree_pss_mib(pid: int) -> float:
  """The proportional set size (Pss: shared pages split between their users) of pid and its
  descendants, summed: the memory the process tree uses together (0 where /proc says nothing)."""
  total, todo = 0, [pid]
  while todo:
    p = todo.pop()
    try:
      for line in pathlib.Path(f'/proc/{p}/smaps_rollup').read_text().splitlines():
        if line.startswith('Pss:'):
          total += int(line.split()[1])
          break
    except (OSError, ValueError):
      continue
    todo += _children(p)
  return total / 1024


def measure(argv: list[str], every_s: float = 0.25) -> dict:
  """Runs argv: {'wall_s', 'peak_rss_mib' (the largest single process: os.wait4's ru_maxrss of
  the process and the children it waited for), 'peak_tree_mib' (the process tree's summed Pss,
  sampled every `every_s`: workers together)}."""
  t = time.perf_counter()
  proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
  peak = [0.0]

  def sample():
    while proc.returncode is None and not done.is_set():
      peak[0] = max(peak[0], tree_pss_mib(proc.pid))
      done.wait(every_s)

  done = threading.Event()
  sampler = threading.Thread(target=sample, daemon=True)
  sampler.start()
  _, status, usage = os.wait4(proc.pid, 0)
  done.set()
  sampler.join()
  wall = time.perf_counter() - t
  err = proc.stderr.read().decode(errors='replace')
  proc.stderr.close()
  if os.waitstatus_to_exitcode(status) != 0:
    raise RuntimeError(f'{" ".join(argv)} failed ({os.waitstatus_to_exitcode(status)}):\n'
                       f'{err[-2000:]}')
  return dict(wall_s=round(wall, 2), peak_rss_mib=round(usage.ru_maxrss / 1024, 1),
              peak_tree_mib=round(peak[0], 1))


def _cftrack(*args: str) -> list[str]:
  return [sys.executable, '-m', 'cftrack_jax.cli', *args]


def stage_commands(c, n: int, work: pathlib.Path) -> dict[str, list[str]]:
  """The argv of each stage for the world of n scenes."""
  cams = ','.join(c.cameras)
  tag = f'{n}x{c.samples_per_scene}-{len(c.cameras)}cam'
  data, cache, res = work / f'world-{tag}', work / f'cache-{tag}', work / f'results-{tag}'
  cfg = ['--config', c.config, f'--config.cache_dir={cache}',
         f'--config.data.cameras={cams}', '--config.track.mode=scene']
  return {
      'synth': _cftrack('synth', '--out', str(data), '--scenes', str(n), '--samples-per-scene',
                        str(c.samples_per_scene), '--cameras', cams, '--seed', '0'),
      'convert': _cftrack('convert', '--dataroot', str(data), '--out', str(cache), '--cameras',
                          cams, '--config', c.config, '--workers', str(c.workers)),
      'track': _cftrack('track', '--detections', 'gt', '--dataroot', str(data), '--split', SPLIT,
                        '--out', str(res), *cfg),
      'eval': _cftrack('eval', '--results', str(res), '--dataroot', str(data), '--split', SPLIT),
      'eval_sequential': _cftrack('eval', '--results', str(res), '--dataroot', str(data),
                                  '--split', SPLIT, '--processes', '1'),
  }, data


def write_split(data: pathlib.Path) -> int:
  """Every scene of the world as the custom split SPLIT; returns the number of samples."""
  return synth.write_custom_split(data, SPLIT)


def fit(rows: list[dict], stage: str) -> dict:
  """seconds = a + b x scenes and peak MiB = a + b x scenes (least squares; from one size:
  proportional, a = 0), with the extrapolations to nuScenes val and trainval."""
  n = np.array([r['scenes'] for r in rows], float)
  out = {'sizes': [int(k) for k in n]}
  for what in ('wall_s', 'peak_rss_mib', 'peak_tree_mib'):
    y = np.array([r[stage].get(what, np.nan) for r in rows], float)
    b, a = np.polyfit(n, y, 1) if len(n) > 1 else (y[0] / n[0], 0.0)
    out[what] = dict(a=round(float(a), 3), b_per_scene=round(float(b), 4),
                     val=round(float(a + b * VAL_SCENES), 1),
                     trainval=round(float(a + b * TRAINVAL_SCENES), 1))
  return out


def run(args: argparse.Namespace) -> int:
  c = study_configs.load(args)
  work = pathlib.Path(args.workdir)
  work.mkdir(parents=True, exist_ok=True)
  path = work / 'scale.json'
  head = dict(samples_per_scene=c.samples_per_scene, cameras=list(c.cameras),
              workers=c.workers, config=c.config)
  old = json.loads(path.read_text()) if path.exists() else {}
  rows = {r['scenes']: r for r in old.get('rows', [])} if old.get('head') == head else {}
  for n in c.sizes:
    row = rows.get(n, dict(scenes=n))
    cmds, data = stage_commands(c, n, work)
    for stage in STAGES:
      sizes = dict(eval=c.eval_sizes, eval_sequential=c.sequential_eval_sizes).get(stage, ())
      if stage in row or (sizes and n not in sizes):
        continue
      if stage == 'synth' and (data / VERSION / 'scene.json').exists():
        continue   # written by an earlier run whose row was not finished
      row[stage] = measure(cmds[stage])
      if stage == 'synth':
        row['samples'] = write_split(data)
        row['images'] = row['samples'] * len(c.cameras)
      rows[n] = row
      ordered = [rows[k] for k in sorted(rows)]
      path.write_text(json.dumps(dict(head=head, rows=ordered), indent=1) + '\n')
      print(f'[scale] {n} scenes {stage}: {json.dumps(row[stage])}', flush=True)
    if 'samples' not in row:
      row['samples'] = write_split(data)
      row['images'] = row['samples'] * len(c.cameras)
  ordered = [rows[k] for k in sorted(rows) if k in c.sizes]
  fits = {}
  for stage in STAGES:
    measured = [r for r in ordered if stage in r]
    if measured:
      fits[stage] = fit(measured, stage)
  out = dict(head=head, rows=ordered, fits=fits)
  path.write_text(json.dumps(out, indent=1) + '\n')
  print(json.dumps(out['fits'], indent=1))
  return 0
