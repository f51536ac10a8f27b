"""`cftrack study NAME`: the studies behind the defaults (studies/, a checkout's)."""

from __future__ import annotations

import argparse

from cftrack_jax import cli
from cftrack_jax.cli import common

HELP = 'the studies behind the defaults (association weights, track pool, demo curve, ...)'

# cftrack study <name>: (module whose run(args) does the work, one-line help)
STUDIES = {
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
    'radar-depth': ('cftrack_jax.evaluation.radar_depth', "a trained network's depth error, "
                    'primary head against the radar secondary head, for objects with and '
                    'without radar'),
    'capacity': ('studies.capacity', "scene mode's track pool: num_slots x max_age on "
                 'six-camera ground truth, noise-free and noisy, with what each pool lost'),
}


def _numbers(kind: type):
  """A comma-separated list of `kind` numbers ('0,4,16' -> (0.0, 4.0, 16.0))."""
  return lambda text: tuple(kind(t) for t in common.csv(text))


def _join(values) -> str:
  return ','.join(f'{v:g}' for v in values)


def add_flags(p: argparse.ArgumentParser) -> None:
  study_config = cli.checkout_module('studies.configs.association')
  c = study_config.get_config()   # the studies' settings: the flags' defaults
  noise = lambda values: ','.join(f'{k}={v:g}' for k, v in values.items())
  sub = p.add_subparsers(dest='study', required=True, metavar='STUDY')
  studies = {name: sub.add_parser(name, help=help_text, description=help_text,
                                  formatter_class=argparse.ArgumentDefaultsHelpFormatter)
             for name, (_, help_text) in STUDIES.items()}
  for name, q in studies.items():
    q.set_defaults(study_module=STUDIES[name][0])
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
  q.add_argument('--modes', type=common.csv, default='camera,scene', help='tracker modes')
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
                 'the run trained at')

  q = studies['radar-depth']
  q.add_argument('--checkpoint', required=True, help='a training run folder (cftrack train)')
  q.add_argument('--split', default='mini_val', help='devkit split')
  q.add_argument('--dataroot', default=None, help="the run's own dataset unless given")
  q.add_argument('--version', default=None, help="the run's own version unless given")
  q.add_argument('--out', default='', help='also write the rows (JSON) here')


def run(args: argparse.Namespace) -> int:
  return int(cli.checkout_module(args.study_module).run(args) or 0)
