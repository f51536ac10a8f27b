"""Where a run's converted cache lives, and making sure it is there.

`cftrack train`, `cftrack track` and the demo all read the compact per-sample cache written by
`cftrack convert`. They call `ensure_cache(config)`, which converts whatever is missing (the
conversion is resumable, so a finished cache costs one directory scan).
"""

from __future__ import annotations

import hashlib
import pathlib

from cftrack_jax.data import convert


def cache_dir(config) -> pathlib.Path:
  """config.cache_dir, or runs/cache/<version>-<hash of the dataroot> when it is ''."""
  if config.cache_dir:
    return pathlib.Path(config.cache_dir)
  root = str(pathlib.Path(config.dataroot).resolve())
  digest = hashlib.sha1(root.encode()).hexdigest()[:8]
  return pathlib.Path('runs') / 'cache' / f'{config.version}-{digest}'


def ensure_cache(config, progress: bool = True) -> pathlib.Path:
  """Converts config.dataroot / config.version for config.data.cameras into cache_dir(config)."""
  out = cache_dir(config)
  convert.convert(config.dataroot, config.version, out, tuple(config.data.cameras), config.data,
                  progress=progress)
  return out
