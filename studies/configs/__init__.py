"""Study configs (studies/, `cftrack study ...`): one Python file each, `get_config()`.

Not experiment configs: they hold a study's settings (noise, seeds, grids) and the tracker
settings it keeps fixed, not a model and its training (tests/configs/test_configs.py checks
cftrack_jax/configs/*.py).
A study reads its --config (one of these by default) with its --config.key=value overrides:
`load`.
"""

import argparse

import ml_collections

from cftrack_jax.core import config_util


def load(args: argparse.Namespace) -> ml_collections.ConfigDict:
  """The settings of a `cftrack study` run: the config file args.config with the overrides
  args.overrides (`--config.key=value` strings; none when absent) applied; a ConfigError names
  a missing file, an unknown key or a value of the wrong type."""
  return config_util.apply_overrides(config_util.load_config(args.config),
                                     getattr(args, 'overrides', ()))
