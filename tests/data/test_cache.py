"""The converted cache (cftrack_jax/data/cache.py): its default folder is keyed by the dataset and
the reader settings, and a cache of another dataset is refused with nothing written."""

from __future__ import annotations

import pytest

from cftrack_jax.configs import synthetic_small
from cftrack_jax.data import cache
from cftrack_jax.data import convert
from cftrack_jax.data import nuscenes_reader


def test_default_cache_location_is_keyed_by_the_dataset(tmp_path):
  cfg = synthetic_small.get_config()
  cfg.cache_dir = ''
  keys = set()
  for root, version, sweeps in (('a', 'v1.0-mini', 3), ('b', 'v1.0-mini', 3),
                                ('a', 'v1.0-trainval', 3), ('a', 'v1.0-mini', 1)):
    cfg.dataroot, cfg.version, cfg.data.radar_sweeps = str(tmp_path / root), version, sweeps
    keys.add(cache.cache_dir(cfg))
  assert len(keys) == 4
  cfg.cache_dir = str(tmp_path / 'mine')
  assert cache.cache_dir(cfg) == tmp_path / 'mine'   # an explicit folder is used as given


def test_cache_of_another_dataset_is_refused(synth_root, real_root, tmp_path):
  cfg = synthetic_small.get_config()
  out = tmp_path / 'cache'
  convert.convert(str(synth_root), 'v1.0-mini', out, ('CAM_FRONT',), cfg.data, progress=False,
                  scene_names=['scene-0103'])
  before = sorted(p.name for p in out.rglob('*'))
  with pytest.raises(nuscenes_reader.DataError, match='dataroot'):
    convert.convert(str(real_root), 'v1.0-mini', out, ('CAM_FRONT',), cfg.data, progress=False)
  assert sorted(p.name for p in out.rglob('*')) == before   # nothing written or removed


def test_on_demand_conversion_uses_the_configs_workers(tmp_path, monkeypatch):
  """train and track convert through ensure_cache in data.convert_workers processes; the
  worker count is not a reader setting: it leaves the cache's key alone."""
  cfg = synthetic_small.get_config()
  cfg.dataroot, cfg.cache_dir = str(tmp_path / 'data'), ''
  key = cache.cache_dir(cfg)
  cfg.data.convert_workers = 4
  assert cache.cache_dir(cfg) == key
  seen = {}
  monkeypatch.setattr(convert, 'convert', lambda *a, **kw: seen.update(kw))
  cache.ensure_cache(cfg, progress=False)
  assert seen['workers'] == 4
