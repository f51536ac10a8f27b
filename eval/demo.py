"""`cftrack demo` (`make demo`): the whole method end to end on a fresh machine, nothing downloaded.

    synthetic nuScenes world (cftrack synth)          -> WORKDIR/data
    train configs/synthetic_small.py, time-bounded    -> WORKDIR/train   (loss curve PNG)
    track the held-out mini_val scenes                 -> WORKDIR/results (nuScenes JSON)
    evaluate with the devkit (TrackingEval, DetectionEval) and the association ablation
    draw one scene (camera + bird's-eye view)          -> WORKDIR/pictures

The world is the synthetic world's default preset; --world demo writes its demo preset
(synth_world.PRESETS['demo']: objects within 40 m ahead, sparser parking and works, a radar that
returns from more objects with less clutter) into WORKDIR/data_demo instead (README, "The
demo": measured, it does not lift the demo enough to be its default). With --dataroot the same
steps run on real nuScenes (--version v1.0-trainval / v1.0-mini).
Every step is resumable: rerunning the demo reuses the finished data, cache and checkpoints.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

from configs import synthetic_small
from cftrack_jax import viz
from cftrack_jax.data import nuscenes_reader
from cftrack_jax.data import synth
from eval.studies import ablation
from eval.studies import radar_depth
from eval import evaluate
from eval import track as track_lib
from train import cftrack_task
from train import config_util
from train import trainer

SYNTH_SCENES = 10
SYNTH_SAMPLES = 20
# Steps of batch 8. The run should end on its step count, after the learning-rate drop at 2/3
# of it (configs/synthetic_small.py), rather than on the time budget, which guards slow or busy
# machines: a 2-core CPU shared with other work made 731 steps in 9 minutes.
TOTAL_STEPS = 900
# The synthetic world's preset the demo writes (synth_world.PRESETS): 'default' or 'demo'.
WORLD = 'default'


def preset_suffix(preset: str) -> str:
  """The folder suffix of a synthetic world preset's data and cache: '' for the default world
  (WORKDIR/data, WORKDIR/cache), '_demo' for the demo preset's (WORKDIR/data_demo, ...)."""
  return '' if preset == 'default' else f'_{preset}'


def demo(workdir: str | pathlib.Path, minutes: float = 9.0, dataroot: str | None = None,
         version: str = 'v1.0-mini', total_steps: int = TOTAL_STEPS, synth_kw: dict | None = None,
         overrides: tuple[str, ...] = (), world: str = WORLD) -> dict:
  """Runs the demo in `workdir`; returns {'metrics', 'ablation', 'paths'}.

  world: the synthetic world's preset ('default': WORKDIR/data, WORKDIR/cache; 'demo':
    WORKDIR/data_demo, WORKDIR/cache_demo); unused with `dataroot`.
  """
  t_start = time.perf_counter()
  work = pathlib.Path(workdir)
  suffix = '' if dataroot else preset_suffix(world)
  data = pathlib.Path(dataroot) if dataroot else work / f'data{suffix}'
  if not dataroot and not (data / 'v1.0-mini' / 'scene.json').exists():
    kw = dict(scenes=SYNTH_SCENES, samples_per_scene=SYNTH_SAMPLES, cameras=('CAM_FRONT',),
              seed=0, preset=world)
    kw.update(synth_kw or {})
    print(f'[demo] writing the synthetic world ({kw["scenes"]} scenes, preset '
          f'{kw["preset"]}) to {data}')
    synth.write_dataset(data, **kw)

  cfg = synthetic_small.get_config()  # the installed configs package: works from any folder
  cfg.dataroot, cfg.version = str(data), version
  cfg.cache_dir = str(work / f'cache{suffix}')
  cfg.total_steps = total_steps
  cfg.train.max_minutes = minutes
  cfg = config_util.apply_overrides(cfg, list(overrides))
  if len(cfg.data.cameras) > 1 and not any(o.startswith('--config.track.mode') for o in overrides):
    cfg.track.mode = 'scene'   # several cameras: one world-frame tracker per scene
  print(f'[demo] training {cfg.total_steps} steps of configs/synthetic_small.py '
        f'(at most {minutes:g} minutes) in {work / "train"}')
  trainer.train(cfg, work / 'train', cftrack_task.make_task(cfg))

  results = work / 'results'
  split = cfg.data.val_split
  print(f'[demo] tracking {split} -> {results}')
  run_cfg = track_lib.run_config(str(work / 'train'), None, (), str(data), version)
  timing = track_lib.track(run_cfg, results, checkpoint=str(work / 'train'), split=split)
  nusc = nuscenes_reader.load_nuscenes(version, data)
  metrics = evaluate.evaluate(results, data, version, split, out_dir=results, nusc=nusc)
  print((results / 'summary.md').read_text())

  print('[demo] association ablation on the same network outputs')
  table = ablation.ablation_from_results(results, data, version, split, nusc=nusc)
  metrics['ablation'] = table
  (results / 'metrics.json').write_text(json.dumps(metrics, indent=1) + '\n')
  print(ablation.format_table(table))

  print('[demo] depth error of the primary head against the radar secondary head')
  depth_rows = radar_depth.table(radar_depth.depth_errors(
      run_cfg, track_lib.load_variables(str(work / 'train')), split))
  metrics['radar_depth'] = depth_rows
  (results / 'metrics.json').write_text(json.dumps(metrics, indent=1) + '\n')
  print(radar_depth.format_table(depth_rows))

  scene = json.loads((results / 'run.json').read_text())['scenes'][0]
  pictures = viz.render_scene(nusc, results / 'tracking_results.json', scene,
                              work / 'pictures', fmt='gif')
  out = dict(metrics=metrics, ablation=table, timing=timing,
             paths=dict(workdir=str(work), results=str(results),
                        loss_curve=str(work / 'train' / 'loss_curve.png'),
                        pictures=str(work / 'pictures'), video=str(pictures.get('video'))),
             minutes=(time.perf_counter() - t_start) / 60, world=None if dataroot else world)
  (work / 'demo.json').write_text(json.dumps(out, indent=1, default=str) + '\n')
  return out


def summary(out: dict) -> str:
  """The demo's result in a few plain sentences, for someone who has just run it."""
  m, paths = out['metrics'], out['paths']
  t, d = m['tracking'], m['detection']
  train_dir = pathlib.Path(paths['workdir']) / 'train'
  log = (train_dir / 'metrics.jsonl').read_text().splitlines()
  steps = max([json.loads(line)['step'] for line in log if '"train"' in line] or [0])
  tracker = json.loads((train_dir / 'config.json').read_text())['track']
  rows = {r['group']: r for r in m.get('radar_depth', [])}
  world = out.get('world')
  where = f"the synthetic world's {world} preset" if world else 'the'
  lines = [
      f"What ran: configs/synthetic_small.py trained {steps} steps on {where} "
      'training scenes, then tracked the held-out scenes (mini_val) with the paper config\'s '
      f"tracker ({tracker['mode']} mode, {tracker['num_slots']} track slots); "
      f"{out['minutes']:.1f} minutes in all.",
      f"Detection (devkit DetectionEval): mAP {d['map']:.3f}, NDS {d['nds']:.3f}; mean "
      f"translation error {d['mate']:.2f} m on the boxes that matched.",
      f"Tracking (devkit TrackingEval): AMOTA {t['amota']:.3f}, MOTA {t['mota']:.3f}; "
      f"{t['recall']:.0%} of the objects found, {t['ids']} identity switches.",
  ]
  radar = rows.get('with radar in the frustum')
  if radar and radar['objects']:
    lines.append(
        f"Radar: for the {radar['objects']} objects a radar return can see, the depth error is "
        f"{radar['primary_mean']:.2f} m from the camera alone and {radar['secondary_mean']:.2f} m "
        'with the radar (the secondary head).')
  lines.append(f"Pictures: {paths['pictures']} (camera frames with ids, bird's-eye view, "
               f"{pathlib.Path(str(paths['video'])).name}); numbers: "
               f"{paths['results']}/summary.md and metrics.json; loss curve: {paths['loss_curve']}.")
  return '\n'.join(lines)


def run(args: argparse.Namespace) -> int:
  out = demo(args.workdir, args.minutes, args.dataroot, args.version,
             world=getattr(args, 'world', WORLD))
  print('\n[demo] done. In short:\n' + summary(out))
  return 0
