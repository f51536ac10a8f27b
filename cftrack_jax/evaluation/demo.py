"""`cftrack demo` (`make demo`): the whole method end to end on a fresh machine, nothing downloaded.

    synthetic nuScenes world (cftrack synth)          -> WORKDIR/data
    train cftrack_jax/configs/synthetic_small.py, time-bounded -> WORKDIR/train   (loss curve PNG)
    track the held-out mini_val scenes                 -> WORKDIR/results (nuScenes JSON)
    evaluate with the devkit (TrackingEval, DetectionEval) and the association ablation
    draw one scene (camera + bird's-eye view)          -> WORKDIR/pictures

By default the demo does not train: it tracks with the reference checkpoint committed in
cftrack_jax/assets/demo_reference (variables.npz, the float32 params and batch statistics of a
long `cftrack study demo-curve` run on the same synthetic world, and provenance.json beside it:
the command, the commit it ran at, steps, minutes, the file's sha256 and the run's curve). The
file is checked against its sha256 and written into WORKDIR/reference as a run folder, which
track, eval and the pictures read as they read a training run's. `--train` trains
cftrack_jax/configs/synthetic_small.py from scratch instead, within its time budget, into
WORKDIR/train.

The world is the synthetic world's default preset (the reference's own preset without
--train); --world demo writes its demo preset (synth_world.PRESETS['demo']: objects within 40 m
ahead, sparser parking and works, a radar that returns from more objects with less clutter) into
WORKDIR/data_demo instead. With --dataroot the same steps run on real nuScenes (--version
v1.0-trainval / v1.0-mini), always training.
Every step is resumable: rerunning the demo reuses the finished data, cache and checkpoints.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import time

from flax import traverse_util
import numpy as np

import cftrack_jax
from cftrack_jax import viz
from cftrack_jax.configs import synthetic_small
from cftrack_jax.core import config_util
from cftrack_jax.core import errors
from cftrack_jax.data import nuscenes_reader
from cftrack_jax.data import synth
from cftrack_jax.evaluation import ablation
from cftrack_jax.evaluation import evaluate
from cftrack_jax.evaluation import radar_depth
from cftrack_jax.evaluation import track as track_lib
from cftrack_jax.interop import import_weights
from cftrack_jax.training import cftrack_task
from cftrack_jax.training import checkpoint as ckpt_lib
from cftrack_jax.training import metrics as metrics_lib
from cftrack_jax.training import run_folder
from cftrack_jax.training import trainer

SYNTH_SCENES = 10
SYNTH_SAMPLES = 20
# Steps of batch 8. The run should end on its step count, after the learning-rate drop at 2/3
# of it (cftrack_jax/configs/synthetic_small.py), rather than on the time budget, which guards slow
# or busy machines: a 2-core CPU shared with other work made 731 steps in 9 minutes.
TOTAL_STEPS = 900
# The synthetic world's preset the demo trains on (synth_world.PRESETS; the reference checkpoint
# brings its own).
WORLD = 'default'


# The committed reference checkpoint (module docstring) and its provenance.
REFERENCE_DIR = pathlib.Path(cftrack_jax.__file__).parent / 'assets' / 'demo_reference'
REFERENCE_MAX_BYTES = 5 * 2 ** 20


class DemoError(errors.CftrackError, ValueError):
  """The demo's reference checkpoint is missing, altered or does not fit its provenance."""


def reference(ref_dir: pathlib.Path = REFERENCE_DIR) -> tuple[dict, dict]:
  """(variables {'params', 'batch_stats'} float32 NumPy, provenance) of the reference checkpoint,
  after checking the file against the sha256 its provenance.json records."""
  path, prov_path = ref_dir / 'variables.npz', ref_dir / 'provenance.json'
  for p in (path, prov_path):
    if not p.is_file():
      raise DemoError(f'{p}: the demo reference checkpoint is missing (cftrack demo --train '
                      'trains one from scratch)')
  prov = json.loads(prov_path.read_text())
  digest = import_weights.sha256(path)
  if digest != prov.get('sha256'):
    raise DemoError(f'{path}: sha256 {digest} does not match {prov_path} ({prov.get("sha256")}): '
                    'the file was altered or replaced')
  with np.load(path) as flat:
    variables = traverse_util.unflatten_dict({tuple(k.split('/')): flat[k] for k in flat.files})
  return variables, prov


def export_reference(run_dir: str | pathlib.Path, curve: dict, command: str, commit: str,
                     ref_dir: pathlib.Path = REFERENCE_DIR) -> dict:
  """Writes a demo-curve run's final variables (params and batch statistics, float32) and their
  provenance into ref_dir; returns the provenance. The run's config.json must be the demo's
  config with curve['overrides'] applied. The variables are the run's latest checkpoint's;
  steps and train_minutes are that checkpoint's (the training steps' own time, without the
  scoring)."""
  run_dir = pathlib.Path(run_dir)
  flat, steps = ckpt_lib.read_arrays(str(run_dir / 'train'), ('params', 'batch_stats'))
  flat = {k: np.asarray(v, np.float32) for k, v in flat.items()}
  ref_dir.mkdir(parents=True, exist_ok=True)
  path = ref_dir / 'variables.npz'
  np.savez_compressed(path, **flat)
  if path.stat().st_size > REFERENCE_MAX_BYTES:
    raise DemoError(f'{path}: {path.stat().st_size} bytes, more than the '
                    f'{REFERENCE_MAX_BYTES} a committed checkpoint may have')
  minutes = metrics_lib.train_minutes(run_dir / 'train' / 'metrics.jsonl', int(
      config_util.read_run_config(run_dir / 'train' / 'config.json').batch_size))
  logged = [s for s in minutes if s <= steps]
  # A run that continued the committed reference (--config.init_from=<its run folder>, written by
  # `cftrack demo`) records that reference's provenance, not the local path, which the demo
  # would otherwise apply as an override.
  overrides = [o for o in curve['overrides'] if not o.startswith('init_from=')]
  continued = None
  if len(overrides) < len(curve['overrides']) and (ref_dir / 'provenance.json').is_file():
    old = json.loads((ref_dir / 'provenance.json').read_text())
    continued = {k: old.get(k) for k in ('command', 'commit', 'date', 'steps', 'train_minutes',
                                         'sha256', 'continued_from')}
  prov = dict(command=command, commit=commit, date=time.strftime('%Y-%m-%d'), steps=int(steps),
              train_minutes=round(minutes[max(logged)], 1) if logged else 0.0,
              continued_from=continued, preset=curve['preset'],
              overrides=overrides, config='cftrack_jax/configs/synthetic_small.py',
              world=dict(scenes=SYNTH_SCENES, samples_per_scene=SYNTH_SAMPLES,
                         cameras=['CAM_FRONT'], seed=0, preset=curve['preset']),
              sha256=import_weights.sha256(path), bytes=path.stat().st_size,
              curve=curve['rows'])
  (ref_dir / 'provenance.json').write_text(json.dumps(prov, indent=1) + '\n')
  return prov


def reference_run_folder(out: pathlib.Path, cfg, variables: dict, steps: int) -> pathlib.Path:
  """The reference variables as a run folder (config.json, checkpoints/STEPS) that track and
  eval read as a training run's (training/run_folder.py); written once, then reused."""
  if out.is_dir():
    return out
  return run_folder.write(out, cfg, run_folder.state_from_variables(variables, cfg), steps)


def _boxes(results_json: pathlib.Path) -> int:
  """Number of boxes in a nuScenes results file (0 when it does not exist)."""
  if not results_json.exists():
    return 0
  return sum(len(v) for v in json.loads(results_json.read_text())['results'].values())


def score_checkpoint(cfg, run_dir: pathlib.Path, data: pathlib.Path, out: pathlib.Path,
                     version: str = 'v1.0-mini', step: int | None = None, nusc=None) -> dict:
  """Tracks cfg.data.val_split of `data` with run_dir's checkpoint `step` (None: the last) into
  `out` and scores it with the devkit: {map, nds, mate, amota, recall, ids}."""
  run_cfg = track_lib.run_config(str(run_dir), None, (), str(data), version)
  split = cfg.data.val_split
  track_lib.track(run_cfg, out, checkpoint=str(run_dir), split=split, nusc=nusc, step=step)
  src = out
  if not _boxes(out / 'tracking_results.json'):
    # No track above the thresholds (an early checkpoint): the devkit refuses an empty
    # submission, so the detections are scored alone and the tracking scores nothing found.
    src = out / 'detection_only'
    src.mkdir(exist_ok=True)
    shutil.copy(out / 'detection_results.json', src / 'detection_results.json')
  m = evaluate.evaluate(src, data, version, split, out_dir=out, nusc=nusc, render=False)
  d = m['detection']
  t = m.get('tracking', dict(amota=0.0, recall=0.0, ids=0))
  return dict(map=d['map'], nds=d['nds'], mate=d['mate'], amota=t['amota'], recall=t['recall'],
              ids=t['ids'])


def preset_suffix(preset: str) -> str:
  """The folder suffix of a synthetic world preset's data and cache: '' for the default world
  (WORKDIR/data, WORKDIR/cache), '_demo' for the demo preset's (WORKDIR/data_demo, ...)."""
  return '' if preset == 'default' else f'_{preset}'


def demo(workdir: str | pathlib.Path, minutes: float = 9.0, dataroot: str | None = None,
         version: str = 'v1.0-mini', total_steps: int = TOTAL_STEPS, synth_kw: dict | None = None,
         overrides: tuple[str, ...] = (), world: str | None = None, train: bool | None = None,
         ref_dir: pathlib.Path = REFERENCE_DIR) -> dict:
  """Runs the demo in `workdir`; returns {'metrics', 'ablation', 'paths', 'reference', ...}.

  train: True trains cftrack_jax/configs/synthetic_small.py (WORKDIR/train, `minutes` and
    `total_steps` bound it); False tracks with the reference checkpoint of ref_dir
    (WORKDIR/reference); default: train only with `dataroot`.
  world: the synthetic world's preset ('default': WORKDIR/data, WORKDIR/cache; 'demo':
    WORKDIR/data_demo, WORKDIR/cache_demo); default: the reference's preset, or WORLD when
    training; unused with `dataroot`.
  overrides: --config.key=value of the config (with the reference: applied after its own).
  """
  t_start = time.perf_counter()
  work = pathlib.Path(workdir)
  train = dataroot is not None if train is None else train
  variables, prov = (None, None) if train else reference(ref_dir)
  world = world or (prov['preset'] if prov else WORLD)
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
  if prov:
    cfg = config_util.apply_overrides(cfg, [f'--config.{o}' for o in prov['overrides']])
  cfg.total_steps = total_steps if train else prov['steps']
  cfg.train.max_minutes = minutes
  cfg = config_util.apply_overrides(cfg, list(overrides))
  if len(cfg.data.cameras) > 1 and not any(o.startswith('--config.track.mode') for o in overrides):
    cfg.track.mode = 'scene'   # several cameras: one world-frame tracker per scene
  if train:
    run_dir = work / 'train'
    print(f'[demo] training {cfg.total_steps} steps of cftrack_jax/configs/synthetic_small.py '
          f'(at most {minutes:g} minutes) in {run_dir}')
    trainer.train(cfg, run_dir, cftrack_task.make_task(cfg))
  else:
    run_dir = reference_run_folder(work / 'reference', cfg, variables, prov['steps'])
    steps, minutes = _trained(prov)
    print(f"[demo] the reference checkpoint ({steps} steps, "
          f"{minutes:g} training minutes, last at commit {prov['commit']}; "
          f'sha256 checked) in {run_dir}; `cftrack demo --train` trains one instead')

  results = work / 'results'
  split = cfg.data.val_split
  print(f'[demo] tracking {split} -> {results}')
  run_cfg = track_lib.run_config(str(run_dir), None, (), str(data), version)
  timing = track_lib.track(run_cfg, results, checkpoint=str(run_dir), split=split)
  nusc = nuscenes_reader.load_nuscenes(version, data)
  metrics = evaluate.evaluate(results, data, version, split, out_dir=results, nusc=nusc)
  print((results / 'summary.md').read_text())

  print('[demo] association ablation on the same network outputs')
  table = ablation.ablation_from_results(results, data, version, split, nusc=nusc)
  metrics['ablation'] = table
  (results / 'metrics.json').write_text(json.dumps(metrics, indent=1) + '\n')
  print(ablation.format_table(table, ablation.run_track(results)))

  print('[demo] depth error of the primary head against the radar secondary head')
  depth_rows = radar_depth.table(radar_depth.depth_errors(
      run_cfg, track_lib.load_variables(str(run_dir)), split))
  metrics['radar_depth'] = depth_rows
  (results / 'metrics.json').write_text(json.dumps(metrics, indent=1) + '\n')
  print(radar_depth.format_table(depth_rows))

  scene = json.loads((results / 'run.json').read_text())['scenes'][0]
  pictures = viz.render_scene(nusc, results / 'tracking_results.json', scene,
                              work / 'pictures', fmt='gif')
  out = dict(metrics=metrics, ablation=table, timing=timing, reference=prov and {
                 k: prov.get(k) for k in ('commit', 'steps', 'train_minutes', 'sha256', 'command',
                                          'continued_from')},
             paths=dict(workdir=str(work), results=str(results), run=str(run_dir),
                        loss_curve=str(run_dir / 'loss_curve.png') if train else None,
                        pictures=str(work / 'pictures'), video=str(pictures.get('video'))),
             minutes=(time.perf_counter() - t_start) / 60, world=None if dataroot else world)
  (work / 'demo.json').write_text(json.dumps(out, indent=1, default=str) + '\n')
  return out


def _trained(prov: dict) -> tuple[int, float]:
  """(steps, training minutes) of a reference and of the runs it continued."""
  steps, minutes = int(prov['steps']), float(prov['train_minutes'])
  if prov.get('continued_from'):
    more = _trained(prov['continued_from'])
    steps, minutes = steps + more[0], round(minutes + more[1], 1)
  return steps, minutes


def summary(out: dict) -> str:
  """The demo's result in a few plain sentences, for someone who has just run it."""
  m, paths, ref = out['metrics'], out['paths'], out.get('reference')
  t, d = m['tracking'], m['detection']
  run_dir = pathlib.Path(paths['run'])
  tracker = json.loads((run_dir / 'config.json').read_text())['track']
  rows = {r['group']: r for r in m.get('radar_depth', [])}
  world = out.get('world')
  where = f"the synthetic world's {world} preset" if world else 'the'
  if ref:
    steps, minutes = _trained(ref)
    what = (f"What ran: the reference checkpoint (cftrack_jax/configs/synthetic_small.py trained "
            f"{steps} steps, {minutes:g} training minutes, last at commit "
            f"{ref['commit']}; `cftrack demo --train` trains from scratch instead) tracked "
            f"{where} held-out scenes (mini_val)")
  else:
    log = (run_dir / 'metrics.jsonl').read_text().splitlines()
    steps = max([json.loads(line)['step'] for line in log if '"train"' in line] or [0])
    what = (f"What ran: cftrack_jax/configs/synthetic_small.py trained {steps} steps on {where} "
            'training scenes, then tracked the held-out scenes (mini_val)')
  lines = [
      f"{what} with the paper config's tracker ({tracker['mode']} mode, "
      f"{tracker['num_slots']} track slots); {out['minutes']:.1f} minutes in all.",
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
  curve = f"; loss curve: {paths['loss_curve']}" if paths.get('loss_curve') else ''
  lines.append(f"Pictures: {paths['pictures']} (camera frames with ids, bird's-eye view, "
               f"{pathlib.Path(str(paths['video'])).name}); numbers: "
               f"{paths['results']}/summary.md and metrics.json{curve}.")
  return '\n'.join(lines)


def run(args: argparse.Namespace) -> int:
  out = demo(args.workdir, args.minutes, args.dataroot, args.version,
             world=getattr(args, 'world', None), train=True if args.train else None)
  print('\n[demo] done. In short:\n' + summary(out))
  return 0
