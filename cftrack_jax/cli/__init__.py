"""The `cftrack` command line: one subcommand per stage (see README.md for every flag).

Each subcommand is a module of this package (COMMANDS): its HELP, `add_flags(parser)`, and
WORK, the module whose `run(args) -> int` does the work (or a `run(args)` of its own); that is
imported only to run, so that `cftrack synth` never pays for importing JAX. A subcommand with
OVERRIDES = True also takes `--config.key=value` overrides of its --config after its flags
(args.overrides). The project's errors (bad input: any cftrack_jax.core.errors.CftrackError)
raised by a subcommand are printed here as one line, `cftrack <command>: error: <message>`, with
exit status 2; `cftrack --debug <command> ...` shows their traceback instead.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
import importlib
import pathlib
import sys

from cftrack_jax.core import errors
from cftrack_jax.core import interrupts

# subcommand -> its module in this package, in the order of `cftrack --help`
COMMANDS = {'synth': 'synth', 'convert': 'convert', 'train': 'train', 'track': 'track',
            'eval': 'eval', 'demo': 'demo', 'viz': 'viz', 'bench': 'bench', 'study': 'study',
            'import': 'import_'}
# The repository root of a checkout (benchmarks/, studies/ beside the package).
CHECKOUT = pathlib.Path(__file__).resolve().parents[2]


def in_checkout(top: str) -> bool:
  """Whether the repository's top-level folder `top` (benchmarks, studies) is here: a checkout
  has it, an installed package does not."""
  return top in sys.modules or (CHECKOUT / top / '__init__.py').is_file()


def checkout_module(name: str):
  """Imports `name` of the repository's benchmarks/ or studies/ (not installed with the package:
  they run from a checkout, whose root is put on sys.path when it is not there yet)."""
  top = name.split('.')[0]
  if top in ('benchmarks', 'studies') and top not in sys.modules:
    if not (CHECKOUT / top / '__init__.py').is_file():
      raise SystemExit(f'cftrack: {top}/ is not installed with the package: run this command '
                       'from a checkout of the repository')
    if str(CHECKOUT) not in sys.path:
      sys.path.append(str(CHECKOUT))
  return importlib.import_module(name)


def command_module(command: str):
  """The module of subcommand `command` (cftrack_jax/cli/<module>.py)."""
  return importlib.import_module(f'{__name__}.{COMMANDS[command]}')


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(prog='cftrack', description=__doc__.splitlines()[0],
                                   allow_abbrev=False)
  parser.add_argument('--debug', action='store_true',
                      help="show the Python traceback of an error (give it before the command)")
  sub = parser.add_subparsers(dest='command', required=True)
  for name in COMMANDS:
    module = command_module(name)
    module.add_flags(sub.add_parser(name, help=module.HELP, description=module.HELP))
  return parser


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
  """The command line `argv` (without the program) parsed, args.overrides its --config.key=value
  overrides; they are a usage error (SystemExit 2, as is any unknown argument) for a subcommand
  without OVERRIDES."""
  parser = build_parser()
  args, rest = parser.parse_known_args(argv)
  overrides = [a for a in rest if a.startswith('--config.')]
  unknown = [a for a in rest if not a.startswith('--config.')]
  if unknown or (overrides and not getattr(command_module(args.command), 'OVERRIDES', False)):
    parser.error(f'unrecognized arguments: {" ".join(unknown or overrides)}')
  args.overrides = overrides
  return args


def main(argv: list[str] | None = None) -> int:
  """Runs a command line (default sys.argv[1:]); returns its exit status.

  Ctrl-C (cftrack_jax/core/interrupts.py): the command stops, what it wrote to its --out is removed
  (synth, track, viz, import), and `cftrack <command>: interrupted` is the one line printed. The
  process's own command line (argv None) then ends with status 130 within a few seconds, even
  inside an XLA compilation; an in-process caller (argv given) gets the KeyboardInterrupt back.
  """
  own = argv is None
  argv = sys.argv[1:] if own else list(argv)
  handler = interrupts.Interrupts(interrupts.command_of(argv), install=own)
  with handler:
    try:
      args = parse_args(argv)
      handler.command = args.command
      handler.guard = interrupts.out_guard(args.command, args)
      try:
        return _run(command_module(args.command), args)
      except errors.CftrackError as e:
        if args.debug:
          raise
        _close_progress_bars()
        print(f'cftrack {args.command}: error: {e}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
      return handler.interrupted()


def _run(module, args: argparse.Namespace) -> int:
  """Runs the subcommand of `module`: its run(args), or its WORK module's."""
  run = getattr(module, 'run', None) or checkout_module(module.WORK).run
  return int(run(args) or 0)


def _close_progress_bars() -> None:
  """Closes any live tqdm bar, so that its line does not follow the error line."""
  tqdm = sys.modules.get('tqdm')
  for bar in list(getattr(getattr(tqdm, 'tqdm', None), '_instances', ())):
    bar.close()
