"""`cftrack demo`: synthetic data -> train -> track -> evaluate -> pictures
(cftrack_jax/evaluation/demo.py)."""

from __future__ import annotations

import argparse

WORK = 'cftrack_jax.evaluation.demo'   # its run(args) does the work
HELP = 'synthetic data -> train -> track -> evaluate -> pictures'


def add_flags(p: argparse.ArgumentParser) -> None:
  p.add_argument('--workdir', default='runs/demo', help='the run folder (default runs/demo)')
  p.add_argument('--train', action='store_true',
                 help='train cftrack_jax/configs/synthetic_small.py from scratch (within '
                 '--minutes) instead of tracking with the committed reference checkpoint')
  p.add_argument('--minutes', type=float, default=9.0,
                 help='with --train: the training time budget in minutes (default 9)')
  p.add_argument('--dataroot', help='use this nuScenes dataroot instead of synthetic data '
                 '(trains: the reference checkpoint is for the synthetic world)')
  p.add_argument('--version', default='v1.0-mini')
  p.add_argument('--world', default=None, choices=('default', 'demo'),
                 help="the synthetic world's preset: 'default' (cftrack synth's) or 'demo' "
                 '(nearer, sparser, a radar that sees more; written to WORKDIR/data_demo); '
                 "default: the reference checkpoint's, 'default' with --train")

