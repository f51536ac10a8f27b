"""`cftrack train`: train a config, resuming its workdir (cftrack_jax/training/cftrack_task.py)."""

from __future__ import annotations

import argparse

HELP = 'train a config (resumes its workdir)'
OVERRIDES = True


def add_flags(p: argparse.ArgumentParser) -> None:
  from cftrack_jax.core import config_util  # pylint: disable=g-import-not-at-top (imports no JAX)
  config_util.add_train_flags(p)


def run(args: argparse.Namespace) -> int:
  """The trainer reads the flags parsed here (and args.overrides) and prints its own errors."""
  from cftrack_jax.training import cftrack_task  # pylint: disable=g-import-not-at-top
  return int(cftrack_task.main(args, debug=args.debug) or 0)
