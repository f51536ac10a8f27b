"""`cftrack bench NAME [--json FILE] [--quick]`: one entry to the benchmarks (the NAMEs below).

Each benchmark lives in its own module and returns a flat dict of figures:

  data   benchmarks/data.py   conversion and the grain pipeline on the real nuScenes fixture
  model  benchmarks/model.py  the forward pass, and the in-graph frustum fusion vs its NumPy loop
  track  benchmarks/track.py  the jitted association and the scene scan vs CenterTrack's loop
  train  benchmarks/train.py  examples/s, compile time and peak memory of the jitted train step
  eval   benchmarks/evaluation.py   the devkit's sequential TrackingEval vs the per-class
         process pool
  clip   benchmarks/clip.py   the clip loss's gradient through the soft tracker vs the hard scan,
         per clip length (ms and XLA temporary memory)
  device benchmarks/device.py the one command for a GPU machine (at most 8 minutes): the paper
         config's train step in float32 and bfloat16, the forward pass, scene-mode tracking,
         the association's methods and the demo's training for two minutes, scored
  forward_vs_torch   benchmarks/torch_forward.py   our jitted forward vs PyTorch CenterFusion on the
         same imported weights (needs torch; reports forward_vs_torch_skipped without it)

This dispatcher adds what makes figures comparable across runs: the machine (CPU model, cores,
the load average when the benchmark started, jax backend and device kind) and the flags. A ratio
against a reference is named `<what>_speedup` = reference time / our time, both measured in the
same run (docs/design.md §12), so the ratio survives a change of machine that the raw times do not.
`--quick` runs fewer repetitions and smaller inputs: a smoke test of the command, not figures to
quote.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
import importlib
import inspect
import json
import os
import pathlib
import platform
import time
from typing import Any

from cftrack_jax.core import errors

ROOT = pathlib.Path(__file__).resolve().parents[1]
_CONFIGS = ROOT / 'cftrack_jax' / 'configs'
# name -> (module, function, keyword arguments of the full run, of the --quick run). Arguments a
# module's function does not take are dropped (`_call`), so a module may grow or lose options
# without breaking the command.
BENCHMARKS: dict[str, tuple[str, str, dict[str, Any], dict[str, Any]]] = {
    'data': ('benchmarks.data', 'bench_data', {},
             {'batches': 2, 'configs': {'small': _CONFIGS / 'synthetic_small.py'},
              'worker_cameras': ('CAM_FRONT', 'CAM_BACK'), 'worker_config': 'small',
              'quick': True}),
    'model': ('benchmarks.model', 'bench_model', {},
              {'configs': ('synthetic_small',), 'small_reps': 2, 'quick': True}),
    'track': ('benchmarks.track', 'bench_track', {},
              {'frames': 16, 'scene_frames': 10, 'repeats': 4, 'quick': True}),
    'train': ('benchmarks.train', 'bench_train', {'quick': False}, {'quick': True}),
    'eval': ('benchmarks.evaluation', 'bench_eval', {'quick': False}, {'quick': True}),
    'clip': ('benchmarks.clip', 'bench_clip', {},
             {'lengths': (2, 4), 'clips': 2, 'repeats': 1, 'train_lengths': ()}),
    'device': ('benchmarks.device', 'bench_device', {'quick': False},
               {'quick': True, 'budget_s': float('inf')}),   # a smoke test: every section
    'forward_vs_torch': ('benchmarks.torch_forward', 'bench_forward_vs_torch', {},
                         {'input_wh': (256, 128), 'reps': 1, 'torch_reps': 1}),
}


def median_ms(fn: Callable[[], object], repeats: int) -> float:
  """Median wall milliseconds of fn() over `repeats` runs, after one warm-up (compile) run."""
  import jax  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  jax.block_until_ready(fn())
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    times.append(time.perf_counter() - t0)
  return 1e3 * float(np.median(times))


class BenchError(errors.CftrackError, ValueError):
  """An unknown benchmark name or a benchmark that returned something other than flat figures."""


# ------------------------------------------------------------------------------------ machine
def cpu_model(cpuinfo: str | os.PathLike = '/proc/cpuinfo') -> str:
  """The 'model name' of /proc/cpuinfo (platform.processor() where the file is missing)."""
  try:
    for line in pathlib.Path(cpuinfo).read_text().splitlines():
      key, _, value = line.partition(':')
      if key.strip() == 'model name':
        return value.strip()
  except OSError:
    pass
  return platform.processor() or platform.machine()


def machine(load: tuple[float, ...] | None = None) -> dict[str, Any]:
  """The machine_* fields every benchmark JSON carries.

  load: os.getloadavg() taken before the benchmark started (the other jobs' load, without this
  one's); default now. Imports jax: call it after a benchmark that must run without it.
  """
  import jax  # pylint: disable=g-import-not-at-top
  device = jax.devices()[0]
  load1, load5, _ = load or os.getloadavg()
  return {
      'machine_cpu': cpu_model(),
      'machine_cores': os.cpu_count() or 1,
      'machine_load_1m': round(load1, 2),
      'machine_load_5m': round(load5, 2),
      'machine_jax_backend': jax.default_backend(),
      'machine_device_kind': device.device_kind,
      'machine_device_count': jax.device_count(),
      'machine_jax_version': jax.__version__,
      'machine_python': platform.python_version(),
  }


def synthetic_root(scenes: int, samples_per_scene: int, seed: int = 0) -> pathlib.Path:
  """runs/bench/synth-<scenes>x<samples>-<seed>: a synthetic dataset (`cftrack synth`), written
  on first use and shared by the benchmarks that need one."""
  from cftrack_jax.data import synth  # pylint: disable=g-import-not-at-top
  out = ROOT / 'runs' / 'bench' / f'synth-{scenes}x{samples_per_scene}-{seed}'
  if not (out / 'DONE').exists():
    synth.write_dataset(out, scenes=scenes, samples_per_scene=samples_per_scene,
                        cameras=('CAM_FRONT',), seed=seed)
    (out / 'DONE').write_text('ok\n')
  return out


# ------------------------------------------------------------------------------------ running
def _call(fn: Callable[..., Mapping[str, Any]], kwargs: Mapping[str, Any]) -> Mapping[str, Any]:
  """fn(**the kwargs it accepts)."""
  params = inspect.signature(fn).parameters
  if any(p.kind is p.VAR_KEYWORD for p in params.values()):
    return fn(**kwargs)
  return fn(**{k: v for k, v in kwargs.items() if k in params})


def _check_flat(what: str, figures: Any) -> dict[str, Any]:
  if not isinstance(figures, Mapping):
    raise BenchError(f'bench {what}: the benchmark returned {type(figures).__name__}, expected a '
                     'dict of figures')
  out = {}
  for key, value in figures.items():
    if isinstance(value, Mapping):
      raise BenchError(f'bench {what}: figure {key!r} is a nested dict; figures must be flat')
    if 'speedup' in key and not key.endswith('_speedup'):
      raise BenchError(f'bench {what}: figure {key!r}: a ratio is named <what>_speedup')
    out[str(key)] = list(value) if isinstance(value, tuple) else value
  return out


def run_benchmark(what: str, quick: bool = False, json_path: str | None = None
                  ) -> dict[str, Any]:
  """The flat figures of benchmark `what`, with the machine and flags (see the module doc).

  json_path: where the benchmark may write its finished figures as it goes (the device one).
  """
  if what not in BENCHMARKS:
    raise BenchError(f'unknown benchmark {what!r}: expected one of {", ".join(BENCHMARKS)}')
  module, name, full, fast = BENCHMARKS[what]
  fn = getattr(importlib.import_module(module), name)
  load = os.getloadavg()
  t0 = time.perf_counter()
  figures = _check_flat(what, _call(fn, {**(fast if quick else full), 'json_path': json_path}))
  wall = time.perf_counter() - t0
  return {'benchmark': what, 'quick': bool(quick), **machine(load), **figures,
          'bench_wall_s': round(wall, 2)}


def _format(value: Any) -> str:
  if isinstance(value, bool) or not isinstance(value, float):
    return str(value)
  return f'{value:.4g}' if abs(value) < 1e4 else f'{value:.0f}'


def _unit(key: str) -> str:
  """The unit a figure's name implies (the suffix conventions of the bench modules)."""
  if key.endswith('_per_s'):  # examples_per_s -> examples/s
    return key[:-len('_per_s')].rsplit('_', 1)[-1] + '/s'
  for suffix, unit in (('_speedup', 'x'), ('_share', 'fraction'),
                       ('_ms_per_frame', 'ms/frame'), ('_ms_per_sample', 'ms/sample'),
                       ('_ms_per_batch', 'ms/batch'), ('_ms', 'ms'), ('_s', 's'),
                       ('_mib', 'MiB'), ('_bytes', 'B'), ('_cores', 'cores')):
    if key.endswith(suffix):
      return unit
  return ''


def table(figures: Mapping[str, Any]) -> str:
  """A readable name | value | unit table of the figures."""
  rows = [(k, _format(v), _unit(k)) for k, v in figures.items()]
  w0 = max(len('name'), *(len(r[0]) for r in rows))
  w1 = max(len('value'), *(len(r[1]) for r in rows))
  lines = [f'{"name":<{w0}}  {"value":>{w1}}  unit', f'{"-" * w0}  {"-" * w1}  ----']
  lines += [f'{k:<{w0}}  {v:>{w1}}  {u}'.rstrip() for k, v, u in rows]
  return '\n'.join(lines)


def run(args) -> int:
  """`cftrack bench`: args.what, args.json (path or None), args.quick."""
  figures = run_benchmark(args.what, bool(getattr(args, 'quick', False)),
                          getattr(args, 'json', None))
  text = json.dumps(figures, indent=1, sort_keys=False)
  print(table(figures))
  print(text)
  if getattr(args, 'json', None):
    path = pathlib.Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + '\n')
    print(f'wrote {path}')
  return 0
