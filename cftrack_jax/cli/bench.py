"""`cftrack bench`: the benchmarks against the reference procedures (benchmarks/, a checkout's)."""

from __future__ import annotations

import argparse

from cftrack_jax import cli

WORK = 'benchmarks.suite'   # its run(args) does the work
HELP = 'benchmarks against the reference procedures'


def add_flags(p: argparse.ArgumentParser) -> None:
  # The registry (no JAX) names the choices; an installed package without benchmarks/ still
  # parses every other command, and `cftrack bench` then says that it needs a checkout.
  names = (tuple(cli.checkout_module(WORK).BENCHMARKS) if cli.in_checkout('benchmarks')
           else None)
  p.add_argument('what', choices=names)
  p.add_argument('--json', help='write the flat figures to this file')
  p.add_argument('--quick', action='store_true', help='fewer repetitions (smoke test)')

