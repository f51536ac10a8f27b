"""`cftrack synth`: a synthetic world written as a nuScenes dataset (cftrack_jax/data/synth)."""

from __future__ import annotations

import argparse

from cftrack_jax.cli import common

WORK = 'cftrack_jax.data.synth'   # its run(args) does the work
HELP = 'write a synthetic world as a nuScenes dataset'


def add_flags(p: argparse.ArgumentParser) -> None:
  p.add_argument('--out', required=True, help='dataset root to write (DIR/v1.0-mini, ...)')
  p.add_argument('--scenes', type=int, default=10, help='number of scenes (default 10)')
  p.add_argument('--samples-per-scene', type=int, default=20,
                 help='key frames per scene at 2 Hz (default 20), give or take the spread')
  p.add_argument('--length-spread', type=int, default=1,
                 help='scenes differ in length by up to this many key frames, as nuScenes '
                 'scenes do (default 1; 0: all equal)')
  p.add_argument('--cameras', type=common.csv, default=('CAM_FRONT',),
                 help='comma-separated camera channels (default CAM_FRONT)')
  # pylint: disable-next=g-import-not-at-top (numpy only, and only to parse)
  from cftrack_jax.data.synth import world as synth_world
  p.add_argument('--seed', type=int, default=0)
  p.add_argument('--split', default='',
                 help='also write v1.0-mini/splits.json with every scene in this custom split '
                 '(`cftrack track/eval --split NAME`: a held-out set larger than mini_val)')
  p.add_argument('--preset', default='default', choices=tuple(synth_world.PRESETS),
                 help="the world: 'default' (the hard one), 'demo' (objects within 40 m "
                 'ahead, sparser, a radar that sees more; README, "The demo") or \'dense\' (a '
                 'crowded street: full parking, traffic in every lane, packed sidewalks, a median '
                 'of cones and barriers; over 100 evaluable objects per sample in six cameras)')

