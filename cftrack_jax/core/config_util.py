"""Experiment configs: load a config (an installed name or a .py file), apply `--config.key=value`
overrides, save the result.

A config file is a Python module with `get_config() -> ml_collections.ConfigDict`. Overrides
name a (nested) existing key and are parsed against the type of the value already there, so
`--config.train.lr_steps=40,55` gives the tuple (40, 55), `--config.model.pre_hm=false` the bool
False and `--config.learning_rate=1e-4` a float; a key that does not exist, or a value that does
not parse as the existing type, is a `ConfigError` naming both; so is a value that `check_values`
refuses (VALUE_CHECKS: data.cameras empty or with a camera twice, loss.clip_frames 1 or
negative), whether it comes from the file or an override. The resolved config is written to
the workdir as `config.json` so every run records exactly what it ran; `read_run_config` reads
it back, naming the file when it is broken.
"""

from __future__ import annotations

import argparse
import ast
from collections.abc import Sequence
import dataclasses
import importlib.util
import json
import os
import pathlib
import sys
from typing import Any

import ml_collections

from cftrack_jax.core import errors

_TRUE = ('true', '1', 'yes', 'on')
_FALSE = ('false', '0', 'no', 'off')


class ConfigError(errors.CftrackError, ValueError):
  """A config file, key or value that cannot be used (the message names which)."""


CONFIGS_DIR = pathlib.Path(__file__).resolve().parents[1] / 'configs'   # the installed configs


def installed_configs() -> tuple[str, ...]:
  """Names of the configs that ship with the package (cftrack_jax/configs/NAME.py)."""
  return tuple(sorted(p.stem for p in CONFIGS_DIR.glob('*.py') if p.stem != '__init__'))


def config_path(name_or_path: str | os.PathLike) -> pathlib.Path:
  """The file of a config given by path (`my_configs/x.py`) or by an installed config's name
  (`paper_nuscenes`: cftrack_jax/configs/paper_nuscenes.py). Raises ConfigError naming both
  when neither exists."""
  path = pathlib.Path(name_or_path)
  if path.is_file():
    return path
  text = str(name_or_path)
  if '/' not in text and not text.endswith('.py') and (CONFIGS_DIR / f'{text}.py').is_file():
    return CONFIGS_DIR / f'{text}.py'
  raise ConfigError(f'config file {text!r} does not exist (a path to a .py file, or one of the '
                    f'installed configs: {", ".join(installed_configs())})')


def load_config(path: str | os.PathLike) -> ml_collections.ConfigDict:
  """Imports the config `path` (a .py file, or an installed config's name) and returns its
  `get_config()`."""
  path = config_path(path)
  name = f'_cftrack_config_{path.stem}'
  spec = importlib.util.spec_from_file_location(name, path)
  module = importlib.util.module_from_spec(spec)
  sys.modules[name] = module  # dataclasses in the file look their module up
  spec.loader.exec_module(module)
  if not hasattr(module, 'get_config'):
    raise ConfigError(f'config file {str(path)!r} defines no get_config()')
  cfg = module.get_config()
  if not isinstance(cfg, ml_collections.ConfigDict):
    raise ConfigError(f'{str(path)!r}: get_config() returned {type(cfg).__name__}, '
                      'expected ml_collections.ConfigDict')
  return cfg


def _parse_scalar(key: str, text: str, like: Any) -> Any:
  """Parses `text` as the type of `like` (bool, int, float, str or None)."""
  try:
    if isinstance(like, bool):
      low = text.strip().lower()
      if low in _TRUE:
        return True
      if low in _FALSE:
        return False
      raise ValueError('not a bool')
    if isinstance(like, int):
      return int(text)
    if isinstance(like, float):
      return float(text)
    if isinstance(like, str):
      return text
    # None or another type: a Python literal if it is one, else the string itself.
    try:
      return ast.literal_eval(text)
    except (ValueError, SyntaxError):
      return text
  except ValueError:
    raise ConfigError(f'--config.{key}={text!r}: expected {type(like).__name__} '
                      f'(current value {like!r})') from None


def _parse_number(key: str, text: str) -> int | float:
  try:
    return int(text)
  except ValueError:
    try:
      return float(text)
    except ValueError:
      raise ConfigError(f'--config.{key}: element {text!r} is not a number') from None


def parse_value(key: str, text: str, like: Any) -> Any:
  """Parses the override text of `key` against its current value `like`.

  Tuples and lists accept `a,b,c`, `(a, b)` or `[a, b]` (`()` / `''` = empty); elements are
  parsed as the type of the current first element (as a literal when the tuple is empty);
  numeric tuples take ints and floats alike (`lr_steps` holds epochs or fractions).
  """
  if isinstance(like, (tuple, list)):
    body = text.strip()
    if body[:1] in '([' and body[-1:] in ')]':
      body = body[1:-1]
    parts = [p.strip() for p in body.split(',') if p.strip()]
    elem = like[0] if len(like) else None
    if isinstance(elem, (int, float)) and not isinstance(elem, bool):
      values = [_parse_number(key, p) for p in parts]
    else:
      values = [_parse_scalar(key, p, elem) for p in parts]
    return type(like)(values)
  return _parse_scalar(key, text, like)


def set_override(cfg: ml_collections.ConfigDict, key: str, text: str) -> None:
  """Sets `cfg.<key>` (dotted, nested) from the string `text`, in place."""
  *parents, leaf = key.split('.')
  node = cfg
  for i, name in enumerate(parents):
    if not isinstance(node, ml_collections.ConfigDict) or name not in node:
      raise ConfigError(f'--config.{key}={text!r}: unknown key '
                        f'{".".join(parents[:i + 1])!r}')
    node = node[name]
  if not isinstance(node, ml_collections.ConfigDict) or leaf not in node:
    raise ConfigError(f'--config.{key}={text!r}: unknown key {key!r}')
  like = node[leaf]
  if isinstance(like, ml_collections.ConfigDict):
    raise ConfigError(f'--config.{key}={text!r}: {key!r} is a group of keys, not a value')
  value = parse_value(key, text, like)
  with node.ignore_type():
    node[leaf] = value


def apply_overrides(cfg: ml_collections.ConfigDict,
                    overrides: Sequence[str]) -> ml_collections.ConfigDict:
  """Applies `key=value` strings (a leading `--config.` is optional) to a copy of `cfg`."""
  cfg = cfg.copy_and_resolve_references()
  for item in overrides:
    body = item[len('--config.'):] if item.startswith('--config.') else item
    if '=' not in body:
      raise ConfigError(f'override {item!r} is not of the form --config.key=value')
    key, text = body.split('=', 1)
    set_override(cfg, key.strip(), text)
  check_values(cfg)
  return cfg


def _cameras_problem(value: Any) -> str | None:
  if not isinstance(value, (tuple, list)) or not value:
    return 'must name at least one camera channel (e.g. CAM_FRONT or CAM_FRONT,CAM_BACK)'
  bad = next((c for c in value if not isinstance(c, str) or not c), None)
  if bad is not None:
    return f'{bad!r} is not a camera channel name'
  twice = next((c for i, c in enumerate(value) if c in value[:i]), None)
  if twice is not None:
    return f'{twice!r} appears {list(value).count(twice)} times; list each camera once'
  return None


def _clip_frames_problem(value: Any) -> str | None:
  if isinstance(value, int) and not isinstance(value, bool) and (value == 0 or value >= 2):
    return None
  return ('must be 0 (the frame-pair loss) or an integer >= 2 (frames per training clip; one '
          'frame is no clip)')


# Keys whose value is checked wherever a config enters (apply_overrides): dotted key -> the
# problem of a value (None: fine). A config without the key (e.g. a toy task's) is not checked.
VALUE_CHECKS = {'data.cameras': _cameras_problem, 'loss.clip_frames': _clip_frames_problem}


def check_values(cfg: ml_collections.ConfigDict) -> None:
  """Raises ConfigError, quoting the key and the value, for a VALUE_CHECKS key of `cfg` whose
  value is not allowed: data.cameras empty or naming a camera twice (each frame would be run
  once per copy), loss.clip_frames 1 or negative (it would train as the pair loss)."""
  for key, problem in VALUE_CHECKS.items():
    section, leaf = key.split('.')
    node = cfg.get(section)
    if not isinstance(node, (ml_collections.ConfigDict, dict)) or leaf not in node:
      continue
    why = problem(node[leaf])
    if why:
      raise ConfigError(f'config key {key} = {node[leaf]!r}: {why}')


def longest_scene(dataroot: str | os.PathLike, version: str, split: str | None) -> int | None:
  """The most samples (key frames) of any scene of `split` ('' / 'all': every scene) in the
  dataroot's scene table, or None when the table cannot be read or holds no scene of the split
  (the data reader then says why)."""
  path = pathlib.Path(dataroot) / version / 'scene.json'
  try:
    scenes = json.loads(path.read_text())
    names = None
    if split not in (None, '', 'all'):
      from nuscenes.utils import splits  # pylint: disable=g-import-not-at-top (heavy)
      names = set(splits.create_splits_scenes().get(split, ()))
    lengths = [int(s['nbr_samples']) for s in scenes if names is None or s['name'] in names]
  except (OSError, ValueError, TypeError, KeyError, AttributeError):
    return None
  return max(lengths) if lengths else None


def check_clip_frames(cfg: ml_collections.ConfigDict) -> None:
  """Raises ConfigError naming loss.clip_frames and the longest scene when no scene of the
  training split (data.train_split of cfg.dataroot) holds clip_frames samples: the training
  stream would have no clip at all. A config without clips (or without a dataroot) passes."""
  clip = (cfg.get('loss') or {}).get('clip_frames', 0)
  data = cfg.get('data') or {}
  if not isinstance(clip, int) or clip < 2 or not cfg.get('dataroot'):
    return
  split = data.get('train_split')
  longest = longest_scene(cfg.dataroot, cfg.get('version', 'v1.0-mini'), split)
  if longest is not None and longest < clip:
    raise ConfigError(
        f'config key loss.clip_frames = {clip}: longer than every scene of data.train_split '
        f'{split!r} in {cfg.dataroot} (the longest has {longest} samples); a clip is '
        f'clip_frames consecutive frames of one scene: use at most {longest}')


# Run-length keys of a training config: key -> (smallest value allowed, what the value means).
_RUN_KEYS = {'batch_size': (1, 'the global batch, in examples'),
             'total_steps': (0, 'train steps; 0 = train.epochs * steps per epoch')}


def check_run_config(cfg: ml_collections.ConfigDict) -> None:
  """Raises ConfigError, quoting the key and the value, unless batch_size is an integer >= 1
  and total_steps an integer >= 0, the VALUE_CHECKS keys hold allowed values and a training
  clip (loss.clip_frames) fits the longest scene of the training split (check_clip_frames)."""
  for key, (least, meaning) in _RUN_KEYS.items():
    value = cfg.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
      raise ConfigError(f'config key {key} = {value!r}: must be an integer >= {least} '
                        f'({meaning})')
  check_values(cfg)
  check_clip_frames(cfg)


def check_workdir(workdir: str | os.PathLike) -> None:
  """Raises ConfigError naming the path unless `workdir` is a folder or can be made one (no
  file stands at it or at one of its parents)."""
  path = pathlib.Path(workdir)
  while not path.exists() and path != path.parent:
    path = path.parent
  if path.exists() and not path.is_dir():
    where = '' if path == pathlib.Path(workdir) else f' ({path} is)'
    raise ConfigError(f'--workdir {str(workdir)!r}: a file, not a folder{where}')


# The flags of `cftrack train`, declared once (add_train_flags): flag -> add_argument keywords.
TRAIN_FLAGS = {
    '--config': dict(required=True, help='an installed config (paper_nuscenes, ...) or a .py file'),
    '--workdir': dict(required=True, help='run folder (resumed if it has checkpoints)'),
    '--coordinator': dict(help='multi-host: coordinator host:port'),
    '--num_processes': dict(type=int, help='multi-host: number of processes'),
    '--process_id': dict(type=int, help='multi-host: this process index'),
}


def add_train_flags(parser: argparse.ArgumentParser, required: bool = True) -> None:
  """Declares the `cftrack train` flags on `parser` (cli's subcommand and parse_train_argv);
  required=False leaves the check of the required ones to train_args (its ConfigError)."""
  for flag, kwargs in TRAIN_FLAGS.items():
    parser.add_argument(flag, **{**kwargs, 'required': required and kwargs.get('required', False)})
  parser.epilog = ('Any --config.key=value overrides a config field '
                   '(e.g. --config.batch_size=16).')


@dataclasses.dataclass
class TrainArgs:
  """The parsed `cftrack train` command line."""
  config: ml_collections.ConfigDict
  config_path: str
  workdir: str
  coordinator: str | None = None
  num_processes: int | None = None
  process_id: int | None = None


def train_args(flags: argparse.Namespace) -> TrainArgs:
  """TrainArgs of the flags that add_train_flags declared, parsed, and `flags.overrides` (the
  --config.key=value strings): loads the config, applies the overrides, checks the run."""
  for flag, kwargs in TRAIN_FLAGS.items():
    if kwargs.get('required') and getattr(flags, flag[2:]) is None:
      raise ConfigError(f'{flag} is required')
  cfg = apply_overrides(load_config(flags.config), getattr(flags, 'overrides', ()))
  check_run_config(cfg)
  check_workdir(flags.workdir)
  return TrainArgs(config=cfg, config_path=flags.config, workdir=flags.workdir,
                   coordinator=flags.coordinator, num_processes=flags.num_processes,
                   process_id=flags.process_id)


class _TrainParser(argparse.ArgumentParser):
  """An ArgumentParser whose errors are ConfigErrors (trainer.main prints them, exit status 2)."""

  def error(self, message):
    raise ConfigError(message)


def parse_train_argv(argv: Sequence[str]) -> TrainArgs:
  """Parses `--config X.py [--config.k=v ...] --workdir W [--coordinator H:P ...]`.

  Both `--flag=value` and `--flag value` are accepted, for overrides too; distributed flags are
  optional (see cftrack_jax/training/sharding.py for the environment fallbacks).
  """
  joined, items = [], iter(argv)
  for arg in items:   # `--config.key value` -> `--config.key=value`
    if arg.startswith('--config.') and '=' not in arg:
      value = next(items, None)
      if value is None:
        raise ConfigError(f'{arg}: missing value')
      arg = f'{arg}={value}'
    joined.append(arg)
  parser = _TrainParser(prog='cftrack train', allow_abbrev=False)
  add_train_flags(parser, required=False)
  flags, rest = parser.parse_known_args(joined)
  for arg in rest:
    if not arg.startswith('--config.'):
      raise ConfigError(f'unknown argument {arg!r} (expected one of {", ".join(TRAIN_FLAGS)} '
                        'or --config.key=value)')
  flags.overrides = rest
  return train_args(flags)


# The sections every resolved config of a run holds (config.json of a train workdir or import).
RUN_SECTIONS = ('data', 'model', 'track')


def read_run_config(path: str | os.PathLike) -> ml_collections.ConfigDict:
  """The resolved config a run wrote (`write_config`'s config.json) as a ConfigDict.

  Raises ConfigError naming the file when it cannot be read, is not valid JSON (e.g. cut
  short), is not a JSON object, or lacks a section of RUN_SECTIONS.
  """
  path = pathlib.Path(path)
  try:
    data = json.loads(path.read_text())
  except OSError as e:
    raise ConfigError(f'{path}: cannot read: {e.strerror}') from None
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise ConfigError(f'{path}: not valid JSON ({e}): a truncated or corrupt run config') \
        from None
  if not isinstance(data, dict):
    raise ConfigError(f'{path}: a JSON {type(data).__name__}, not the object of a run\'s '
                      'config (cftrack train and cftrack import write one)')
  missing = [k for k in RUN_SECTIONS if not isinstance(data.get(k), dict)]
  if missing:
    raise ConfigError(f'{path}: not a run\'s config: no {", ".join(missing)} section(s) '
                      f'(it has {sorted(data)[:8]})')
  try:
    return ml_collections.ConfigDict(data)
  except (TypeError, ValueError, AttributeError) as e:
    raise ConfigError(f'{path}: not a run\'s config ({e})') from None


def write_config(cfg: ml_collections.ConfigDict, workdir: str | os.PathLike) -> pathlib.Path:
  """Writes the resolved config to `workdir/config.json` and returns the path."""
  path = pathlib.Path(workdir) / 'config.json'
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True, default=repr) + '\n')
  return path
