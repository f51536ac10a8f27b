"""The training loop: one jitted step, data parallel, checkpointed, resumable, guarded.

    cftrack train --config configs/X.py [--config.key=value ...] --workdir W

The loop knows nothing about CFTrack: a model enters through a `Task`, a dataclass of pure
functions and data factories (the CFTrack network, targets and losses are adapted to it in one
place; tests/helpers/toy_task.py is a complete small example).

The Task interface
------------------
  init(rng, example_batch) -> (params, batch_stats)
      Flax variable trees; batch_stats is {} for a model without BatchNorm. `example_batch` is
      the first per-host batch (without 'sample_tokens').
  loss_fn(params, batch_stats, batch, rng, train=True)
      -> (total_loss [], (terms: dict[str, []], new_batch_stats))
      Pure and jit-able; `terms` are the loss terms (weighted or not, the task's choice: they
      are logged, and named when one is not finite); new_batch_stats is the BatchNorm state after
      this batch (return the input when train=False or there is no BatchNorm). Under data
      parallelism `batch` is the GLOBAL batch and jit computes statistics over all of it, exactly as
      on one device.
  eval_fn(params, batch_stats, batch) -> dict[str, []]
      Validation scalars of one batch (averaged over the batches); must contain
      config.train.best_metric (default 'loss'). None = no validation.
  make_train_iter(cfg, shard_index, shard_count, seed) -> iterator
      Endless iterator of PER-HOST batches (host shard `shard_index` of `shard_count`, each
      batch_size / shard_count examples) with `get_state() -> bytes | dict` and
      `set_state(state)`, as grain's DataLoader iterators; the order must be a deterministic
      function of (seed, shard, state) so a resumed run sees the same batches.
  make_val_batches(cfg) -> list of per-host batches (None = no validation).
  steps_per_epoch: examples per epoch / batch_size; needed only when config.total_steps = 0.
  counts: {name: what it counts and the config key to change} of the host-side counts the
      train iterator reports (default none), e.g. 'lost_boxes': 'ground-truth boxes beyond
      cfg.data.max_objs=32, not trained on: raise cfg.data.max_objs'. The iterator then has
      `counts() -> dict[str, int]`: those counts in the batch it returned last (names it leaves
      out count 0). They never enter jit.

A batch is a pytree of NumPy arrays with the example axis first (a dict, or any pytree such as
cftrack_jax.types.Batch); a dict may carry host-side 'sample_tokens' (one string per example)
that never enter jit and are named in error messages. The leading axis must divide over the
local devices; every batch must match the first batch's structure, shapes and dtypes.

The step and the loop
---------------------
`make_train_step` builds the ONE jitted step: forward, all losses, gradients, the optax update,
with the state's buffers donated, the state replicated and the batch split over the 1-D 'data'
mesh (cftrack_jax/training/sharding.py). Its metrics (terms, 'loss', 'grad_norm', 'lr', 'finite')
stay on the device; the host pulls them once per `train.log_every` steps (and before any checkpoint
or validation), so the loop never waits on the device otherwise.

Counts: whatever the data had to leave out (objects beyond a fixed size, Task.counts) is
summed over all hosts and logged per log interval in metrics.jsonl under its name (the sum over
the interval's steps); the first interval where one is not 0 prints a warning with its
explanation, and the end of the run prints the totals of the run (since its start or resume)
of those that were not 0.

Non-finite guard: the step computes `finite = isfinite(loss) & isfinite(|grad|)` in-graph and
applies the update only when it holds, so a bad step never touches the state. At the next host
sync the loop finds which step it was: nan_policy='stop' raises NonFiniteError naming that step,
its sample tokens and the non-finite terms (no checkpoint is written past it); 'skip' reports it
and continues (TrainState.skipped counts them, logged as 'skipped').

Checkpoints (cftrack_jax/training/checkpoint.py): every train.checkpoint_every steps and at the end,
the last train.keep kept, plus the best by validation train.best_metric; each holds the state and
the data iterator's state, so rerunning the same command resumes exactly after the last save.
`config.init_from=W0` instead warm-starts from W0's latest parameters (matching paths and
shapes) and writes W/init_from.json listing what was loaded, new and skipped.

Step numbers: step N is the N-th update; checkpoints, logs and errors use it.

Config keys: total_steps (0 = train.epochs * task.steps_per_epoch), batch_size (global),
learning_rate, init_from, seed, and train.{epochs, optimizer, lr_steps (epochs >= 1 or fractions
of the run < 1; with total_steps set, one epoch = total_steps / epochs), log_every,
checkpoint_every, keep, nan_policy, eval_every (0 = validate at the end only), best_metric,
async_checkpoint, max_minutes (0 = no limit: else the run ends, checkpointed and validated, at
the first step past that wall time, counted from the first step)}.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator, Mapping, Sequence
import dataclasses
import functools
import json
import pathlib
import sys
import time
from typing import Any

import jax
from jax.experimental import multihost_utils
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from cftrack_jax.core import config_util
from cftrack_jax.core import errors
from cftrack_jax.training import checkpoint as ckpt_lib
from cftrack_jax.training import metrics as metrics_lib
from cftrack_jax.training import sharding
from cftrack_jax.training.state import lr_boundaries
from cftrack_jax.training.state import make_optimizer
from cftrack_jax.training.state import make_schedule
from cftrack_jax.training.state import TrainState

TOKENS_KEY = 'sample_tokens'


class TrainError(errors.CftrackError, RuntimeError):
  """The run cannot go on (the message names the step and the cause)."""


# A batch that does not fit the run (shape, dtype, structure) or a failing data iterator: the
# project's one DataError (core/errors.py), as for a dataset file.
DataError = errors.DataError


class NonFiniteError(TrainError):
  """A non-finite loss or gradient under nan_policy='stop'."""


@dataclasses.dataclass(frozen=True)
class Task:
  """A model, its losses and its data, as the loop sees them (see the module docstring)."""
  init: Callable[[jax.Array, Any], tuple[Any, Any]]
  loss_fn: Callable[..., tuple[jax.Array, tuple[dict[str, jax.Array], Any]]]
  make_train_iter: Callable[[ml_collections.ConfigDict, int, int, int], Iterator[Any]]
  eval_fn: Callable[[Any, Any, Any], dict[str, jax.Array]] | None = None
  make_val_batches: Callable[[ml_collections.ConfigDict], list[Any]] | None = None
  steps_per_epoch: int | None = None
  counts: Mapping[str, str] = dataclasses.field(default_factory=dict)


# ------------------------------------------------------------------------------------------ batches

def split_tokens(batch: Any) -> tuple[Any, list[str] | None]:
  """(the jit-able arrays, the host-side sample tokens or None)."""
  if isinstance(batch, Mapping) and TOKENS_KEY in batch:
    arrays = {k: v for k, v in batch.items() if k != TOKENS_KEY}
    return arrays, [str(t) for t in np.asarray(batch[TOKENS_KEY]).reshape(-1)]
  return batch, None


def _spec(arrays: Any) -> tuple[Any, list[tuple[str, tuple, np.dtype]]]:
  leaves, treedef = jax.tree_util.tree_flatten_with_path(arrays)
  return treedef, [(jax.tree_util.keystr(p), np.shape(x),
                    np.dtype(x.dtype) if hasattr(x, 'dtype') else np.asarray(x).dtype)
                   for p, x in leaves]


def _describe(step: int, tokens: list[str] | None) -> str:
  shown = '' if tokens is None else f' (sample tokens {tokens[:8]}' + (
      f' and {len(tokens) - 8} more)' if len(tokens) > 8 else ')')
  return f'step {step}{shown}'


def check_batch(arrays: Any, expected, step: int, tokens: list[str] | None) -> None:
  """Raises DataError unless `arrays` has the structure, shapes and dtypes of `expected`."""
  treedef, spec = _spec(arrays)
  want_def, want = expected
  if treedef != want_def:
    raise DataError(f'batch at {_describe(step, tokens)} has structure {treedef}, '
                    f'expected {want_def} (the first batch)')
  for (path, shape, dtype), (_, want_shape, want_dtype) in zip(spec, want):
    if shape != want_shape or dtype != want_dtype:
      raise DataError(f'batch at {_describe(step, tokens)}: leaf {path} is {dtype}{list(shape)}'
                      f', expected {want_dtype}{list(want_shape)} (as in the first batch)')


def _check_first_batch(arrays: Any, host_batch: int) -> None:
  _, spec = _spec(arrays)
  for path, shape, dtype in spec:
    if dtype.kind not in 'biuf':
      raise DataError(f'batch leaf {path} has dtype {dtype}: only numeric arrays enter the '
                      f'step (put strings under the {TOKENS_KEY!r} key)')
    if not shape or shape[0] != host_batch:
      raise DataError(f'batch leaf {path} has shape {list(shape)}: expected the per-host batch '
                      f'of {host_batch} examples (batch_size / {jax.process_count()} hosts) '
                      'on axis 0')


# ------------------------------------------------------------------------------------- the step

def make_train_step(loss_fn: Callable, schedule: optax.Schedule, mesh: jax.sharding.Mesh):
  """(state, global batch) -> (new_state, metrics): the one jitted, state-donating step.

  `loss_fn` is Task.loss_fn; metrics are the loss terms plus 'loss', 'grad_norm', 'lr' (of this
  update), 'finite' (bool: the update was applied) and 'skipped' (the running count).
  """

  def step_fn(state: TrainState, batch):
    rng = jax.random.fold_in(state.rng, state.step)

    def loss(params):
      return loss_fn(params, state.batch_stats, batch, rng, train=True)

    (total, (terms, new_bs)), grads = jax.value_and_grad(loss, has_aux=True)(state.params)
    grad_norm = optax.tree.norm(grads)
    finite = jnp.isfinite(total) & jnp.isfinite(grad_norm)
    updates, opt_state = state.tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)
    new_state = state.replace(
        params=keep(params, state.params), batch_stats=keep(new_bs, state.batch_stats),
        opt_state=keep(opt_state, state.opt_state), step=state.step + 1,
        skipped=state.skipped + (~finite).astype(jnp.int32))
    metrics = dict(terms, loss=total, grad_norm=grad_norm, lr=schedule(state.step),
                   finite=finite, skipped=new_state.skipped)
    return new_state, metrics

  repl = sharding.replicated(mesh)
  return jax.jit(step_fn, donate_argnums=(0,), in_shardings=(repl, sharding.data_sharding(mesh)),
                 out_shardings=repl)


def make_eval_step(eval_fn: Callable, mesh: jax.sharding.Mesh):
  """(params, batch_stats, global batch) -> replicated dict of scalars (Task.eval_fn)."""
  return jax.jit(eval_fn, out_shardings=sharding.replicated(mesh))


def make_init(init: Callable, tx: optax.GradientTransformation, mesh: jax.sharding.Mesh):
  """(init_rng, train_rng, example per-host batch) -> replicated TrainState, jitted."""

  def create(init_rng, train_rng, batch):
    params, batch_stats = init(init_rng, batch)
    return TrainState.create(params, batch_stats, tx, train_rng)

  return jax.jit(create, out_shardings=sharding.replicated(mesh))


@dataclasses.dataclass(frozen=True)
class Programs:
  """The jitted functions of one (task, optimiser, mesh); `programs` caches them."""
  tx: optax.GradientTransformation
  init: Callable
  train_step: Callable
  eval_step: Callable | None


def programs(task: Task, optimizer: str, learning_rate: float, boundaries: tuple[int, ...],
             mesh: jax.sharding.Mesh) -> Programs:
  """The optimiser and the jitted init, train and eval steps of `task`.

  Built once per (model functions, optimiser, mesh): repeated `train` calls in one process
  (notebooks, tests) reuse the compilations.
  """
  return _programs(task.init, task.loss_fn, task.eval_fn, optimizer, float(learning_rate),
                   tuple(boundaries), mesh)


@functools.lru_cache(maxsize=8)
def _programs(init, loss_fn, eval_fn, optimizer, learning_rate, boundaries, mesh) -> Programs:
  schedule = make_schedule(learning_rate, boundaries)
  tx = make_optimizer(optimizer, schedule)
  return Programs(tx=tx, init=make_init(init, tx, mesh),
                  train_step=make_train_step(loss_fn, schedule, mesh),
                  eval_step=make_eval_step(eval_fn, mesh) if eval_fn else None)


def run_rngs(seed: int) -> tuple[jax.Array, jax.Array]:
  """(init_rng, train_rng) of a run of `seed`: the model's init and the TrainState's rng."""
  init_rng, train_rng = jax.random.split(jax.random.PRNGKey(seed))
  return init_rng, train_rng


def create_train_state(task: Task, tx: optax.GradientTransformation, seed: int,
                       example: Any, mesh: jax.sharding.Mesh, init=None) -> TrainState:
  """Initialises the model on `example` (per-host arrays) into a replicated TrainState."""
  return (init or make_init(task.init, tx, mesh))(*run_rngs(seed), example)


def run_length(config: ml_collections.ConfigDict, task: Task) -> tuple[int, float]:
  """(total_steps, steps_per_epoch) of the run."""
  epochs = config.train.epochs
  if config.total_steps > 0:
    return int(config.total_steps), config.total_steps / max(epochs, 1)
  if not task.steps_per_epoch:
    raise TrainError('total_steps=0 asks for train.epochs * steps_per_epoch, but the task does '
                     'not know its steps_per_epoch: set --config.total_steps')
  return int(epochs * task.steps_per_epoch), float(task.steps_per_epoch)


def _is_oom(e: Exception) -> bool:
  text = str(e)
  return 'RESOURCE_EXHAUSTED' in text or 'Out of memory' in text or 'out of memory' in text


# ------------------------------------------------------------------------------------- the loop

class _Pending:
  """Per-step device metrics since the last host sync, with their step numbers and tokens."""

  def __init__(self):
    self.items: list[tuple[int, dict, list[str] | None]] = []
    self.t0 = time.perf_counter()

  def add(self, step, metrics, tokens):
    self.items.append((step, metrics, tokens))


class _Counts:
  """The train iterator's counts (Task.counts): per step on the host, summed per log interval
  over all hosts, warned about when not 0 (module docstring, 'Counts')."""

  def __init__(self, notes: Mapping[str, str], data):
    self.names, self.notes = list(notes), dict(notes)
    self._read = getattr(data, 'counts', None)
    if self.names and not callable(self._read):
      raise TrainError(f'the task reports the counts {self.names} (Task.counts), but its train '
                       f'iterator {type(data).__name__} has no counts() method')
    self.interval = np.zeros(len(self.names), np.int64)
    self.total = np.zeros(len(self.names), np.int64)
    self.steps: tuple[int, int] | None = None   # (first, last) step counted in `total`
    self.warned: set[str] = set()

  def add(self, step: int, tokens: list[str] | None) -> None:
    """Adds the counts of the batch of `step` (the one the iterator returned last)."""
    if not self.names:
      return
    got = dict(self._read())
    unknown = sorted(set(got) - set(self.names))
    if unknown:
      raise DataError(f'the train iterator counted {unknown} at {_describe(step, tokens)}, '
                      f'which the task does not declare (Task.counts: {self.names})')
    self.interval += np.array([int(got.get(n, 0)) for n in self.names], np.int64)
    self.steps = (step if self.steps is None else self.steps[0], step)

  def flush(self, reporter, first: int, last: int) -> dict[str, int]:
    """The interval's sums over all hosts (a gather when there are several; every host
    flushes at the same steps); warns the first time one is not 0."""
    if not self.names:
      return {}
    sums = self.interval
    if jax.process_count() > 1:
      gathered = multihost_utils.process_allgather(sums.astype(np.int32))  # [hosts, n]
      sums = np.asarray(gathered).astype(np.int64).sum(0)
    self.interval = np.zeros_like(self.interval)
    self.total += sums
    out = {n: int(v) for n, v in zip(self.names, sums)}
    for n, v in out.items():
      if v and n not in self.warned:
        self.warned.add(n)
        where = f'step {last}' if first == last else f'steps {first}-{last}'
        reporter.message(f'[train] warning: {v} {n} in {where}: {self.notes[n]} (logged per '
                         'interval in metrics.jsonl)')
    return out

  def summary(self, reporter) -> None:
    """At the end of a run: one warning line with the totals that are not 0."""
    lost = [(n, int(v)) for n, v in zip(self.names, self.total) if v]
    if lost and self.steps is not None:
      first, last = self.steps
      reporter.message(f'[train] warning: in steps {first}-{last}: ' + '; '.join(
          f'{v} {n} ({self.notes[n]})' for n, v in lost))


def _flush(pending: _Pending, policy: str, global_batch: int, reporter, term_names,
           last_saved: int | None, counts: _Counts | None = None) -> None:
  """One host sync: checks each step's finite flag, logs the interval's mean metrics (and the
  interval's sums of the data's counts)."""
  if not pending.items:
    return
  host = jax.device_get([m for _, m, _ in pending.items])
  elapsed = time.perf_counter() - pending.t0
  for (step, _, tokens), m in zip(pending.items, host):
    if bool(m['finite']):
      continue
    bad = [f'{k}={float(m[k])}' for k in term_names if not np.isfinite(m[k])]
    if not bad:
      bad = [f'gradient norm={float(m["grad_norm"])} (all loss terms finite, loss='
             f'{float(m["loss"])})']
    what = f'non-finite loss or gradient at {_describe(step, tokens)}: {", ".join(bad)}'
    if policy == 'stop':
      raise NonFiniteError(
          f'{what}. The update was not applied and the run stopped (train.nan_policy=stop; '
          f"'skip' skips such steps); last checkpoint: "
          f'{"none" if last_saved is None else f"step {last_saved}"}')
    reporter.message(f'skipped the update of {what}')
  good = [m for m in host if bool(m['finite'])]
  names = [k for k in host[-1] if k not in ('finite', 'skipped')]
  mean = {k: float(np.mean([m[k] for m in good])) for k in names} if good else {}
  mean['lr'] = float(host[-1]['lr'])
  mean['skipped'] = int(host[-1]['skipped'])
  mean['examples_per_s'] = global_batch * len(host) / max(elapsed, 1e-9)
  if counts is not None:
    mean.update(counts.flush(reporter, pending.items[0][0], pending.items[-1][0]))
  reporter.write('train', pending.items[-1][0], mean)
  pending.items.clear()
  pending.t0 = time.perf_counter()


def _evaluate(eval_step, state: TrainState, batches: Sequence[Any], mesh) -> dict[str, float]:
  sums: dict[str, float] = {}
  results = [eval_step(state.params, state.batch_stats,
                       sharding.shard_batch(split_tokens(b)[0], mesh)) for b in batches]
  for r in jax.device_get(results):
    for k, v in r.items():
      sums[k] = sums.get(k, 0.0) + float(v)
  return {k: v / len(batches) for k, v in sums.items()}


def _resume_or_warm_start(ckpt, state: TrainState, data, config, workdir: pathlib.Path):
  """The run's starting point: its own latest checkpoint (state and data order), else
  config.init_from's parameters, else `state`. Returns (state, last saved step, note)."""
  restored = ckpt.restore_latest(state)
  if restored is not None:
    try:
      if restored.data_state is not None:   # None: written by `cftrack import`, no data yet
        data.set_state(restored.data_state)
    except Exception as e:
      raise DataError(f'the train iterator refused the data state of checkpoint step '
                      f'{restored.step} in {workdir}: {type(e).__name__}: {e}') from e
    return restored.state, restored.step, f'resumed {workdir} from step {restored.step}'
  if config.init_from:
    state, report = ckpt_lib.init_from(state, config.init_from)
    if jax.process_index() == 0:
      (workdir / 'init_from.json').write_text(json.dumps(dataclasses.asdict(report), indent=1))
    return state, None, report.summary()
  return state, None, None


def train(config: ml_collections.ConfigDict, workdir: str | pathlib.Path,
          task: Task) -> TrainState:
  """Trains `task` under `config` in `workdir` (resuming it if it holds a checkpoint)."""
  workdir = pathlib.Path(workdir)
  config_util.check_run_config(config)
  config_util.check_workdir(workdir)
  tcfg = config.train
  if tcfg.nan_policy not in ('stop', 'skip'):
    raise TrainError(f"train.nan_policy={tcfg.nan_policy!r}: expected 'stop' or 'skip'")
  if jax.process_index() == 0:
    config_util.write_config(config, workdir)
  mesh = sharding.make_mesh()
  total_steps, steps_per_epoch = run_length(config, task)
  try:  # a bad batch split, optimizer name or lr_steps entry
    host_batch = sharding.per_host_batch_size(config.batch_size)
    progs = programs(task, tcfg.optimizer, float(config.learning_rate),
                     tuple(lr_boundaries(tcfg.lr_steps, total_steps, steps_per_epoch)), mesh)
  except ValueError as e:
    raise TrainError(str(e)) from None

  data = task.make_train_iter(config, jax.process_index(), jax.process_count(), config.seed)
  fresh = data.get_state()
  example, _ = split_tokens(next(data))
  data.set_state(fresh)
  _check_first_batch(example, host_batch)
  expected = _spec(example)
  state = create_train_state(task, progs.tx, config.seed, example, mesh, progs.init)

  ckpt = ckpt_lib.Checkpointer(workdir, tcfg.keep, tcfg.best_metric, tcfg.async_checkpoint)
  reporter = None
  try:
    state, last_saved, init_note = _resume_or_warm_start(ckpt, state, data, config, workdir)
    start = int(state.step)
    reporter = metrics_lib.Reporter(workdir, total_steps, start)
    reporter.message(
        f'training {total_steps} steps on {jax.device_count()} devices ({jax.process_count()} '
        f'processes): batch {config.batch_size} = {host_batch} per host = '
        f'{config.batch_size // jax.device_count()} per device; workdir {workdir}')
    if init_note:
      reporter.message(init_note)

    max_s = 60.0 * float(tcfg.get('max_minutes', 0.0) or 0.0)
    t_start = time.perf_counter()
    validate = task.eval_fn is not None and task.make_val_batches is not None
    val_batches = task.make_val_batches(config) if validate else []
    # Hosts' shards can hold different numbers of batches; each validation step is a collective.
    val_batches = val_batches[:sharding.all_hosts_min(len(val_batches))]
    term_names: list[str] = []
    pending = _Pending()
    counts = _Counts(task.counts, data)
    for step in range(start + 1, total_steps + 1):
      try:
        batch = next(data)
      except StopIteration:
        raise DataError(f'the train iterator ended before step {step} of {total_steps} (it '
                        'must be endless)') from None
      except Exception as e:
        raise DataError(f'the train iterator failed while loading step {step}: '
                        f'{type(e).__name__}: {e}') from e
      arrays, tokens = split_tokens(batch)
      check_batch(arrays, expected, step, tokens)
      counts.add(step, tokens)
      try:
        state, m = progs.train_step(state, sharding.shard_batch(arrays, mesh))
      except Exception as e:  # XLA's runtime errors carry no finer type for OOM
        if _is_oom(e):
          raise TrainError(
              f'out of device memory in the train step at {_describe(step, tokens)}: '
              f'batch_size={config.batch_size} over {jax.device_count()} devices; lower '
              f'--config.batch_size or use --config.model.dtype=bfloat16') from e
        raise
      if not term_names:
        term_names = [k for k in m if k not in ('grad_norm', 'lr', 'finite', 'skipped')]
      pending.add(step, m, tokens)
      reporter.advance()

      out_of_time = bool(max_s) and sharding.all_hosts_agree(
          time.perf_counter() - t_start > max_s)
      last = step == total_steps or out_of_time
      do_ckpt = step % tcfg.checkpoint_every == 0 or last
      do_eval = bool(val_batches) and (last or (tcfg.eval_every and step % tcfg.eval_every == 0))
      if step % tcfg.log_every == 0 or do_ckpt or do_eval:
        _flush(pending, tcfg.nan_policy, config.batch_size, reporter, term_names, last_saved,
               counts)
      if do_eval:
        val = _evaluate(progs.eval_step, state, val_batches, mesh)
        reporter.write('val', step, val)
        ckpt.save_best(state, data.get_state(), step, val)
        reporter.plot()
      if do_ckpt:
        ckpt.save(state, data.get_state(), step)
        last_saved = step
      if out_of_time:
        reporter.message(f'stopped at step {step} of {total_steps}: train.max_minutes='
                         f'{tcfg.max_minutes} reached (rerun to continue from this checkpoint)')
        break
    counts.summary(reporter)
    ckpt.wait()
  finally:
    ckpt.close()
    if reporter is not None:
      reporter.plot()
      reporter.close()
  return state


def main(argv: Sequence[str] | argparse.Namespace,
         make_task: Callable[[ml_collections.ConfigDict], Task], debug: bool = False) -> int:
  """`cftrack train`: parse, start hosts, train. argv: the command line without the program and
  subcommand, or the flags cli already parsed (config_util.add_train_flags, plus .overrides).

  Returns 0, 2 after printing bad input (a command line, config or data: ConfigError,
  DataError), 1 after printing why the run stopped (TrainError, CheckpointError); debug: raise
  those errors instead (their traceback).
  """
  try:
    if isinstance(argv, argparse.Namespace):
      args = config_util.train_args(argv)
    else:
      args = config_util.parse_train_argv(argv)
    sharding.initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    train(args.config, args.workdir, make_task(args.config))
  except errors.CftrackError as e:
    if debug:
      raise
    print(f'cftrack train: error: {e}', file=sys.stderr)
    return 1 if isinstance(e, (TrainError, ckpt_lib.CheckpointError)) else 2
  return 0
