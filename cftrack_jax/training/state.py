"""The training state pytree and the optimiser that updates it.

`TrainState` holds everything a step changes: parameters, BatchNorm statistics (carried
explicitly, Flax's `batch_stats` collection), the optax state, the step counter, the base PRNG
key (each step folds its step number in) and the number of updates skipped for a non-finite
loss or gradient. The optax transformation is static metadata (`pytree_node=False`), so the
state passes through `jax.jit`, donation and orbax as a plain pytree of arrays.

The optimiser is the paper's (docs/reference.md §8): Adam with torch's defaults (b1 0.9, b2 0.999,
eps 1e-8), no weight decay, no warm-up, no clipping, and a step schedule multiplying the rate
by 0.1 at each of `train.lr_steps`. A boundary >= 1 is an epoch, a boundary in (0, 1) a
fraction of the run. A skipped (non-finite) update leaves the whole state, Adam's own step
count included, untouched, so after k skips the schedule runs k steps behind `step`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from flax import struct
import jax
import jax.numpy as jnp
import optax


@struct.dataclass
class TrainState:
  """params / batch_stats: Flax variable trees; opt_state: tx's state for params.

  step: [] i32 updates applied (or skipped) so far; rng: [2] u32 base key;
  skipped: [] i32 updates skipped by nan_policy='skip'; tx: the optax transformation (static).
  """
  params: Any
  batch_stats: Any
  opt_state: Any
  step: jax.Array
  rng: jax.Array
  skipped: jax.Array
  tx: optax.GradientTransformation = struct.field(pytree_node=False)

  @classmethod
  def create(cls, params, batch_stats, tx: optax.GradientTransformation,
             rng: jax.Array) -> 'TrainState':
    return cls(params=params, batch_stats=batch_stats, opt_state=tx.init(params),
               step=jnp.zeros((), jnp.int32), rng=rng, skipped=jnp.zeros((), jnp.int32), tx=tx)

  def checkpoint_tree(self) -> dict[str, Any]:
    """The arrays to save (everything but tx), as a plain dict."""
    return dict(params=self.params, batch_stats=self.batch_stats, opt_state=self.opt_state,
                step=self.step, rng=self.rng, skipped=self.skipped)

  def replace_from_checkpoint(self, tree: dict[str, Any]) -> 'TrainState':
    return self.replace(**tree)


def lr_boundaries(lr_steps: Sequence[float], total_steps: int,
                  steps_per_epoch: float) -> list[int]:
  """Step numbers of the LR drops: epochs (>= 1) times steps_per_epoch, fractions of the run."""
  out = []
  for b in lr_steps:
    if b <= 0:
      raise ValueError(f'train.lr_steps entry {b!r} must be > 0 (an epoch or a fraction)')
    out.append(int(round(b * total_steps)) if b < 1 else int(round(b * steps_per_epoch)))
  return sorted(out)


def make_schedule(learning_rate: float, boundaries: Sequence[int]) -> optax.Schedule:
  """lr * 0.1^k after the k-th boundary (CenterNet's step schedule)."""
  return optax.piecewise_constant_schedule(learning_rate, {int(b): 0.1 for b in boundaries})


def make_optimizer(name: str, schedule: optax.Schedule) -> optax.GradientTransformation:
  """The optimiser named by config.train.optimizer."""
  if name == 'adam':
    return optax.adam(schedule, b1=0.9, b2=0.999, eps=1e-8)
  raise ValueError(f"config.train.optimizer={name!r} is not supported (use 'adam', the paper's)")
