"""`cftrack study NAME`: the studies behind the defaults (studies/, a checkout's).

Every study takes `--config FILE`, its settings (default: its config under studies/configs/;
demo-curve's: the demo's experiment config, cftrack_jax/configs/synthetic_small.py), and
`--config.key=value` overrides of them (cftrack_jax/core/config_util.py). Its other flags name
what the run reads and writes: dataroots, --out, --workdir, --name, ... A relative --config
that is not found from the current folder is looked up in the checkout.
"""

from __future__ import annotations

import argparse
import pathlib

from cftrack_jax import cli
from cftrack_jax.cli import common

HELP = 'the studies behind the defaults (association weights, track pool, demo curve, ...)'
OVERRIDES = True

_ASSOCIATION = 'studies/configs/association.py'
# cftrack study NAME: (module whose run(args) does the work, default --config, an override for
# the help, one-line help)
STUDIES = {
    'association': ('studies.association', _ASSOCIATION, '--config.grid.mode=full',
                    'choose the association weights on perturbed ground truth '
                    '(docs/association_study.md)'),
    'gt-ablation': ('studies.association', _ASSOCIATION, '--config.gt_ablation.split=mini_train',
                    'the five association variants on perturbed ground truth of each --root'),
    'learn-association': ('studies.learn_association', _ASSOCIATION,
                          '--config.learn_association.noise.center_px=2',
                          'learn alpha, beta, delta through the soft association'),
    'clip-association': ('studies.clip_association', _ASSOCIATION,
                         '--config.clip_association.modes=scene',
                         'fit the association through the soft tracker on clips against frame '
                         'pairs, scored in camera and scene mode'),
    'demo-curve': ('studies.demo_curve', 'synthetic_small', '--config.data.input_w=320',
                   "mAP and AMOTA against training minutes of the demo's set-up (or a variant "
                   'of it), one devkit score per checkpoint'),
    'radar-depth': ('cftrack_jax.evaluation.radar_depth', 'studies/configs/radar_depth.py',
                    '--config.split=mini_train', "a trained network's depth error, primary head "
                    'against the radar secondary head, for objects with and without radar'),
    'scale': ('studies.scale', 'studies/configs/scale.py', '--config.sizes=15,50,150',
              'synth, convert, track and eval of val-sized synthetic worlds at several sizes: '
              'wall time and peak memory of each stage, and their growth'),
    'heldout': ('studies.heldout', 'studies/configs/heldout.py', '--config.mode=scene',
                'trained checkpoints tracked and scored on held-out synthetic worlds: devkit '
                'metrics as mean and spread over the worlds, the association ablation on the '
                "network's own detections"),
    'capacity': ('studies.capacity', 'studies/configs/capacity.py', '--config.slots=256',
                 "scene mode's track pool: num_slots x max_age on six-camera ground truth, "
                 'noise-free and noisy, with what each pool lost'),
}


def config_file(text: str) -> str:
  """--config: a path as given when it exists from here, else the checkout's file of that
  relative path when there is one, else as given (an installed config's name)."""
  path = pathlib.Path(text)
  if path.is_file() or path.is_absolute() or not (cli.CHECKOUT / path).is_file():
    return text
  return str(cli.CHECKOUT / path)


def _add_dataroots(q: argparse.ArgumentParser, real: str) -> None:
  q.add_argument('--synth', default='runs/synth', help='synthetic dataroot (mini_train, mini_val)')
  q.add_argument('--real', default=real, help="real held-out dataroot ('' to skip)")
  q.add_argument('--version', default='v1.0-mini', help='nuScenes version of the dataroots')


def _add_roots(q: argparse.ArgumentParser, help_text: str) -> None:
  q.add_argument('--root', action='append', required=True, help=help_text)
  q.add_argument('--version', default='v1.0-mini', help='nuScenes version')


def add_flags(p: argparse.ArgumentParser) -> None:
  sub = p.add_subparsers(dest='study', required=True, metavar='STUDY')
  studies = {}
  for name, (module, config, example, help_text) in STUDIES.items():
    q = studies[name] = sub.add_parser(name, help=help_text, description=help_text,
                                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    q.set_defaults(study_module=module)
    q.add_argument('--config', type=config_file, default=config,
                   help="the study's settings: a config file (get_config()) or an installed "
                   "config's name")
    q.epilog = common.overrides_epilog(example)

  q = studies['association']
  _add_dataroots(q, real='../shared/fixtures/nuscenes_real')
  q.add_argument('--out', default='runs/study/study.json',
                 help='report JSON (and the same name .md)')
  q.add_argument('--cache', default='',
                 help='JSON file of evaluated rows, reused by a rerun (e.g. runs/study/cache.json)')

  q = studies['gt-ablation']
  _add_roots(q, 'a nuScenes-layout dataroot (repeat for several)')
  q.add_argument('--json', default='', help='also write the table (JSON) here')

  q = studies['clip-association']
  _add_dataroots(q, real='../shared/fixtures/nuscenes_real_6cam')
  q.add_argument('--out', default='runs/study/clip_association.json',
                 help='report JSON (and the same name .md)')

  q = studies['capacity']
  _add_roots(q, 'a six-camera nuScenes-layout dataroot (repeat for several); its mini_val')
  q.add_argument('--out', default='runs/study/capacity.json',
                 help='report JSON (kept row by row; a rerun runs only new rows) and .md')

  q = studies['scale']
  q.add_argument('--workdir', default='runs/scale', help='the worlds, caches, results and '
                 'scale.json')

  q = studies['heldout']
  q.add_argument('--workdir', default='runs/heldout',
                 help='the worlds, their caches, the results and heldout.json / .md')
  q.add_argument('--checkpoint', action='append', metavar='NAME=RUN',
                 help='a cftrack train run folder to score, named in the tables (repeat)')

  q = studies['demo-curve']
  q.add_argument('--name', required=True, help='the run: WORKDIR/NAME')
  q.add_argument('--workdir', default='runs/demo_curve', help='runs and the shared world')
  q.add_argument('--steps', type=int, default=2400, help='training steps (lr drop at 2/3)')
  q.add_argument('--every', type=int, default=600, help='steps between scored checkpoints')
  # pylint: disable-next=g-import-not-at-top (numpy only, and only to parse)
  from cftrack_jax.data.synth import world as synth_world
  q.add_argument('--preset', default='default', choices=tuple(synth_world.PRESETS),
                 help="the synthetic world's preset (WORKDIR/world, or WORKDIR/world_PRESET "
                 'for the others)')
  q.add_argument('--dataroot', default=None,
                 help='train and score on this synthetic world instead (mini_train, mini_val)')
  q.add_argument('--export-reference', metavar='COMMIT', default=None,
                 help="then write the run's final variables and curve as the demo's reference "
                 'checkpoint (cftrack_jax/assets/demo_reference), recording COMMIT, the commit '
                 'the run trained at (the demo\'s --config only)')

  q = studies['radar-depth']
  q.add_argument('--checkpoint', required=True, help='a training run folder (cftrack train)')
  q.add_argument('--dataroot', default=None, help="the run's own dataset unless given")
  q.add_argument('--version', default=None, help="the run's own version unless given")
  q.add_argument('--out', default='', help='also write the rows (JSON) here')


def run(args: argparse.Namespace) -> int:
  return int(cli.checkout_module(args.study_module).run(args) or 0)
