"""The `cftrack` command line: one subcommand per stage (see README.md for every flag).

Each subcommand's work lives in its module's `run(args) -> int`; this file only parses flags and
imports that module lazily, so `cftrack synth` never pays for importing JAX. The project's own
errors (bad input: a data file, config, checkpoint or results file; see _ERRORS) raised by any
subcommand are printed here as one line, `cftrack <command>: error: <message>`, with exit status
2; `cftrack --debug <command> ...` shows their traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from cftrack_jax.core import interrupts

# subcommand -> (module whose run(args) does the work, one-line help)
_COMMANDS = {
    'synth': ('cftrack_jax.data.synth', 'write a synthetic world as a nuScenes dataset'),
    'convert': ('cftrack_jax.data.convert', 'convert nuScenes samples into the compact cache'),
    'train': ('cftrack_jax.training.cftrack_task', 'train a config (resumes its workdir)'),
    'track': ('cftrack_jax.evaluation.track', 'track every scene of a split and export nuScenes results'),
    'eval': ('cftrack_jax.evaluation.evaluate', "evaluate results with the devkit's TrackingEval/DetectionEval"),
    'demo': ('cftrack_jax.evaluation.demo', 'synthetic data -> train -> track -> evaluate -> pictures'),
    'viz': ('cftrack_jax.viz.cli', "draw one scene's tracks: camera + BEV frames and a video"),
    'bench': ('benchmarks.suite', 'benchmarks against the reference procedures'),
    'study': ('studies', 'the studies behind the defaults (association weights)'),
    'import': ('cftrack_jax.interop.import_weights',
               'import a CenterFusion / CenterTrack PyTorch checkpoint as a run folder'),
}
# cftrack study <name>: (module whose run(args) does the work, one-line help)
_STUDIES = {
    'association': ('studies.association', 'choose the association weights on perturbed '
                    'ground truth (docs/association_study.md)'),
    'gt-ablation': ('studies.association',
                    'the five association variants on perturbed ground truth of each --root'),
    'learn-association': ('studies.learn_association',
                          'learn alpha, beta, delta through the soft association'),
    'clip-association': ('studies.clip_association',
                         'fit the association through the soft tracker on clips against frame '
                         'pairs, scored in camera and scene mode'),
    'demo-curve': ('studies.demo_curve', "mAP and AMOTA against training minutes of the "
                   "demo's set-up (or a variant of it), one devkit score per checkpoint"),
    'radar-depth': ('cftrack_jax.evaluation.radar_depth', "a trained network's depth error, primary head "
                    'against the radar secondary head, for objects with and without radar'),
    'capacity': ('studies.capacity', "scene mode's track pool: num_slots x max_age on "
                 'six-camera ground truth, noise-free and noisy, with what each pool lost'),
}
# The project's error types (module, class name): bad input, printed as one line. Only a class
# whose module is imported can have been raised, so none is imported to catch it.
_ERRORS = (
    ('cftrack_jax.data.nuscenes_reader', 'DataError'),
    ('cftrack_jax.detections.file', 'DetectionsFileError'),
    ('cftrack_jax.nuscenes.export', 'ExportError'),
    ('cftrack_jax.viz', 'VizError'),
    ('cftrack_jax.core.config_util', 'ConfigError'),
    ('cftrack_jax.training.checkpoint', 'CheckpointError'),
    ('cftrack_jax.training.trainer', 'TrainError'),
    ('cftrack_jax.tracking.tracker', 'TrackError'),
    ('cftrack_jax.nuscenes.validate', 'ResultsError'),
    ('benchmarks.suite', 'BenchError'),
    ('cftrack_jax.interop.import_weights', 'WeightsError'),
    ('cftrack_jax.interop.torch_file', 'TorchFileError'),
    ('cftrack_jax.evaluation.demo', 'DemoError'),
)


def checkout_module(name: str):
  """Imports `name` of the repository's benchmarks/ or studies/ (not installed with the package:
  they run from a checkout, whose root is put on sys.path when it is not there yet)."""
  import pathlib  # pylint: disable=g-import-not-at-top
  top = name.split('.')[0]
  if top in ('benchmarks', 'studies') and top not in sys.modules:
    root = pathlib.Path(__file__).resolve().parents[1]
    if not (root / top / '__init__.py').is_file():
      raise SystemExit(f'cftrack: {top}/ is not installed with the package: run this command '
                       'from a checkout of the repository')
    if str(root) not in sys.path:
      sys.path.append(str(root))
  return importlib.import_module(name)


def _csv(text: str) -> tuple[str, ...]:
  return tuple(t for t in text.split(',') if t)


def _add_synth(p: argparse.ArgumentParser) -> None:
  p.add_argument('--out', required=True, help='dataset root to write (DIR/v1.0-mini, ...)')
  p.add_argument('--scenes', type=int, default=10, help='number of scenes (default 10)')
  p.add_argument('--samples-per-scene', type=int, default=20,
                 help='key frames per scene at 2 Hz (default 20), give or take the spread')
  p.add_argument('--length-spread', type=int, default=1,
                 help='scenes differ in length by up to this many key frames, as nuScenes '
                 'scenes do (default 1; 0: all equal)')
  p.add_argument('--cameras', type=_csv, default=('CAM_FRONT',),
                 help='comma-separated camera channels (default CAM_FRONT)')
  from cftrack_jax.data.synth import world as synth_world  # pylint: disable=g-import-not-at-top (numpy only)
  p.add_argument('--seed', type=int, default=0)
  p.add_argument('--preset', default='default', choices=tuple(synth_world.PRESETS),
                 help="the world: 'default' (the hard one), 'demo' (objects within 40 m "
                 'ahead, sparser, a radar that sees more; README, "The demo") or \'dense\' (a '
                 'crowded street: full parking, traffic in every lane, packed sidewalks, a median '
                 'of cones and barriers; over 100 evaluable objects per sample in six cameras)')


def _add_convert(p: argparse.ArgumentParser) -> None:
  p.add_argument('--dataroot', required=True)
  p.add_argument('--version', default='v1.0-mini')
  p.add_argument('--out', required=True, help='cache folder (one file per sample and camera)')
  p.add_argument('--cameras', type=_csv, default=('CAM_FRONT',))
  p.add_argument('--config', default=None,
                 help='config whose data fields (sweeps, max_pc, ...) the cache follows '
                 '(default: the installed cftrack_jax/configs/synthetic_small.py)')


def _add_train(p: argparse.ArgumentParser) -> None:
  from cftrack_jax.core import config_util  # pylint: disable=g-import-not-at-top (imports no JAX)
  config_util.add_train_flags(p)


def _add_data_flags(p: argparse.ArgumentParser, split: str = 'mini_val') -> None:
  p.add_argument('--dataroot', required=True)
  p.add_argument('--version', default='v1.0-mini')
  p.add_argument('--split', default=split, help=f'devkit split (default {split})')


def _add_track(p: argparse.ArgumentParser) -> None:
  src = p.add_mutually_exclusive_group(required=True)
  src.add_argument('--checkpoint', help='a cftrack train workdir (its config and latest weights)')
  p.add_argument('--step', type=int, default=None,
                 help="with --checkpoint: the checkpoint step to use (default: the latest)")
  src.add_argument('--detections',
                   help="'gt': perturbed ground truth; or a nuScenes detection results JSON")
  p.add_argument('--noise', default='',
                 help='gt noise: center_px=,depth_m=,velocity_mps=,drop=,fp=,seed= (k=v,...)')
  _add_data_flags(p)
  p.add_argument('--out', required=True, help='results folder')
  p.add_argument('--config', help='config file when tracking ground truth '
                 '(default cftrack_jax/configs/synthetic_small.py)')
  p.add_argument('--scenes-per-batch', type=int, default=4,
                 help='scenes vmapped per call (default 4)')
  p.epilog = 'Any --config.key=value overrides a config field (e.g. --config.track.beta=0.1).'


def _add_eval(p: argparse.ArgumentParser) -> None:
  p.add_argument('--results', required=True, help='folder with tracking/detection_results.json')
  _add_data_flags(p)
  p.add_argument('--processes', type=int, default=None,
                 help='parallel per-class tracking evaluation (default: one per class)')
  p.add_argument('--ablation', choices=('association',),
                 help='also replay the recorded detections with each association variant')


def _add_demo(p: argparse.ArgumentParser) -> None:
  p.add_argument('--workdir', default='runs/demo', help='the run folder (default runs/demo)')
  p.add_argument('--train', action='store_true',
                 help='train cftrack_jax/configs/synthetic_small.py from scratch (within --minutes) instead '
                 'of tracking with the committed reference checkpoint')
  p.add_argument('--minutes', type=float, default=9.0,
                 help='with --train: the training time budget in minutes (default 9)')
  p.add_argument('--dataroot', help='use this nuScenes dataroot instead of synthetic data '
                 '(trains: the reference checkpoint is for the synthetic world)')
  p.add_argument('--version', default='v1.0-mini')
  p.add_argument('--world', default=None, choices=('default', 'demo'),
                 help="the synthetic world's preset: 'default' (cftrack synth's) or 'demo' "
                 '(nearer, sparser, a radar that sees more; written to WORKDIR/data_demo); '
                 "default: the reference checkpoint's, 'default' with --train")


def _add_viz(p: argparse.ArgumentParser) -> None:
  p.add_argument('--results', required=True, help='results folder or tracking_results.json')
  p.add_argument('--dataroot', required=True)
  p.add_argument('--version', default='v1.0-mini')
  p.add_argument('--scene', required=True, help='scene name, e.g. scene-0916')
  p.add_argument('--out', required=True)
  p.add_argument('--cameras', type=_csv, default=('CAM_FRONT',))
  p.add_argument('--max-frames', type=int, default=None)
  p.add_argument('--fmt', choices=('mp4', 'gif'), default='mp4')
  p.add_argument('--no-gt', dest='with_gt', action='store_false',
                 help='do not draw the ground truth')


def _add_bench(p: argparse.ArgumentParser) -> None:
  suite = checkout_module('benchmarks.suite')   # the registry: no JAX
  p.add_argument('what', choices=tuple(suite.BENCHMARKS))
  p.add_argument('--json', help='write the flat figures to this file')
  p.add_argument('--quick', action='store_true', help='fewer repetitions (smoke test)')


def _numbers(kind: type):
  """A comma-separated list of `kind` numbers ('0,4,16' -> (0.0, 4.0, 16.0))."""
  return lambda text: tuple(kind(t) for t in _csv(text))


def _join(values) -> str:
  return ','.join(f'{v:g}' for v in values)


def _add_study(p: argparse.ArgumentParser) -> None:
  study_config = checkout_module('studies.configs.association')
  c = study_config.get_config()   # the studies' settings: the flags' defaults
  noise = lambda values: ','.join(f'{k}={v:g}' for k, v in values.items())
  sub = p.add_subparsers(dest='study', required=True, metavar='STUDY')
  studies = {name: sub.add_parser(name, help=help_text, description=help_text,
                                  formatter_class=argparse.ArgumentDefaultsHelpFormatter)
             for name, (_, help_text) in _STUDIES.items()}
  for name, q in studies.items():
    q.set_defaults(study_module=_STUDIES[name][0])
    if name in ('association', 'gt-ablation', 'learn-association', 'clip-association'):
      q.epilog = 'Defaults: studies/configs/association.py.'

  q = studies['association']
  q.add_argument('--synth', default=c.synth, help='synthetic dataroot (mini_train, mini_val)')
  q.add_argument('--real', default=c.real, help="real held-out dataroot ('' to skip)")
  q.add_argument('--version', default=c.version, help='nuScenes version of both dataroots')
  q.add_argument('--out', default=c.out, help='report JSON (and the same name .md)')
  q.add_argument('--cache', default='',
                 help='JSON file of evaluated rows, reused by a rerun (e.g. runs/study/cache.json)')
  q.add_argument('--noise', default=noise(c.noise),
                 help='gt noise k=v,... (gt_detections.Noise; the seed is each run\'s)')
  q.add_argument('--seeds', type=_numbers(int), default=_join(c.seeds),
                 help='noise seeds of the held-out tables')
  q.add_argument('--search-seeds', type=_numbers(int), default=_join(c.search_seeds),
                 help='noise seeds of the search on mini_train')
  q.add_argument('--grid', default=c.grid.mode, choices=('coordinate', 'full'),
                 help='beta x delta search: coordinate (beta, then delta) or the full product')
  q.add_argument('--betas', type=_numbers(float), default=_join(c.grid.betas),
                 help='depth weights searched (m^-2)')
  q.add_argument('--deltas', type=_numbers(float), default=_join(c.grid.deltas),
                 help='velocity weights searched ((m/s)^-2)')
  q.add_argument('--ages', type=_numbers(int), default=_join(c.grid.ages),
                 help='max_age values of the coasting search')
  q.add_argument('--center-px', type=_numbers(float), default=_join(c.center_px),
                 help='the centre-noise sweep')

  q = studies['gt-ablation']
  q.add_argument('--root', action='append', required=True,
                 help='a nuScenes-layout dataroot (repeat for several)')
  q.add_argument('--version', default=c.version, help='nuScenes version')
  q.add_argument('--split', default=c.gt_ablation.split, help='devkit split')
  q.add_argument('--noise', default=noise(c.gt_ablation.noise), help='gt noise k=v,...')
  q.add_argument('--json', default='', help='also write the table (JSON) here')

  q = studies['learn-association']
  for key, what in (('center_px', 'detection and track centres (px)'),
                    ('disp_px', 'the displacement (px)'), ('depth_m', 'depths (m)'),
                    ('vel_mps', 'velocities (m/s)')):
    q.add_argument('--' + key.replace('_', '-'), type=float,
                   default=c.learn_association.noise[key], help=f'noise std of {what}')
  q.add_argument('--pairs', type=int, default=c.learn_association.pairs, help='frame pairs')
  q.add_argument('--seed', type=int, default=c.learn_association.seed, help='data seed')

  q = studies['clip-association']
  ca = c.clip_association
  q.add_argument('--synth', default=c.synth, help='six-camera synthetic dataroot (mini_train '
                 'fits, mini_val scores), e.g. cftrack synth --cameras CAM_FRONT,...')
  q.add_argument('--real', default='../shared/fixtures/nuscenes_real_6cam',
                 help="real six-camera held-out dataroot ('' to skip)")
  q.add_argument('--version', default=c.version, help='nuScenes version of both dataroots')
  q.add_argument('--out', default='runs/study/clip_association.json',
                 help='report JSON (and the same name .md)')
  q.add_argument('--modes', type=_csv, default='camera,scene', help='tracker modes')
  q.add_argument('--clip-frames', type=int, default=ca.clip_frames,
                 help='frames per clip of the clip-trained fit')
  q.add_argument('--steps', type=int, default=ca.steps, help='Adam steps per fit')
  q.add_argument('--straight-through', action='store_true',
                 help="fit with the hard tracker's values carried forward (SoftWeights)")
  q.add_argument('--state-weight', type=float, default=ca.state_weight,
                 help="scene mode: the weight of the state terms (the slots' ground-plane error "
                 'against the true centres, m) in the clip loss; 0: the assignment terms only')
  q.add_argument('--train-seeds', type=_numbers(int), default=_join(ca.train_seeds),
                 help='noise seeds of the fitted data')
  q.add_argument('--seeds', type=_numbers(int), default=_join(ca.seeds),
                 help='noise seeds of the held-out tables')

  q = studies['capacity']
  q.add_argument('--root', action='append', required=True,
                 help='a six-camera nuScenes-layout dataroot (repeat for several); its mini_val')
  q.add_argument('--version', default=c.version, help='nuScenes version')
  q.add_argument('--slots', default='128,256,512', help='num_slots values')
  q.add_argument('--ages', default='2,4,6,10,20,50', help='max_age values')
  q.add_argument('--noise', default=noise(c.noise),
                 help="the noisy rows' gt noise k=v,... (the association study's)")
  q.add_argument('--seeds', default='0', help='noise seeds of the noisy rows')
  q.add_argument('--out', default='runs/study/capacity.json',
                 help='report JSON (kept row by row; a rerun runs only new rows) and .md')

  q = studies['demo-curve']
  q.add_argument('--name', required=True, help='the run: WORKDIR/NAME')
  q.add_argument('--workdir', default='runs/demo_curve', help='runs and the shared world')
  q.add_argument('--steps', type=int, default=2400, help='training steps (lr drop at 2/3)')
  q.add_argument('--every', type=int, default=600, help='steps between scored checkpoints')
  q.add_argument('--override', action='append', default=[], metavar='KEY=VALUE',
                 help='a config override, e.g. fusion.radar=False or data.input_w=320 (repeat)')
  from cftrack_jax.data.synth import world as synth_world  # pylint: disable=g-import-not-at-top (numpy only)
  q.add_argument('--preset', default='default', choices=tuple(synth_world.PRESETS),
                 help="the synthetic world's preset (WORKDIR/world, or WORKDIR/world_PRESET "
                 'for the others)')
  q.add_argument('--dataroot', default=None,
                 help='train and score on this synthetic world instead (mini_train, mini_val)')
  q.add_argument('--export-reference', metavar='COMMIT', default=None,
                 help="then write the run's final variables and curve as the demo's reference "
                 'checkpoint (cftrack_jax/assets/demo_reference), recording COMMIT, the commit '
                 'the run trained at')

  q = studies['radar-depth']
  q.add_argument('--checkpoint', required=True, help='a training run folder (cftrack train)')
  q.add_argument('--split', default='mini_val', help='devkit split')
  q.add_argument('--dataroot', default=None, help="the run's own dataset unless given")
  q.add_argument('--version', default=None, help="the run's own version unless given")
  q.add_argument('--out', default='', help='also write the rows (JSON) here')


def _add_import(p: argparse.ArgumentParser) -> None:
  p.add_argument('--checkpoint', required=True,
                 help='a torch.save file: centerfusion_e60.pth, centernet_baseline_e170.pth, '
                 'nuScenes_3Ddetection_e140.pth, nuScenes_3Dtracking.pth or a training '
                 "script's model_*.pth")
  p.add_argument('--config', required=True,
                 help='configs/X.py describing the network to load it into')
  p.add_argument('--out', required=True,
                 help='the run folder to write (new or empty): for track --checkpoint and '
                 'train --config.init_from')
  p.add_argument('--allow-partial', action='store_true',
                 help="also import a file that fills less than 50%% of the network's parameter "
                 'and BatchNorm elements (import_weights.MIN_SHARE; e.g. one that matches none '
                 "of its keys), the rest at the config's fresh init; refused without it")
  p.epilog = 'Any --config.key=value overrides a config field (e.g. --config.model.pre_hm=false).'


_ADDERS = {'synth': _add_synth, 'convert': _add_convert, 'train': _add_train,
           'track': _add_track, 'eval': _add_eval, 'demo': _add_demo, 'viz': _add_viz,
           'bench': _add_bench, 'study': _add_study, 'import': _add_import}
# Subcommands that take free --config.key=value overrides after their flags.
_OVERRIDES = ('train', 'track', 'import')


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(prog='cftrack', description=__doc__.splitlines()[0],
                                   allow_abbrev=False)
  parser.add_argument('--debug', action='store_true',
                      help="show the Python traceback of an error (give it before the command)")
  sub = parser.add_subparsers(dest='command', required=True)
  for name, (_, help_text) in _COMMANDS.items():
    _ADDERS[name](sub.add_parser(name, help=help_text, description=help_text))
  return parser


def main(argv: list[str] | None = None) -> int:
  """Runs a command line (default sys.argv[1:]); returns its exit status.

  Ctrl-C (cftrack_jax/core/interrupts.py): the command stops, what it wrote to its --out is removed
  (synth, track, viz, import), and `cftrack <command>: interrupted` is the one line printed. The
  process's own command line (argv None) then ends with status 130 within a few seconds, even
  inside an XLA compilation; an in-process caller (argv given) gets the KeyboardInterrupt back.
  """
  own = argv is None
  argv = sys.argv[1:] if own else list(argv)
  handler = interrupts.Interrupts(interrupts.command_of(argv), install=own)
  with handler:
    try:
      parser = build_parser()
      args, rest = parser.parse_known_args(argv)
      handler.command = args.command
      overrides = [a for a in rest if a.startswith('--config.')]
      unknown = [a for a in rest if not a.startswith('--config.')]
      if unknown or (overrides and args.command not in _OVERRIDES):
        parser.error(f'unrecognized arguments: {" ".join(unknown or overrides)}')
      args.overrides = overrides
      handler.guard = interrupts.out_guard(args.command, args)
      try:
        return _dispatch(args)
      except Exception as e:  # pylint: disable=broad-except
        if args.debug or not isinstance(e, _project_errors()):
          raise
        _close_progress_bars()
        print(f'cftrack {args.command}: error: {e}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
      return handler.interrupted()


def _dispatch(args: argparse.Namespace) -> int:
  """Runs the subcommand."""
  module = checkout_module(_COMMANDS[args.command][0])
  if args.command == 'train':  # the trainer reads the flags parsed here (and args.overrides)
    return int(module.main(args, debug=args.debug) or 0)
  code = int(module.run(args) or 0)
  if args.command == 'eval' and args.ablation and code == 0:
    code = int(importlib.import_module('cftrack_jax.evaluation.ablation').run(args) or 0)
  return code


def _project_errors() -> tuple[type[BaseException], ...]:
  """The classes of _ERRORS among the imported modules."""
  found = (getattr(sys.modules.get(module), name, None) for module, name in _ERRORS)
  return tuple(cls for cls in found if cls is not None)


def _close_progress_bars() -> None:
  """Closes any live tqdm bar, so that its line does not follow the error line."""
  tqdm = sys.modules.get('tqdm')
  for bar in list(getattr(getattr(tqdm, 'tqdm', None), '_instances', ())):
    bar.close()


if __name__ == '__main__':
  sys.exit(main())
