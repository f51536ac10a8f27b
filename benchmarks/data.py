"""Host-side data benchmark: conversion and the grain pipeline at both configs' data settings.

  bench_data() -> {'paper_convert_samples_per_s': ..., 'paper_pipeline_batches_per_s': ...,
                   'paper_host_ms_per_sample': ..., 'small_...': ...}

Runs on the real nuScenes fixture (scene-0916, CAM_FRONT; $CFTRACK_NUSCENES_REAL or
../shared/fixtures/nuscenes_real beside the checkout). Conversion is timed from a fresh cache
(reader + image check + write, devkit loading excluded); the pipeline in-process
(num_workers = 0, so the figure is per host core) at each config's batch size, after one warm-up
batch. `paper` = cftrack_jax/configs/paper_nuscenes.py (800x448, 1000 radar points, 128 objects), `small` =
cftrack_jax/configs/synthetic_small.py (224x128, 256 points, 32 objects).
"""

from __future__ import annotations

import os
import pathlib
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIGS = {'paper': ROOT / 'cftrack_jax' / 'configs' / 'paper_nuscenes.py',
           'small': ROOT / 'cftrack_jax' / 'configs' / 'synthetic_small.py'}


def default_dataroot() -> pathlib.Path:
  return pathlib.Path(os.environ.get('CFTRACK_NUSCENES_REAL',
                                     ROOT.parent / 'shared' / 'fixtures' / 'nuscenes_real'))


def bench_data(dataroot: str | os.PathLike | None = None, version: str = 'v1.0-mini',
               split: str = 'all', cameras=('CAM_FRONT',), batches: int = 5,
               batch_size: int | None = None, configs: dict | None = None) -> dict:
  """Measures conversion samples/s, pipeline batches/s and host ms per sample per config.

  Args:
    dataroot, version: the dataset (default: the real fixture); split: devkit split or 'all';
    cameras: channels; batches: timed batches after a warm-up one;
    batch_size: override the configs' batch sizes; configs: name -> config path.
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
  return out
