"""`cftrack track`: track every scene of a split, export nuScenes results
(cftrack_jax/evaluation/track.py)."""

from __future__ import annotations

import argparse

from cftrack_jax.cli import common

WORK = 'cftrack_jax.evaluation.track'   # its run(args) does the work
HELP = 'track every scene of a split and export nuScenes results'
OVERRIDES = True


def add_flags(p: argparse.ArgumentParser) -> None:
  src = p.add_mutually_exclusive_group(required=True)
  src.add_argument('--checkpoint', help='a cftrack train workdir (its config and latest weights)')
  p.add_argument('--step', type=int, default=None,
                 help="with --checkpoint: the checkpoint step to use (default: the latest)")
  src.add_argument('--detections',
                   help="'gt': perturbed ground truth; or a nuScenes detection results JSON")
  p.add_argument('--noise', default='',
                 help='gt noise: center_px=,depth_m=,velocity_mps=,drop=,fp=,seed= (k=v,...)')
  common.add_data_flags(p)
  p.add_argument('--out', required=True, help='results folder')
  p.add_argument('--config', help='config file when tracking ground truth '
                 '(default cftrack_jax/configs/synthetic_small.py)')
  p.add_argument('--scenes-per-batch', type=int, default=4,
                 help='scenes vmapped per call (default 4)')
  p.epilog = common.overrides_epilog('--config.track.beta=0.1')

