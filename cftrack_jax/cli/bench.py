"""`cftrack bench`: the benchmarks against the reference procedures (benchmarks/, a checkout's)."""

from __future__ import annotations

import argparse

from cftrack_jax import cli

WORK = 'benchmarks.suite'   # its run(args) does the work
HELP = 'benchmarks against the reference procedures'


def add_flags(p: argparse.ArgumentParser) -> None:
  suite = cli.checkout_module(WORK)   # the registry: no JAX
  p.add_argument('what', choices=tuple(suite.BENCHMARKS))
  p.add_argument('--json', help='write the flat figures to this file')
  p.add_argument('--quick', action='store_true', help='fewer repetitions (smoke test)')

