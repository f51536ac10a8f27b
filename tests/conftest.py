"""Shared test fixtures: the real nuScenes fixtures and two small synthetic worlds per session.

Layout: tests/ mirrors the package. The tests of cftrack_jax/<package>/<module>.py are in
tests/<package>/test_<module>.py (tests/tracking/test_camera.py for cftrack_jax/tracking/camera.py;
a module's tests may be split by topic as test_<module>_<topic>.py); those of benchmarks/ and
studies/ in tests/benchmarks/ and tests/studies/. Files that test several packages at once are in
tests/cli/ (the command line: one clear line for every bad input, Ctrl-C) and tests/e2e/ (whole
chains: ground truth through the tracker and the devkit, training to the loss's floor), each with
a docstring saying what it covers. tests/test_layers.py checks the package's import layers,
tests/test_style.py the lines' length.
Code the tests share (cases, builders, the toy training task) is in tests/helpers/, never in a
test module: test modules do not import each other.

Import mode: pytest's default (prepend) with an __init__.py in tests/ and in every folder below
it, so that each test module is imported under its package name (tests.tracking.test_association
and tests.studies.test_association may share a basename). The folder inserted into sys.path is
the checkout (the first folder above tests/ without an __init__.py; pyproject's
`pythonpath = ["."]` puts it there too), never a folder inside tests/: tests/nuscenes/,
tests/benchmarks/ and tests/studies/ are the packages tests.nuscenes, ... and do not shadow the
devkit's `nuscenes` nor the checkout's `benchmarks` and `studies`.

Fixtures: the real fixtures (scene-0916, CC BY-NC-SA 4.0, never copied into this repository) are
found at $CFTRACK_NUSCENES_REAL (CAM_FRONT) and $CFTRACK_NUSCENES_REAL_6CAM (six cameras),
defaulting to ../shared/fixtures/ beside the checkout (tests/helpers/worlds.py). The synthetic
worlds (`synth_root`: CAM_FRONT, the default preset; `dense_root`: six cameras, the dense preset,
over 100 evaluable objects in a sample) are written once per machine into .pytest_cache (shared
between xdist workers through a file lock) and reused while the generator's source is unchanged.

Compilations: XLA's compiled programs are kept in JAX's persistent compilation cache,
.pytest_cache/jax (or $JAX_COMPILATION_CACHE_DIR), shared by the xdist workers and by the
subprocesses the tests start: many tests compile the same network, step or tracker at the same
shapes through functions jitted afresh, and compilation dominates the suite's time on the CPU.
The cache is keyed by the program, the flags and the jax version; it holds at most
CACHE_MAX_BYTES (least recently used entries go first; `filelock` serialises the workers).
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import pathlib

import pytest

from tests.helpers import results
from tests.helpers import worlds

ROOT = worlds.ROOT
CACHE_MAX_BYTES = 4 << 30


def _compilation_cache() -> None:
  """JAX's persistent compilation cache for this session and its subprocesses (the environment
  variables reach `python -m cftrack_jax.cli ...`; the config update, a jax imported already)."""
  settings = {'JAX_COMPILATION_CACHE_DIR': str(ROOT / '.pytest_cache' / 'jax'),
              'JAX_COMPILATION_CACHE_MAX_SIZE': str(CACHE_MAX_BYTES),
              'JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS': '0.5'}
  for key, value in settings.items():
    os.environ.setdefault(key, value)
  import jax  # pylint: disable=g-import-not-at-top
  jax.config.update('jax_compilation_cache_dir', os.environ['JAX_COMPILATION_CACHE_DIR'])
  jax.config.update('jax_compilation_cache_max_size',
                    int(os.environ['JAX_COMPILATION_CACHE_MAX_SIZE']))
  jax.config.update('jax_persistent_cache_min_compile_time_secs',
                    float(os.environ['JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS']))


_compilation_cache()


def _dataroot(variable: str, default: pathlib.Path) -> pathlib.Path:
  root = pathlib.Path(os.environ.get(variable, default))
  if not (root / 'v1.0-mini' / 'sample.json').exists():
    pytest.fail(f'real nuScenes fixture not found at {root} (set {variable})')
  return root


def _nuscenes(root: pathlib.Path):
  from nuscenes.nuscenes import NuScenes  # pylint: disable=g-import-not-at-top
  return NuScenes('v1.0-mini', str(root), verbose=False)


@pytest.fixture(scope='session')
def real_root() -> pathlib.Path:
  return _dataroot('CFTRACK_NUSCENES_REAL', worlds.REAL_DEFAULT)


@pytest.fixture(scope='session')
def real_nusc(real_root):
  return _nuscenes(real_root)


@pytest.fixture(scope='session')
def real6_root() -> pathlib.Path:
  """The real six-camera fixture (the same scene, all cameras)."""
  return _dataroot('CFTRACK_NUSCENES_REAL_6CAM', worlds.REAL6_DEFAULT)


@pytest.fixture(scope='session')
def real6_nusc(real6_root):
  return _nuscenes(real6_root)


@pytest.fixture(scope='session')
def real_val_tokens(real_nusc) -> list[str]:
  """The sample tokens of the real fixture's mini_val split."""
  from cftrack_jax.nuscenes import validate  # pylint: disable=g-import-not-at-top
  return validate.split_sample_tokens(real_nusc, results.SPLIT)


@pytest.fixture(scope='session')
def real_val_gt(real_nusc, real_val_tokens) -> tuple[dict, dict]:
  """(tracking, detection) results of mini_val that are its ground truth (read only)."""
  return (results.gt_tracking(real_nusc, real_val_tokens),
          results.gt_detection(real_nusc, real_val_tokens))


def _synth_digest(kw: dict) -> str:
  h = hashlib.sha1(repr(sorted(kw.items())).encode())
  for p in sorted((ROOT / 'cftrack_jax' / 'data' / 'synth').glob('*.py')):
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
  return _written(worlds.SYNTH_KW)


@pytest.fixture(scope='session')
def dense_root() -> pathlib.Path:
  return _written(worlds.DENSE_KW)


@pytest.fixture(scope='session')
def synth_nusc(synth_root):
  return _nuscenes(synth_root)


@pytest.fixture(scope='session')
def small_cfg_factory(synth_root, tmp_path_factory):
  """cftrack_jax/configs/synthetic_small.py on the synthetic world, its cache converted once per
  session, pre_hm disturbances off (deterministic targets): call it for a fresh config to
  modify."""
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
