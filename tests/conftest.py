"""Shared test fixtures: the real nuScenes fixture and two small synthetic worlds per session.

The real fixture (scene-0916, CC BY-NC-SA 4.0, never copied into this repository) is found at
$CFTRACK_NUSCENES_REAL, defaulting to ../shared/fixtures/nuscenes_real beside the checkout.
The synthetic worlds (`synth_root`: CAM_FRONT, the default preset; `dense_root`: six cameras,
the dense preset, over 100 evaluable objects in a sample) are written once per machine into
.pytest_cache (shared between xdist workers through a file lock) and reused while the
generator's source is unchanged.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
REAL_DEFAULT = ROOT.parent / 'shared' / 'fixtures' / 'nuscenes_real'

# The one synthetic world the tests share: small enough to write in seconds.
SYNTH_KW = dict(scenes=4, samples_per_scene=6, cameras=('CAM_FRONT',), seed=0)
CAMERAS6 = ('CAM_FRONT', 'CAM_FRONT_RIGHT', 'CAM_BACK_RIGHT', 'CAM_BACK', 'CAM_BACK_LEFT',
            'CAM_FRONT_LEFT')
# The crowded world that fills the buffers sized for sparser data (one mini_val scene).
DENSE_KW = dict(scenes=2, samples_per_scene=4, cameras=CAMERAS6, seed=0, length_spread=0,
                preset='dense')


@pytest.fixture(scope='session')
def real_root() -> pathlib.Path:
  root = pathlib.Path(os.environ.get('CFTRACK_NUSCENES_REAL', REAL_DEFAULT))
  if not (root / 'v1.0-mini' / 'sample.json').exists():
    pytest.fail(f'real nuScenes fixture not found at {root} (set CFTRACK_NUSCENES_REAL)')
  return root


@pytest.fixture(scope='session')
def real_nusc(real_root):
  from nuscenes.nuscenes import NuScenes  # pylint: disable=g-import-not-at-top
  return NuScenes('v1.0-mini', str(real_root), verbose=False)


def _synth_digest(kw: dict) -> str:
  h = hashlib.sha1(repr(sorted(kw.items())).encode())
  for p in sorted((ROOT / 'cftrack_jax' / 'data').glob('synth*.py')):
    h.update(p.read_bytes())
  return h.hexdigest()[:12]


def _written(kw: dict) -> pathlib.Path:
  """synth.write_dataset(**kw), once per machine and generator source."""
  from cftrack_jax.data import synth  # pylint: disable=g-import-not-at-top
  cache = ROOT / '.pytest_cache' / 'synth'
  cache.mkdir(parents=True, exist_ok=True)
  out = cache / _synth_digest(kw)
  with open(cache / 'lock', 'w') as lock:
    fcntl.flock(lock, fcntl.LOCK_EX)
    if not (out / 'DONE').exists():
      synth.write_dataset(out, **kw)
      (out / 'DONE').write_text('ok')
  return out


@pytest.fixture(scope='session')
def synth_root() -> pathlib.Path:
  return _written(SYNTH_KW)


@pytest.fixture(scope='session')
def dense_root() -> pathlib.Path:
  return _written(DENSE_KW)


@pytest.fixture(scope='session')
def synth_nusc(synth_root):
  from nuscenes.nuscenes import NuScenes  # pylint: disable=g-import-not-at-top
  return NuScenes('v1.0-mini', str(synth_root), verbose=False)


@pytest.fixture(scope='session')
def small_cfg_factory(synth_root, tmp_path_factory):
  """cftrack_jax/configs/synthetic_small.py on the synthetic world, its cache converted once per session,
  pre_hm disturbances off (deterministic targets): call it for a fresh config to modify."""
  from cftrack_jax.configs import synthetic_small  # pylint: disable=g-import-not-at-top
  from cftrack_jax.data import convert  # pylint: disable=g-import-not-at-top

  def make():
    cfg = synthetic_small.get_config()
    cfg.dataroot, cfg.version = str(synth_root), 'v1.0-mini'
    cfg.data.aug.hm_disturb = cfg.data.aug.lost_disturb = cfg.data.aug.fp_disturb = 0.0
    return cfg

  cache_dir = tmp_path_factory.mktemp('small_cache')
  cfg = make()
  convert.convert(cfg.dataroot, cfg.version, cache_dir, cfg.data.cameras, cfg.data,
                  progress=False)

  def factory():
    cfg = make()
    cfg.cache_dir = str(cache_dir)
    return cfg

  return factory
