"""How far does the demo's training get, and how fast? mAP and AMOTA against training minutes.

`cftrack study demo-curve --name NAME --steps S --every E [--config.key=value ...]` trains the
demo's set-up (cftrack_jax/configs/synthetic_small.py on the demo's synthetic world, or the same
with the overrides: another resolution, width, radar off, ...; or another --config FILE) for S
steps, keeping a checkpoint every E steps, then tracks and scores mini_val with the devkit at
each of them:

    step, train_minutes (the measured time of the training steps up to it), mAP, NDS, mATE,
    AMOTA, recall, IDS

into WORKDIR/NAME/curve.json (and a line per checkpoint on stdout). The learning rate drops at
2/3 of S (the config's lr_steps), so a curve shows the whole schedule of an S-step run, not the
early part of a longer one. The world is written once into WORKDIR/world and shared by every
curve, as the demo's (10 scenes of about 20 key frames, CAM_FRONT, seed 0). A rerun resumes the
training and scores only the checkpoints that curve.json does not hold yet. `--export-reference
COMMIT` then writes the final variables as the demo's reference checkpoint
(cftrack_jax/evaluation/demo.py). `--preset demo` uses the demo preset's world instead
(WORKDIR/world_demo and WORKDIR/cache_demo, synth_world.PRESETS['demo']); `--dataroot D` any
synthetic world. These are the runs behind the README's demo section.
"""

from __future__ import annotations

import argparse
import json
import pathlib

from cftrack_jax.configs import synthetic_small
from cftrack_jax.core import config_util
from cftrack_jax.data import nuscenes_reader
from cftrack_jax.data import synth
from cftrack_jax.evaluation import demo
from cftrack_jax.training import cftrack_task
from cftrack_jax.training import metrics as metrics_lib
from cftrack_jax.training import trainer

VERSION = 'v1.0-mini'


def _world(workdir: pathlib.Path, preset: str = 'default') -> pathlib.Path:
  """The demo's synthetic world of `preset`, written once into WORKDIR/world[_PRESET]."""
  data = workdir / f'world{demo.preset_suffix(preset)}'
  if not (data / VERSION / 'scene.json').exists():
    synth.write_dataset(data, scenes=demo.SYNTH_SCENES, samples_per_scene=demo.SYNTH_SAMPLES,
                        cameras=('CAM_FRONT',), seed=0, preset=preset)
  return data


def _score(cfg, run: pathlib.Path, step: int, data: pathlib.Path, nusc) -> dict:
  """Tracks and evaluates mini_val with the checkpoint of `step`."""
  return demo.score_checkpoint(cfg, run / 'train', data, run / f'results_{step}', VERSION,
                               step=step, nusc=nusc)


def curve(workdir, name: str, steps: int, every: int, overrides=(),
          dataroot: str | None = None, preset: str = 'default',
          config: str | None = None) -> list[dict]:
  """Trains (or resumes) WORKDIR/NAME and scores each checkpoint; returns the rows.

  overrides: 'key=value' of the config, applied after the curve's own settings.
  dataroot: a synthetic world to use instead of WORKDIR/world (the tests' small one).
  preset: without dataroot, the world preset ('default': WORKDIR/world and WORKDIR/cache;
    'demo': WORKDIR/world_demo and WORKDIR/cache_demo).
  config: the experiment config (a .py file or an installed config's name) instead of the
    demo's, cftrack_jax/configs/synthetic_small.py; curve.json then records it.
  """
  workdir = pathlib.Path(workdir)
  data = pathlib.Path(dataroot) if dataroot else _world(workdir, preset)
  run = workdir / name
  cfg = synthetic_small.get_config() if config is None else config_util.load_config(config)
  cfg.dataroot, cfg.version = str(data), VERSION
  cfg.cache_dir = str(workdir / f'cache{demo.preset_suffix(preset)}')
  cfg.total_steps = steps
  cfg.train.max_minutes = 0.0
  cfg.train.checkpoint_every = every
  cfg.train.keep = steps // every + 1
  cfg = config_util.apply_overrides(cfg, [f'--config.{o}' for o in overrides])
  trainer.train(cfg, run / 'train', cftrack_task.make_task(cfg))
  minutes = metrics_lib.train_minutes(run / 'train' / 'metrics.jsonl', cfg.batch_size)
  nusc = nuscenes_reader.load_nuscenes(VERSION, data)
  head = dict(name=name, steps=steps, every=every, overrides=list(overrides), preset=preset,
              dataroot=str(data), **({} if config is None else {'config': str(config)}))
  path = run / 'curve.json'
  done = {}   # the rows an earlier call scored with the same set-up: kept, not scored again
  if path.exists():
    old = json.loads(path.read_text())
    if {k: old.get(k) for k in head} == head:
      done = {r['step']: r for r in old['rows']}
  rows = []
  for step in range(every, steps + 1, every):
    logged = [s for s in minutes if s <= step]
    row = done.get(step) or dict(step=step,
                                 train_minutes=minutes[max(logged)] if logged else None,
                                 **_score(cfg, run, step, data, nusc))
    rows.append(row)
    print('[demo-curve]', json.dumps(row), flush=True)
    path.write_text(json.dumps(dict(head, rows=rows), indent=1) + '\n')
  return rows


def export(workdir, name: str, commit: str, command: str) -> dict:
  """The run WORKDIR/NAME's final variables and curve as the demo's reference checkpoint
  (cftrack_jax/evaluation/demo.py export_reference); commit: the commit the run's code was at."""
  run = pathlib.Path(workdir) / name
  curve_json = json.loads((run / 'curve.json').read_text())
  return demo.export_reference(run, curve_json, command, commit)


def run(args: argparse.Namespace) -> int:
  """`cftrack study demo-curve`: the curve of args.config (the demo's config by default) with
  its --config.key=value overrides; --export-reference then exports it (the demo's config
  only: the demo rebuilds the reference's config as the demo's with the overrides)."""
  overrides = tuple(o[len('--config.'):] for o in getattr(args, 'overrides', ()))
  demo_config = pathlib.Path(synthetic_small.__file__).resolve()
  config = None if config_util.config_path(args.config).resolve() == demo_config else args.config
  if args.export_reference and config is not None:
    raise config_util.ConfigError(
        f"--export-reference: the demo's reference is trained from its config, {demo_config.name} "
        f'(and the overrides), not --config {args.config}')
  curve(args.workdir, args.name, args.steps, args.every, overrides, dataroot=args.dataroot,
        preset=args.preset, config=config)
  if args.export_reference:
    command = (f'cftrack study demo-curve --workdir {args.workdir} --name {args.name} '
               f'--steps {args.steps} --every {args.every} --preset {args.preset}' + ''.join(
                   f' --config.{o}' for o in overrides))
    prov = export(args.workdir, args.name, args.export_reference, command)
    print(f"[demo-curve] wrote the demo's reference checkpoint ({prov['bytes']} bytes, "
          f"sha256 {prov['sha256']}) into cftrack_jax/assets/demo_reference")
  return 0
