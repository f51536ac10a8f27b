"""`cftrack convert`: nuScenes samples into the compact cache (cftrack_jax/data/convert.py)."""

from __future__ import annotations

import argparse

from cftrack_jax.cli import common

WORK = 'cftrack_jax.data.convert'   # its run(args) does the work
HELP = 'convert nuScenes samples into the compact cache'


def add_flags(p: argparse.ArgumentParser) -> None:
  p.add_argument('--dataroot', required=True)
  p.add_argument('--version', default='v1.0-mini')
  p.add_argument('--out', required=True, help='cache folder (one file per sample and camera)')
  p.add_argument('--cameras', type=common.csv, default=('CAM_FRONT',))
  p.add_argument('--config', default=None,
                 help='config whose data fields (sweeps, max_pc, ...) the cache follows '
                 '(default: the installed cftrack_jax/configs/synthetic_small.py)')
  p.add_argument('--workers', type=int, default=None,
                 help='processes converting sequences in parallel (0: one per CPU core; '
                 "default: the config's data.convert_workers)")
  p.add_argument('--shard', type=common.shard, default=(0, 1), metavar='I/N',
                 help='convert every N-th scene from the I-th (host I of N writing into one '
                 'shared --out; the shards together make the one-run cache, byte for byte)')

