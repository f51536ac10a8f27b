"""The toy task's one-process baseline run, shared by test_trainer.py and
test_trainer_multihost.py (both in the xdist group 'train': one worker trains it once)."""

from __future__ import annotations

import pytest

from cftrack_jax.core import config_util
from cftrack_jax.training import trainer
from tests.helpers import toy_task


@pytest.fixture(scope='session')
def toy_baseline(tmp_path_factory):
  """(workdir, final TrainState, config) of the toy task trained in this process with its
  config file's settings. Read only: a test that trains writes into its own folder."""
  cfg = config_util.apply_overrides(toy_task.get_config(), [])
  workdir = tmp_path_factory.mktemp('toy_baseline') / 'run'
  final = trainer.train(cfg, workdir, toy_task.make_task(cfg))
  return workdir, final, cfg
