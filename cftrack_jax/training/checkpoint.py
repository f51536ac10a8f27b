"""Orbax checkpoints of a run: the last few, the best, and warm starts from another run.

Layout of a workdir W:
  W/checkpoints/<step>/{state,data}  every train.checkpoint_every steps and at the end; the last
                                     train.keep are kept.
  W/best/<step>/{state,data}         the one checkpoint with the lowest validation
                                     train.best_metric (saved when validation runs).
`state` is the TrainState's arrays (StandardSave); `data` (JsonSave) is the step and every
host's data-iterator state, so a restarted run continues with the very next batch. Saves are
asynchronous: training continues while the arrays are written, and a checkpoint becomes
visible only once complete (a killed run leaves at most a temporary folder, which the next run
ignores).

`init_from(state, W0)` copies into a fresh state every parameter / BatchNorm statistic of W0's
latest checkpoint whose path and shape match, and reports what was new (absent in W0) or
skipped (a shape mismatch), e.g. the tracking model's pre_img / pre_hm layers and tracking head
when it starts from a detection run.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import pathlib
from typing import Any

from flax import traverse_util
import jax
from jax.experimental import multihost_utils
import numpy as np
import orbax.checkpoint as ocp

from cftrack_jax.core import errors
from cftrack_jax.training.state import TrainState


class CheckpointError(errors.CftrackError, RuntimeError):
  """A checkpoint that cannot be used (the message names the folder and the reason)."""


# ----------------------------------------------------------------------------- data iterator state

def _encode_data_state(state: Any) -> Any:
  """bytes (grain DataLoader) -> a JSON-able marker dict; dicts / str pass through."""
  if isinstance(state, (bytes, bytearray)):
    return {'__bytes_b64__': base64.b64encode(bytes(state)).decode('ascii')}
  return state


def _decode_data_state(state: Any) -> Any:
  if isinstance(state, dict) and set(state) == {'__bytes_b64__'}:
    return base64.b64decode(state['__bytes_b64__'])
  return state


def _all_hosts(text: str) -> list[str]:
  """Gathers one string per process (in process order); no collective on a single host."""
  if jax.process_count() == 1:
    return [text]
  raw = np.frombuffer(text.encode(), np.uint8)
  sizes = multihost_utils.process_allgather(np.array([raw.size], np.int32))
  padded = np.zeros(int(np.max(sizes)), np.uint8)
  padded[:raw.size] = raw
  rows = multihost_utils.process_allgather(padded)
  return [bytes(rows[i, :int(sizes[i, 0])]).decode() for i in range(rows.shape[0])]


# ------------------------------------------------------------------------------------- the manager

@dataclasses.dataclass
class Restored:
  state: TrainState
  data_state: Any      # this host's iterator state, for iterator.set_state
  step: int


class Checkpointer:
  """The run's two orbax CheckpointManagers: `checkpoints/` (last `keep`) and `best/` (1)."""

  def __init__(self, workdir: str | os.PathLike, keep: int, best_metric: str,
               async_save: bool = True):
    root = pathlib.Path(workdir).absolute()
    self.best_metric = best_metric
    options = dict(enable_async_checkpointing=async_save, create=True)
    self.last = ocp.CheckpointManager(
        root / 'checkpoints', item_names=('state', 'data'),
        options=ocp.CheckpointManagerOptions(max_to_keep=keep, **options))
    self.best = ocp.CheckpointManager(
        root / 'best', item_names=('state', 'data'),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=1, best_fn=lambda m: float(m[best_metric]), best_mode='min',
            keep_checkpoints_without_metrics=False, **options))

  def _args(self, state: TrainState, data_state: Any, step: int):
    hosts = _all_hosts(json.dumps(_encode_data_state(data_state)))
    data = {'step': step, 'hosts': [json.loads(h) for h in hosts]}
    return ocp.args.Composite(state=ocp.args.StandardSave(state.checkpoint_tree()),
                              data=ocp.args.JsonSave(data))

  def _finish_other(self, manager: ocp.CheckpointManager) -> None:
    """Multi-host: lets `manager` finish its save before the other one starts. Orbax's two
    managers use the same cross-host barrier names, so the end of one's asynchronous save and
    the start of the other's would collide ("Barrier ... is already ongoing") and hang the job."""
    if jax.process_count() > 1:
      manager.wait_until_finished()

  def save(self, state: TrainState, data_state: Any, step: int) -> None:
    """Saves (asynchronously) unless this step is already saved."""
    if self.last.latest_step() != step:
      self._finish_other(self.best)
      self.last.save(step, args=self._args(state, data_state, step), force=True)

  def save_best(self, state: TrainState, data_state: Any, step: int,
                metrics: dict[str, float]) -> None:
    if self.best_metric not in metrics:
      raise CheckpointError(f'train.best_metric={self.best_metric!r} is not among the '
                            f'validation metrics {sorted(metrics)}')
    if self.best.latest_step() != step:
      self._finish_other(self.last)
      self.best.save(step, args=self._args(state, data_state, step), force=True,
                     metrics={k: float(v) for k, v in metrics.items()})

  def restore_latest(self, target: TrainState) -> Restored | None:
    """The latest complete checkpoint into `target`'s structure and shardings, or None."""
    step = self.last.latest_step()
    if step is None:
      return None
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target.checkpoint_tree())
    try:
      out = self.last.restore(step, args=ocp.args.Composite(
          state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore()))
    except (ValueError, KeyError, TypeError) as e:
      raise CheckpointError(
          f'checkpoint {self.last.directory / str(step)} does not match this model/config '
          f'(resume needs the same config; use init_from to start another model): {e}') from e
    hosts = out['data']['hosts']
    if len(hosts) != jax.process_count():
      raise CheckpointError(f'checkpoint {self.last.directory / str(step)} was written by '
                            f'{len(hosts)} processes, this run has {jax.process_count()}')
    return Restored(state=target.replace_from_checkpoint(out['state']),
                    data_state=_decode_data_state(hosts[jax.process_index()]), step=step)

  def wait(self) -> None:
    self.last.wait_until_finished()
    self.best.wait_until_finished()

  def close(self) -> None:
    self.last.close()
    self.best.close()


# ---------------------------------------------------------------------------------------- init_from

@dataclasses.dataclass
class InitReport:
  """Flattened 'collection/a/b/kernel' paths of the warm start."""
  source: str
  step: int
  loaded: list[str]
  new: list[str]                      # in the model, absent from the source
  skipped: list[tuple[str, tuple, tuple]]  # (path, model shape, source shape)
  unused: list[str]                   # in the source, absent from the model

  def summary(self) -> str:
    lines = [f'init_from {self.source} (step {self.step}): loaded {len(self.loaded)}, '
             f'new {len(self.new)}, shape-skipped {len(self.skipped)}, unused {len(self.unused)}']
    lines += [f'  new: {p}' for p in self.new]
    lines += [f'  skipped: {p} model {m} != source {s}' for p, m, s in self.skipped]
    lines += [f'  unused: {p}' for p in self.unused]
    return '\n'.join(lines)


def _path_str(path) -> str:
  return '/'.join(str(getattr(k, 'key', getattr(k, 'idx', getattr(k, 'name', k)))) for k in path)


def read_arrays(workdir: str | os.PathLike, fields: tuple[str, ...] = ('params', 'batch_stats'),
                step: int | None = None) -> tuple[dict[str, np.ndarray], int]:
  """{'params/conv/kernel': array, ...} of `fields` of a run's checkpoint (default: latest).

  Host NumPy arrays, read without knowing the model (for init_from, tests and inspection).
  """
  folder = pathlib.Path(workdir).absolute() / 'checkpoints'
  if not folder.is_dir():
    raise CheckpointError(f'{str(workdir)!r} has no checkpoints/ folder')
  with ocp.CheckpointManager(folder, item_handlers={'state': ocp.PyTreeCheckpointHandler(),
                                                    'data': ocp.JsonCheckpointHandler()},
                             options=ocp.CheckpointManagerOptions(read_only=True)) as mgr:
    step = mgr.latest_step() if step is None else step
    if step is None:
      raise CheckpointError(f'{folder} holds no complete checkpoint')
    if step not in mgr.all_steps():
      raise CheckpointError(f'{folder} has no checkpoint of step {step}; it has steps '
                            f'{sorted(mgr.all_steps())}')
    meta = mgr.item_metadata(step)['state']
    missing = [f for f in fields if f not in meta]
    if missing:
      raise CheckpointError(f'{folder / str(step)}: no {missing} in the saved state')
    abstract = jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype),
                            {f: meta[f] for f in fields})
    partial = ocp.args.PyTreeRestore(
        item=abstract, restore_args=jax.tree.map(
            lambda _: ocp.RestoreArgs(restore_type=np.ndarray), abstract),
        partial_restore=True)
    out = mgr.restore(step, args=ocp.args.Composite(state=partial))['state']
  flat = jax.tree_util.tree_flatten_with_path(out)[0]
  return {_path_str(p): np.asarray(v) for p, v in flat}, step


def init_from(state: TrainState, workdir: str | os.PathLike) -> tuple[TrainState, InitReport]:
  """Copies matching params / batch_stats of workdir's latest checkpoint into `state`.

  The optimiser state is re-initialised for the merged parameters (a warm start, not a resume).
  """
  try:
    source, step = read_arrays(workdir)
  except CheckpointError as e:
    raise CheckpointError(f'init_from={str(workdir)!r}: {e}') from e
  report = InitReport(source=str(workdir), step=step, loaded=[], new=[], skipped=[], unused=[])
  seen = set()

  def merge(collection, tree):
    flat = traverse_util.flatten_dict(tree or {}, sep='/')
    out = {}
    for k, v in flat.items():
      path = f'{collection}/{k}'
      seen.add(path)
      if path not in source:
        report.new.append(path)
        out[k] = v
      elif source[path].shape != v.shape:
        report.skipped.append((path, tuple(v.shape), tuple(source[path].shape)))
        out[k] = v
      else:
        report.loaded.append(path)
        value = source[path].astype(v.dtype)
        out[k] = jax.make_array_from_callback(v.shape, v.sharding, lambda i, x=value: x[i])
    return traverse_util.unflatten_dict(out, sep='/') if out else tree

  params = merge('params', state.params)
  batch_stats = merge('batch_stats', state.batch_stats)
  report.unused = sorted(set(source) - seen)
  opt_state = jax.jit(state.tx.init, out_shardings=jax.tree.map(
      lambda x: x.sharding, state.opt_state))(params)
  return state.replace(params=params, batch_stats=batch_stats, opt_state=opt_state), report
