"""`cftrack bench device`: the one command for a few minutes on a GPU (at most 8).

Everything that waited for an accelerator, measured in one run and written as one JSON, each
section's figures as soon as it ends (a run stopped by the machine's time limit keeps the
finished sections; `--json FILE` names the file):

* train_<dtype>_*: the paper config's train step (cftrack_jax/configs/paper_nuscenes.py, 800x448)
  at the largest batch of TRAIN_BATCHES that fits, in float32 and bfloat16 (model.dtype): steps/s,
  examples/s, compile time, the compiled step's own memory (arguments + outputs + temporaries,
  XLA's memory_analysis) and the device's peak so far (memory_stats, where reported);
  benchmarks/train.py's bench_config on a 5 x 10 synthetic world.
* forward_<dtype>_ms_per_image: the jitted inference forward, batch 1 (benchmarks/model.py).
* scene_mode_ms_per_sample: scene-mode tracking of a six-camera sample with the paper network
  (network on the six images, lift, merge, association, update; benchmarks/track.py).
* association_*: every exact greedy implementation on the device, the one 'auto' picks
  (association_auto_method) and the fastest measured (association_fastest).
* demo_*: the demo's training (cftrack_jax/configs/synthetic_small.py on the demo preset's
  world, the committed reference's set-up, from scratch) for DEMO_MINUTES of wall time (or the
  reference's steps, whichever ends first), then the devkit's mAP, NDS and AMOTA on its mini_val
  (cftrack_jax/evaluation/demo.py score_checkpoint): demo_steps against the reference's curve
  (cftrack_jax/assets/demo_reference/provenance.json) says what a GPU minute buys;
  demo_train_s is the wall time (compilation included), demo_step_minutes the steps' own.

A section that would start after the time budget is skipped (<section>_skipped: 'time budget';
--quick has no budget: every section runs);
one that fails records <section>_error and the others still run. `--quick` runs every section
at CPU sizes (the small config, batch 2, a 2 x 4 world, two demo steps from the reference
checkpoint so that the devkit has detections to score; the train step and the forward in
bfloat16 only, the float32 ones being what the rest of the suite runs): the test suite runs it,
so the command is known to work before it meets a GPU; its figures are not to be quoted.
"""

from __future__ import annotations

import json
import os
import pathlib
import tempfile
import time

import jax

from benchmarks import model as model_bench
from benchmarks import suite
from benchmarks import track as track_bench
from benchmarks import train as train_bench
from cftrack_jax.configs import paper_nuscenes
from cftrack_jax.configs import synthetic_small

TRAIN_BATCHES = (32, 24, 16, 8)   # tried in this order; the first that fits is measured
DTYPES = ('float32', 'bfloat16')
DEMO_MINUTES = 2.0
BUDGET_S = 480.0   # sections start only while this much of the 8 minutes is not used


def _out_of_memory(e: Exception) -> bool:
  return 'RESOURCE_EXHAUSTED' in str(e) or 'out of memory' in str(e).lower()


def train_rows(quick: bool, steps: int) -> dict:
  """train_<dtype>_*: the largest batch of TRAIN_BATCHES that fits, per dtype."""
  out = {}
  for dtype in DTYPES[1:] if quick else DTYPES:   # --quick: the tests train in float32
    for batch in ((2,) if quick else TRAIN_BATCHES):
      cfg = (train_bench.prepare(synthetic_small.get_config(), 2, 4) if quick else
             train_bench.prepare(paper_nuscenes.get_config(), 5, 10))   # 40 train samples
      cfg.model.dtype, cfg.batch_size = dtype, batch
      try:
        fig = train_bench.bench_config(cfg, f'train_{dtype}', steps)
      except Exception as e:  # pylint: disable=broad-except
        if not _out_of_memory(e):
          raise
        out[f'train_{dtype}_batch_{batch}_oom'] = True
        continue
      out.update(fig)
      out[f'train_{dtype}_steps_per_s'] = 1e3 / fig[f'train_{dtype}_step_ms']
      break
  return out


def forward_rows(quick: bool, reps: int) -> dict:
  out = {}
  for dtype in DTYPES[1:] if quick else DTYPES:   # --quick: the tests run the float32 one
    cfg = synthetic_small.get_config() if quick else paper_nuscenes.get_config()
    cfg.model.dtype = dtype
    out[f'forward_{dtype}_ms_per_image'] = model_bench.bench_forward(cfg, reps)
  out['forward_input'] = f'{cfg.data.input_w}x{cfg.data.input_h}'
  return out


def scene_rows(quick: bool, reps: int) -> dict:
  cfg = synthetic_small.get_config() if quick else paper_nuscenes.get_config()
  return track_bench.bench_six_cameras(frames=4, repeats=reps, config=cfg, scene_only=True)


def association_rows(quick: bool, reps: int) -> dict:
  from cftrack_jax.tracking import association  # pylint: disable=g-import-not-at-top
  out = track_bench.bench_association(frames=4 if quick else 64, repeats=reps)
  methods = {'streamed': 'association_streamed_ms', 'sequential': 'association_sequential_ms',
             'rounds': 'association_rounds_ms'}
  out['association_auto_method'] = association.greedy_method('auto')
  out['association_fastest'] = min(methods, key=lambda m: out[methods[m]])
  return out


def demo_rows(quick: bool, minutes: float, workdir: pathlib.Path) -> dict:
  """The demo's set-up trained for `minutes` of wall time, then scored by the devkit."""
  # pylint: disable-next=g-import-not-at-top
  from cftrack_jax.core import config_util
  from cftrack_jax.data import nuscenes_reader
  from cftrack_jax.data import synth
  from cftrack_jax.evaluation import demo
  from cftrack_jax.training import cftrack_task
  from cftrack_jax.training import metrics as metrics_lib
  from cftrack_jax.training import trainer
  variables, prov = demo.reference()
  if quick:
    data = suite.synthetic_root(2, 4)
  else:
    data = suite.ROOT / 'runs' / 'bench' / f"demo-world-{prov['preset']}"
    if not (data / 'DONE').exists():
      synth.write_dataset(data, scenes=demo.SYNTH_SCENES, samples_per_scene=demo.SYNTH_SAMPLES,
                          cameras=('CAM_FRONT',), seed=0, preset=prov['preset'])
      (data / 'DONE').write_text('ok\n')
  cfg = config_util.apply_overrides(synthetic_small.get_config(),
                                    [f'--config.{o}' for o in prov['overrides']])
  cfg.dataroot, cfg.version = str(data), 'v1.0-mini'
  cfg.cache_dir = str(data.parent / f'cache-{data.name}')
  cfg.total_steps = 2 if quick else int(prov['steps'])
  if quick:   # two steps from the reference: a network that detects, for the devkit to score
    cfg.batch_size = 2
    cfg.init_from = str(demo.reference_run_folder(workdir / 'reference', cfg, variables,
                                                  prov['steps']))
  cfg.train.max_minutes = minutes
  cfg.train.checkpoint_every = cfg.total_steps
  if not quick:
    cfg.data.num_workers = max(0, min(8, (os.cpu_count() or 1) // 2))
  run = workdir / 'demo_train'
  t = time.perf_counter()
  steps = int(trainer.train(cfg, run, cftrack_task.make_task(cfg)).step)
  train_s = time.perf_counter() - t
  logged = metrics_lib.train_minutes(run / 'metrics.jsonl', cfg.batch_size)   # steps alone
  nusc = nuscenes_reader.load_nuscenes('v1.0-mini', data)
  scores = demo.score_checkpoint(cfg, run, data, workdir / 'demo_results', nusc=nusc)
  return {'demo_steps': steps, 'demo_total_steps': cfg.total_steps, 'demo_train_s': train_s,
          'demo_step_minutes': logged[max(logged)] if logged else 0.0,
          'demo_batch_size': int(cfg.batch_size),
          **{f'demo_{k}': v for k, v in scores.items()}}


def bench_device(quick: bool = False, json_path: str | None = None,
                 minutes: float = DEMO_MINUTES, budget_s: float = BUDGET_S) -> dict:
  """Every section's figures (see the module docstring), flat."""
  t0 = time.perf_counter()
  out = {'device_kind': jax.devices()[0].device_kind, 'device_backend': jax.default_backend(),
         'device_count': jax.device_count()}
  reps = 2 if quick else 10
  workdir = pathlib.Path(tempfile.mkdtemp(prefix='bench-device-'))
  sections = (('train', lambda: train_rows(quick, 2 if quick else 5)),
              ('forward', lambda: forward_rows(quick, reps)),
              ('scene', lambda: scene_rows(quick, reps)),
              ('association', lambda: association_rows(quick, reps)),
              ('demo', lambda: demo_rows(quick, 10.0 if quick else minutes, workdir)))
  for name, section in sections:
    if time.perf_counter() - t0 > budget_s:
      out[f'{name}_skipped'] = 'time budget'
      continue
    t = time.perf_counter()
    try:
      out.update(section())
    except Exception as e:  # pylint: disable=broad-except
      out[f'{name}_error'] = f'{type(e).__name__}: {str(e)[:300]}'
    out[f'{name}_wall_s'] = time.perf_counter() - t
    if json_path:   # the finished sections, should the machine's time run out in the next
      path = pathlib.Path(json_path)
      path.parent.mkdir(parents=True, exist_ok=True)
      path.write_text(json.dumps(out, indent=1) + '\n')
  return out
