"""A tiny complete `Task` for the training-loop tests: a conv net with BatchNorm on random images.

The model is conv -> BatchNorm -> relu -> global mean -> dense (plus a 'extra' dense layer when
config.toy.extra is set, for init_from); the target is a fixed linear function of the per-channel
image means, so the loss goes down. Every example is a deterministic function of (seed, example
index), and host h of H reads examples [b B + h B / H, b B + (h + 1) B / H) of global batch b, so
the global batches are the same however many hosts split them. The iterator's whole state is the
index of the next batch, exactly the get_state / set_state contract of grain's iterators.

Also a config file (get_config: cftrack_jax/configs/synthetic_small.py plus a `toy` group) and a
command line entry for subprocess runs:
  python -m tests.helpers.toy_task --config tests/helpers/toy_task.py --workdir W \
    [--config.key=value ...]
"""

from __future__ import annotations

import functools
import sys
import time

import flax.linen as nn
import grain.python as grain
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from cftrack_jax.configs import synthetic_small
from cftrack_jax.training import trainer

IMAGE = (8, 8, 3)
# The TrainState fields the tests compare between runs (checkpoint.read_arrays).
STATE_FIELDS = ('params', 'batch_stats', 'opt_state', 'step', 'rng', 'skipped')


def get_config() -> ml_collections.ConfigDict:
  c = synthetic_small.get_config()
  c.total_steps = 12
  c.batch_size = 4
  c.learning_rate = 1e-2
  c.train.lr_steps = (0.75,)
  c.train.log_every = 2
  c.train.checkpoint_every = 4
  c.train.eval_every = 6
  c.train.keep = 2
  c.toy = t = ml_collections.ConfigDict()
  t.extra = False        # one more dense layer (a 'bigger' model for init_from)
  t.nan_step = 0         # > 0: the batch of this step has a NaN target
  t.bad_step = 0         # > 0: the batch of this step has a wrongly shaped image
  t.delay = 0.0          # seconds of sleep per batch (so a test can kill the run mid-way)
  t.val_batches = 2
  t.grain = False        # read through a grain DataLoader instead of ToyIterator
  t.uneven_val = False   # host 1 has one validation batch fewer (multi-host tests)
  return c


class ToyNet(nn.Module):
  extra: bool = False

  @nn.compact
  def __call__(self, x, train: bool):
    x = nn.Conv(8, (3, 3), use_bias=False, name='conv')(x)  # BatchNorm makes a bias moot
    x = nn.BatchNorm(use_running_average=not train, momentum=0.9, name='bn')(x)
    x = nn.relu(x).mean(axis=(1, 2))
    if self.extra:
      x = nn.relu(nn.Dense(4, name='extra')(x))
    return nn.Dense(1, name='head')(x)[:, 0]


def make_batch(seed: int, first: int, size: int) -> dict:
  """Examples first .. first + size - 1 as one batch."""
  images, targets = [], []
  for e in range(first, first + size):
    image = np.random.default_rng([seed, e]).normal(size=IMAGE).astype(np.float32)
    images.append(image)
    targets.append(image.mean(axis=(0, 1)) @ np.array([1.0, -2.0, 0.5], np.float32))
  tokens = np.array([f'toy-{e}' for e in range(first, first + size)])
  return {'image': np.stack(images), 'target': np.asarray(targets, np.float32),
          'sample_tokens': tokens}


def host_first(batch_index: int, global_batch: int, shard_index: int, shard_count: int) -> int:
  """The first example of this host's part of global batch `batch_index`."""
  return batch_index * global_batch + shard_index * (global_batch // shard_count)


class ToyIterator:
  """Endless deterministic batches; state = {'index': next batch index}."""

  def __init__(self, cfg, shard_index: int, shard_count: int, seed: int):
    self.cfg, self.shard, self.count, self.seed = cfg, shard_index, shard_count, seed
    self.size = cfg.batch_size // shard_count
    self.index = 0

  def __iter__(self):
    return self

  def __next__(self) -> dict:
    first = host_first(self.index, self.cfg.batch_size, self.shard, self.count)
    batch = make_batch(self.seed, first, self.size)
    self.index += 1
    if self.index == self.cfg.toy.nan_step:  # the batch of step nan_step (steps count from 1)
      batch['target'][0] = np.nan
    if self.index == self.cfg.toy.bad_step:
      batch['image'] = batch['image'][:, :4]
    if self.cfg.toy.delay:
      time.sleep(self.cfg.toy.delay)
    return batch

  def get_state(self) -> dict:
    return {'index': self.index}

  def set_state(self, state: dict) -> None:
    self.index = int(state['index'])


class ToySource:
  """The same examples as a grain RandomAccessDataSource (record i = example i)."""

  def __init__(self, seed: int, size: int = 64):
    self.seed, self.size = seed, size

  def __len__(self) -> int:
    return self.size

  def __repr__(self) -> str:  # grain checks the source of a restored state by its repr
    return f'ToySource(seed={self.seed}, size={self.size})'

  def __getitem__(self, i: int) -> dict:
    return {k: v[0] for k, v in make_batch(self.seed, int(i), 1).items()}


def make_grain_iter(cfg, shard_index: int, shard_count: int, seed: int):
  """A grain DataLoader iterator (shuffled, endless, sharded): get_state() returns bytes."""
  source = ToySource(seed)
  sampler = grain.IndexSampler(
      len(source), grain.ShardOptions(shard_index, shard_count, drop_remainder=True),
      shuffle=True, num_epochs=None, seed=seed)
  loader = grain.DataLoader(
      data_source=source, sampler=sampler, worker_count=0,
      operations=[grain.Batch(cfg.batch_size // shard_count, drop_remainder=True)])
  return iter(loader)


@functools.lru_cache(maxsize=None)
def model_fns(extra: bool):
  """(init, loss_fn, eval_fn) of the toy net: one set per model, so that runs in one process
  share the loop's compilations."""
  net = ToyNet(extra=extra)

  def init(rng, batch):
    variables = net.init(rng, batch['image'], train=False)
    return variables['params'], variables['batch_stats']

  def loss_fn(params, batch_stats, batch, rng, train=True):
    del rng
    pred, updates = net.apply({'params': params, 'batch_stats': batch_stats}, batch['image'],
                              train=train, mutable=['batch_stats'])
    mse = jnp.mean((pred - batch['target']) ** 2)
    l2 = 1e-4 * sum(jnp.sum(p ** 2) for p in jax.tree.leaves(params))
    return mse + l2, ({'mse': mse, 'l2': l2}, updates['batch_stats'])

  def eval_fn(params, batch_stats, batch):
    pred = net.apply({'params': params, 'batch_stats': batch_stats}, batch['image'], train=False)
    return {'loss': jnp.mean((pred - batch['target']) ** 2)}

  return init, loss_fn, eval_fn


def make_val_batches(cfg) -> list[dict]:
  """This host's parts of the validation batches."""
  host, hosts = jax.process_index(), jax.process_count()
  count = cfg.toy.val_batches - (1 if cfg.toy.uneven_val and host == 1 else 0)
  return [make_batch(cfg.seed + 1000, host_first(i, cfg.batch_size, host, hosts),
                     cfg.batch_size // hosts) for i in range(count)]


def make_task(cfg: ml_collections.ConfigDict) -> trainer.Task:
  init, loss_fn, eval_fn = model_fns(bool(cfg.toy.extra))
  return trainer.Task(init=init, loss_fn=loss_fn, eval_fn=eval_fn,
                      make_train_iter=make_grain_iter if cfg.toy.grain else ToyIterator,
                      make_val_batches=make_val_batches, steps_per_epoch=4)


if __name__ == '__main__':
  sys.exit(trainer.main(sys.argv[1:], make_task))
