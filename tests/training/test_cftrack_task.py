"""The CFTrack train step (network + targets + losses + Adam) learns a fixed synthetic batch.

Acceptance of issue 3: the jitted step compiles once and, with the small config on the CPU,
reduces the loss on one fixed batch of the synthetic world by at least 80% within 200 steps.
"""

import jax
import numpy as np
import pytest

from cftrack_jax.data import pipeline
from cftrack_jax.training import cftrack_task
from cftrack_jax.training import sharding
from cftrack_jax.training import trainer


@pytest.fixture(scope='module')
def small_cfg(small_cfg_factory):
  cfg = small_cfg_factory()
  cfg.batch_size = 2
  cfg.learning_rate = 2e-3
  return cfg


def test_train_step_overfits_one_batch(small_cfg):
  cfg = small_cfg
  it = pipeline.make_train_iterator(cfg, cfg.cache_dir, split='all', train=False, num_epochs=1,
                                    shard_index=0, shard_count=1)
  batch = next(iter(it))
  assert int(np.asarray(batch.boxes.mask).sum()) > 0, 'the fixed batch must hold objects'
  task = cftrack_task.make_task(cfg)
  mesh = sharding.make_mesh()
  progs = trainer.programs(task, 'adam', cfg.learning_rate, (), mesh)
  state = trainer.create_train_state(task, progs.tx, 0, batch, mesh, progs.init)
  device_batch = sharding.shard_batch(batch, mesh)
  losses = []
  for step in range(1, 201):  # stops as soon as the last 10 steps average <= 20% of the first
    state, metrics = progs.train_step(state, device_batch)
    losses.append(metrics['loss'])
    if step % 10 == 0 and np.mean(jax.device_get(losses[-10:])) <= 0.2 * float(losses[0]):
      break
  losses = np.asarray(jax.device_get(losses))
  assert np.all(np.isfinite(losses))
  assert progs.train_step._cache_size() == 1, 'the train step recompiled'
  first, last = losses[0], losses[-10:].mean()
  print(f'loss {first:.2f} -> {last:.2f} ({1 - last / first:.0%} lower) in {len(losses)} steps')
  assert last <= 0.2 * first, (first, last)
