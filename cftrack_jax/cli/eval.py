"""`cftrack eval`: the devkit's TrackingEval / DetectionEval of results
(cftrack_jax/evaluation/evaluate.py; --ablation: cftrack_jax/evaluation/ablation.py)."""

from __future__ import annotations

import argparse

from cftrack_jax.cli import common

HELP = "evaluate results with the devkit's TrackingEval/DetectionEval"


def add_flags(p: argparse.ArgumentParser) -> None:
  p.add_argument('--results', required=True, help='folder with tracking/detection_results.json')
  common.add_data_flags(p)
  p.add_argument('--processes', type=int, default=None,
                 help='parallel per-class tracking evaluation (default: one per class)')
  p.add_argument('--ablation', choices=('association',),
                 help='also replay the recorded detections with each association variant')


def run(args: argparse.Namespace) -> int:
  from cftrack_jax.evaluation import evaluate  # pylint: disable=g-import-not-at-top
  code = int(evaluate.run(args) or 0)
  if args.ablation and code == 0:
    from cftrack_jax.evaluation import ablation  # pylint: disable=g-import-not-at-top
    code = int(ablation.run(args) or 0)
  return code
