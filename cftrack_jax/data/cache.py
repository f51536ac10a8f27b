"""Where a run's converted cache lives, and making sure it is there.

`cftrack train`, `cftrack track` and the demo all read the compact per-sample cache written by
`cftrack convert`. They call `ensure_cache(config)`, which converts whatever is missing (the
conversion is resumable, so a finished cache costs one directory scan).

A cache depends on the dataset (dataroot, version) and on the reader settings
(`nuscenes_reader.ReaderOptions`); its meta.json records all three, and `convert` refuses to add
to a cache of another dataset or settings. The default location (config.cache_dir = '') is keyed
by the same three, so a run on another dataset never meets the cache of the first.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib

from cftrack_jax.data import convert
from cftrack_jax.data import nuscenes_reader


def cache_key(dataroot, version: str, data_cfg) -> str:
  """'<version>-<8 hex>': the hash of the resolved dataroot, the version and the reader options."""
  opts = dataclasses.asdict(nuscenes_reader.ReaderOptions.from_config(data_cfg))
  text = json.dumps([str(pathlib.Path(dataroot).resolve()), version, opts], sort_keys=True)
  return f'{version}-{hashlib.sha1(text.encode()).hexdigest()[:8]}'


def cache_dir(config) -> pathlib.Path:
  """config.cache_dir, or runs/cache/<cache_key> when it is ''."""
  if config.cache_dir:
    return pathlib.Path(config.cache_dir)
  return pathlib.Path('runs') / 'cache' / cache_key(config.dataroot, config.version, config.data)


def ensure_cache(config, progress: bool = True) -> pathlib.Path:
  """Converts config.dataroot / config.version for config.data.cameras into cache_dir(config),
  in config.data.convert_workers processes (`cftrack convert --workers`)."""
  out = cache_dir(config)
  convert.convert(config.dataroot, config.version, out, tuple(config.data.cameras), config.data,
                  progress=progress, workers=config.data.get('convert_workers', 1))
  return out
