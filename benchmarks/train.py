"""`cftrack bench train`: speed and memory of the jitted CFTrack train step, and of its input.

The step is the one `cftrack train` runs: train/cftrack_task.make_task(config) adapted into
train/trainer.programs (forward with the GT-driven fusion, all losses, gradients, the optax
update, state donated), the state from trainer.create_train_state, the batches from
cftrack_jax.data.pipeline.make_train_iterator over a converted synthetic dataset
(runs/bench/synth-4x6-0 for cftrack_jax/configs/synthetic_small.py). There is no reference
implementation to race here; the figures are absolute:

* <cfg>_compile_s: lowering + XLA compilation of the step (timed apart, once);
* <cfg>_step_ms, <cfg>_examples_per_s: median step time over `steps` steps after compilation,
  on batches already on the device (the step alone, what a prefetching loader would see);
  <cfg>_step_min_ms the fastest of them (the least disturbed by other processes);
* <cfg>_loop_examples_per_s: pipeline + step in series, as `cftrack train` runs with
  num_workers=0;
* <cfg>_pipeline_host_ms_per_batch: next(iterator) alone (decoding, augmentation, targets'
  host part), per batch;
* <cfg>_temp_mib: XLA's temporary memory of the compiled step (memory_analysis; -1 where the
  backend does not report it);
* peak_host_rss_mib (resource.getrusage maxrss of this process, so everything above included)
  and, where the device reports it, <cfg>_device_peak_mib (memory_stats()['peak_bytes_in_use']).

The paper config (800x448, batch 24, the full DLA-34 widths) is benchmarked only on a GPU, over a
5 x 10 synthetic dataset, with the card named (`paper_device`); on a CPU, where one such step
would cost more than the whole small benchmark, the JSON says `paper_skipped: 'no accelerator'`.
"""

from __future__ import annotations

import resource
import time

import jax
import numpy as np

from benchmarks import suite
from cftrack_jax.configs import paper_nuscenes
from cftrack_jax.configs import synthetic_small
from cftrack_jax.training import cftrack_task
from cftrack_jax.training import sharding
from cftrack_jax.training import trainer


def _device_peak_mib() -> float | None:
  stats = jax.devices()[0].memory_stats()
  if not stats or 'peak_bytes_in_use' not in stats:
    return None
  return stats['peak_bytes_in_use'] / 2**20


def prepare(cfg, scenes: int, samples_per_scene: int):
  """cfg pointed at a synthetic dataset under runs/bench/, with its own cache directory."""
  root = suite.synthetic_root(scenes, samples_per_scene)
  cfg.dataroot = str(root)
  cfg.version = 'v1.0-mini'
  cfg.cache_dir = str(root.parent / f'cache-{root.name}-{cfg.data.input_w}x{cfg.data.input_h}')
  cfg.data.train_split = 'mini_train'
  cfg.data.val_split = 'mini_val'
  cfg.data.num_workers = 0
  return cfg


def bench_config(cfg, name: str, steps: int) -> dict:
  """The figures of one config's train step (see the module docstring), prefixed by `name`."""
  task = cftrack_task.make_task(cfg)
  mesh = sharding.make_mesh()
  total_steps, steps_per_epoch = trainer.run_length(cfg, task)
  progs = trainer.programs(task, cfg.train.optimizer, float(cfg.learning_rate),
                           tuple(trainer.lr_boundaries(cfg.train.lr_steps, total_steps,
                                                       steps_per_epoch)), mesh)
  data = task.make_train_iter(cfg, 0, 1, cfg.seed)

  t = time.perf_counter()
  host_batches = [trainer.split_tokens(next(data))[0] for _ in range(steps)]
  pipeline_ms = 1e3 * (time.perf_counter() - t) / steps

  state = trainer.create_train_state(task, progs.tx, cfg.seed, host_batches[0], mesh, progs.init)
  batches = [sharding.shard_batch(b, mesh) for b in host_batches]
  jax.block_until_ready(batches)
  t = time.perf_counter()
  step = progs.train_step.lower(state, batches[0]).compile()
  compile_s = time.perf_counter() - t

  mem = step.memory_analysis()
  state, metrics = step(state, batches[0])  # first run: allocations, thread pools
  jax.block_until_ready(metrics)
  times = []
  for b in batches:
    t = time.perf_counter()
    state, metrics = step(state, b)
    jax.block_until_ready(metrics)
    times.append(time.perf_counter() - t)
  step_s = float(np.median(times))
  finite = bool(metrics['finite'])

  t = time.perf_counter()
  for _ in range(steps):
    arrays = trainer.split_tokens(next(data))[0]
    state, metrics = step(state, sharding.shard_batch(arrays, mesh))
  jax.block_until_ready(metrics)
  loop_s = (time.perf_counter() - t) / steps

  out = {
      f'{name}_input': f'{cfg.data.input_w}x{cfg.data.input_h}',
      f'{name}_batch_size': int(cfg.batch_size),
      f'{name}_compile_s': compile_s,
      f'{name}_step_ms': 1e3 * step_s,
      f'{name}_step_min_ms': 1e3 * min(times),
      f'{name}_examples_per_s': cfg.batch_size / step_s,
      f'{name}_loop_examples_per_s': cfg.batch_size / loop_s,
      f'{name}_pipeline_host_ms_per_batch': pipeline_ms,
      f'{name}_steps_timed': steps,
      f'{name}_loss_finite': finite,
      f'{name}_loss': float(metrics['loss']),
      f'{name}_temp_mib': float(mem.temp_size_in_bytes) / 2**20 if mem is not None else -1.0,
  }
  peak = _device_peak_mib()
  if peak is not None:
    out[f'{name}_device_peak_mib'] = peak
  return out


def bench_train(quick: bool = False) -> dict:
  """The train-step figures of cftrack_jax/configs/synthetic_small.py (and the paper config on a
  GPU)."""
  steps = 3 if quick else 10
  out = bench_config(prepare(synthetic_small.get_config(), 4, 6), 'small', steps)
  if jax.default_backend() == 'gpu':
    cfg = prepare(paper_nuscenes.get_config(), 5, 10)  # 40 train samples >= batch 24
    out.update(bench_config(cfg, 'paper', steps))
    out['paper_device'] = jax.devices()[0].device_kind
  else:
    out['paper_skipped'] = 'no accelerator'
  out['peak_host_rss_mib'] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
  return out
