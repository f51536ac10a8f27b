"""Host-side data benchmark: conversion and the grain pipeline at both configs' data settings.

  bench_data() -> {'paper_convert_samples_per_s': ..., 'paper_pipeline_batches_per_s': ...,
                   'paper_host_ms_per_sample': ..., 'small_...': ...,
                   'convert_workers_1_samples_per_s': ..., 'convert_workers_2_...': ...,
                   'convert_workers_2_speedup': ...}

Runs on the real nuScenes fixture (scene-0916, CAM_FRONT; $CFTRACK_NUSCENES_REAL or
../shared/fixtures/nuscenes_real beside the checkout). Conversion is timed from a fresh cache
(reader + image check + write, devkit loading excluded); the pipeline in-process
(num_workers = 0, so the figure is per host core) at each config's batch size, after one warm-up
batch. `paper` = cftrack_jax/configs/paper_nuscenes.py (800x448, 1000 radar points, 128 objects),
`small` = cftrack_jax/configs/synthetic_small.py (224x128, 256 points, 32 objects).

`convert_workers_N_*`: the paper config's conversion of the six-camera fixture (scene-0916, six
sequences; $CFTRACK_NUSCENES_REAL_6CAM or ../shared/fixtures/nuscenes_real_6cam) in N worker
processes, each from a fresh cache; `convert_workers_N_speedup` = the 1-worker time / the
N-worker time, both in this run.
"""

from __future__ import annotations

import os
import pathlib
import tempfile
import time

from cftrack_jax.configs import paper_nuscenes

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIGS = {'paper': ROOT / 'cftrack_jax' / 'configs' / 'paper_nuscenes.py',
           'small': ROOT / 'cftrack_jax' / 'configs' / 'synthetic_small.py'}


def default_dataroot() -> pathlib.Path:
  return pathlib.Path(os.environ.get('CFTRACK_NUSCENES_REAL',
                                     ROOT.parent / 'shared' / 'fixtures' / 'nuscenes_real'))


def default_dataroot_6cam() -> pathlib.Path:
  return pathlib.Path(os.environ.get('CFTRACK_NUSCENES_REAL_6CAM',
                                     ROOT.parent / 'shared' / 'fixtures' / 'nuscenes_real_6cam'))


CAMERAS6 = paper_nuscenes.CAMERAS   # the six cameras, in the paper config's order


def bench_convert_workers(dataroot: str | os.PathLike | None = None, version: str = 'v1.0-mini',
                          cameras=CAMERAS6, workers=(1, 2), config: str = 'paper') -> dict:
  """Conversion samples/s in 1, 2, ... worker processes (fresh caches) and the ratio to 1."""
  # pylint: disable-next=g-import-not-at-top
  from cftrack_jax.data import convert
  from cftrack_jax.data import nuscenes_reader
  dataroot = pathlib.Path(dataroot or default_dataroot_6cam())
  nusc = nuscenes_reader.load_nuscenes(version, dataroot)
  cfg = convert.load_config(str(CONFIGS[config]))
  out = {}
  for n in workers:
    with tempfile.TemporaryDirectory() as cache:
      stats = convert.convert(str(dataroot), version, cache, tuple(cameras), cfg.data,
                              progress=False, nusc=nusc, workers=n)
    out[f'convert_workers_{n}_samples_per_s'] = stats['samples_per_s']
    out['convert_workers_sequences'] = float(stats['sequences'])
  for n in workers:
    out[f'convert_workers_{n}_speedup'] = (out[f'convert_workers_{n}_samples_per_s']
                                           / out[f'convert_workers_{workers[0]}_samples_per_s'])
  return out


def bench_data(dataroot: str | os.PathLike | None = None, version: str = 'v1.0-mini',
               split: str = 'all', cameras=('CAM_FRONT',), batches: int = 5,
               batch_size: int | None = None, configs: dict | None = None,
               worker_cameras=CAMERAS6, worker_config: str = 'paper') -> dict:
  """Measures conversion samples/s, pipeline batches/s and host ms per sample per config.

  Args:
    dataroot, version: the dataset (default: the real fixture); split: devkit split or 'all';
    cameras: channels; batches: timed batches after a warm-up one;
    batch_size: override the configs' batch sizes; configs: name -> config path;
    worker_cameras, worker_config: the six-camera fixture's channels that the workers' rows
    convert, and the config (a CONFIGS name) whose data settings they follow.
  Returns: flat dict of floats (see the module docstring).
  """
  # pylint: disable-next=g-import-not-at-top
  from cftrack_jax.data import convert
  from cftrack_jax.data import nuscenes_reader
  from cftrack_jax.data import pipeline
  dataroot = pathlib.Path(dataroot or default_dataroot())
  nusc = nuscenes_reader.load_nuscenes(version, dataroot)
  out = {}
  for name, path in (configs or CONFIGS).items():
    cfg = convert.load_config(str(path))
    cfg.data.cameras = tuple(cameras)
    cfg.data.num_workers = 0
    if batch_size:
      cfg.batch_size = batch_size
    with tempfile.TemporaryDirectory() as cache:
      stats = convert.convert(str(dataroot), version, cache, cameras, cfg.data, progress=False,
                              nusc=nusc)
      it = pipeline.make_train_iterator(cfg, cache, split=split, shard_index=0, shard_count=1)
      next(it)
      t0 = time.perf_counter()
      for _ in range(batches):
        next(it)
      dt = time.perf_counter() - t0
    out[f'{name}_convert_samples_per_s'] = stats['samples_per_s']
    out[f'{name}_convert_ms_per_sample'] = 1e3 / max(stats['samples_per_s'], 1e-9)
    out[f'{name}_pipeline_batches_per_s'] = batches / dt
    out[f'{name}_host_ms_per_sample'] = 1e3 * dt / (batches * cfg.batch_size)
    out[f'{name}_batch_size'] = float(cfg.batch_size)
    out[f'{name}_input_w'], out[f'{name}_input_h'] = float(cfg.data.input_w), float(
        cfg.data.input_h)
  out.update(bench_convert_workers(cameras=worker_cameras, config=worker_config))
  return out
