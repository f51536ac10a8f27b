"""A run folder written whole, from variables that did not come out of `cftrack train`.

`cftrack track --checkpoint W` and `cftrack train --config.init_from=W` read W as a training
run's: W/config.json (the resolved config) and W/checkpoints/STEP (orbax). `cftrack import`
(interop/import_weights.py) and the demo's reference detector (evaluation/demo.py) make one
from converted or committed variables through this module:

    state = state_from_variables(variables, config)      # the TrainState train would start from
    write(out, config, state, step, files={'import.json': text})

The folder appears at `out` only once complete: it is written beside it (.NAME.writing-PID) and
renamed into place; a failure or Ctrl-C removes the partial folder.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
import os
import pathlib
import shutil

import jax

from cftrack_jax.core import config_util
from cftrack_jax.core import interrupts
from cftrack_jax.training import cftrack_task
from cftrack_jax.training import checkpoint as ckpt_lib
from cftrack_jax.training import state as state_lib
from cftrack_jax.training import trainer


def state_from_variables(variables: dict, config) -> state_lib.TrainState:
  """The TrainState `cftrack train` starts from (trainer.create_train_state), holding
  `variables` ({'params', 'batch_stats'}): a fresh Adam state, step 0, the trainer's rng of
  config.seed; with config.loss.association > 0 the learned association weights at their init,
  as the task adds."""
  params = cftrack_task.with_association_params(config, dict(variables['params']))
  tx = state_lib.make_optimizer(config.train.optimizer,
                                state_lib.make_schedule(float(config.learning_rate), ()))
  _, train_rng = trainer.run_rngs(config.seed)
  # One compile for the Adam state, not one small one per parameter shape.
  create = jax.jit(lambda p, b, r: state_lib.TrainState.create(p, b, tx, r))
  return create(params, variables['batch_stats'], train_rng)


def write(out: str | os.PathLike, config, state: state_lib.TrainState, step: int,
          files: Mapping[str, str] | None = None,
          before_rename: Callable[[pathlib.Path], None] | None = None) -> pathlib.Path:
  """Writes config.json, `state`'s checkpoint at `step` and `files` ({name: text}) as the run
  folder `out`; returns it. `before_rename(out)` runs just before the rename (a last check that
  nobody filled `out` meanwhile); an empty folder at `out` is replaced."""
  out = pathlib.Path(out)
  out.parent.mkdir(parents=True, exist_ok=True)
  tmp = out.parent / f'.{out.name}.writing-{os.getpid()}'
  shutil.rmtree(tmp, ignore_errors=True)
  with interrupts.discard_on_interrupt(tmp):   # a hard exit on Ctrl-C skips the except below
    try:
      tmp.mkdir()
      config_util.write_config(config, tmp)
      ckpt = ckpt_lib.Checkpointer(tmp, config.train.keep, config.train.best_metric,
                                   async_save=False)
      try:
        ckpt.save(state, None, step)
        ckpt.wait()
      finally:
        ckpt.close()
      for name, text in (files or {}).items():
        (tmp / name).write_text(text)
      if before_rename is not None:
        before_rename(out)
      if out.is_dir():
        out.rmdir()
      os.replace(tmp, out)
    except BaseException:
      shutil.rmtree(tmp, ignore_errors=True)
      raise
  return out
