"""The `cftrack` command line: one subcommand per stage (see README.md for every flag).

Each subcommand's work lives in its module's `run(args) -> int`; this file only parses flags and
imports that module lazily, so `cftrack synth` never pays for importing JAX.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> (module whose run(args) does the work, one-line help)
_COMMANDS = {
    'synth': ('cftrack_jax.data.synth', 'write a synthetic world as a nuScenes dataset'),
    'convert': ('cftrack_jax.data.convert', 'convert nuScenes samples into the compact cache'),
}


def _csv(text: str) -> tuple[str, ...]:
  return tuple(t for t in text.split(',') if t)


def _add_synth(p: argparse.ArgumentParser) -> None:
  p.add_argument('--out', required=True, help='dataset root to write (DIR/v1.0-mini, ...)')
  p.add_argument('--scenes', type=int, default=10, help='number of scenes (default 10)')
  p.add_argument('--samples-per-scene', type=int, default=20,
                 help='key frames per scene at 2 Hz (default 20)')
  p.add_argument('--cameras', type=_csv, default=('CAM_FRONT',),
                 help='comma-separated camera channels (default CAM_FRONT)')
  p.add_argument('--seed', type=int, default=0)


def _add_convert(p: argparse.ArgumentParser) -> None:
  p.add_argument('--dataroot', required=True)
  p.add_argument('--version', default='v1.0-mini')
  p.add_argument('--out', required=True, help='cache folder (one file per sample and camera)')
  p.add_argument('--cameras', type=_csv, default=('CAM_FRONT',))
  p.add_argument('--config', default='configs/synthetic_small.py',
                 help='config whose data fields (sweeps, max_pc, ...) the cache follows')


_ADDERS = {'synth': _add_synth, 'convert': _add_convert}


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(prog='cftrack', description=__doc__.splitlines()[0])
  sub = parser.add_subparsers(dest='command', required=True)
  for name, (_, help_text) in _COMMANDS.items():
    _ADDERS[name](sub.add_parser(name, help=help_text, description=help_text))
  return parser


def main(argv: list[str] | None = None) -> int:
  args = build_parser().parse_args(argv)
  module = importlib.import_module(_COMMANDS[args.command][0])
  return int(module.run(args) or 0)


if __name__ == '__main__':
  sys.exit(main())
