"""Flag types and flag groups that several subcommands share."""

from __future__ import annotations

import argparse


def csv(text: str) -> tuple[str, ...]:
  """A comma-separated list ('CAM_FRONT,CAM_BACK' -> ('CAM_FRONT', 'CAM_BACK'))."""
  return tuple(t for t in text.split(',') if t)


def shard(text: str) -> tuple[int, int]:
  """'I/N' -> (I, N) with 0 <= I < N: host I of N (the I-th of every N scenes)."""
  try:
    i, n = (int(x) for x in text.split('/'))
  except ValueError:
    raise argparse.ArgumentTypeError(f'expected I/N (host I of N, 0 <= I < N), got {text!r}'
                                     ) from None
  if not 0 <= i < n:
    raise argparse.ArgumentTypeError(f'expected I/N with 0 <= I < N, got {text!r}')
  return i, n


def add_data_flags(p: argparse.ArgumentParser, split: str = 'mini_val') -> None:
  """--dataroot, --version and --split of a command that reads one split of a dataset."""
  p.add_argument('--dataroot', required=True)
  p.add_argument('--version', default='v1.0-mini')
  p.add_argument('--split', default=split, help=f'devkit split (default {split})')


def overrides_epilog(example: str) -> str:
  """The help's line on the --config.key=value overrides of a command's --config."""
  return f'Any --config.key=value overrides a config field (e.g. {example}).'
