"""Multi-host data parallelism for real: two processes under `jax.distributed` (CPU, gloo).

Two `python -m tests.helpers.toy_task` processes, one device each, coordinate through a local port
as two hosts of one job (the `--coordinator / --num_processes / --process_id` flags of `cftrack
train`). Each host reads only its half of every global batch (tests/helpers/toy_task.py splits the
same global batches over any number of hosts), `sharding.shard_batch` assembles the global
arrays, orbax writes one checkpoint for the job, and only host 0 writes the logs. The result must
equal the same training run in one process.
"""

from __future__ import annotations

import json
import os
import pathlib
import socket
import subprocess
import sys

import numpy as np
import pytest

from cftrack_jax.training import checkpoint
from cftrack_jax.training import metrics
from tests.helpers.toy_task import STATE_FIELDS

pytestmark = pytest.mark.xdist_group('train')  # the worker that has the toy task compiled
ROOT = pathlib.Path(__file__).resolve().parents[2]


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(('localhost', 0))
    return s.getsockname()[1]


def _start_job(work: pathlib.Path, *overrides: str) -> list:
  """Starts the two host processes of one job; returns [(Popen, log path)]."""
  address = f'localhost:{_free_port()}'
  env = {k: v for k, v in os.environ.items() if k != 'XLA_FLAGS'}  # one device per host
  work.mkdir(parents=True)
  procs = []
  for host in range(2):
    log = work.parent / f'{work.name}-host{host}.log'
    argv = [sys.executable, '-m', 'tests.helpers.toy_task', '--config',
            'tests/helpers/toy_task.py', '--workdir', str(work), '--coordinator', address,
            '--num_processes', '2', '--process_id', str(host),
            *[f'--config.{o}' for o in overrides]]
    with open(log, 'w') as f:
      procs.append((subprocess.Popen(argv, cwd=ROOT, env=env, stdout=f,
                                     stderr=subprocess.STDOUT), log))
  return procs


def _wait_job(procs, timeout: float = 240) -> tuple[list[int | None], list[str]]:
  """Waits for both hosts (killing a hung job); returns (exit codes, logs)."""
  codes = []
  try:
    codes = [p.wait(timeout=timeout) for p, _ in procs]
  except subprocess.TimeoutExpired:
    codes = [p.poll() for p, _ in procs]
  finally:
    for p, _ in procs:
      if p.poll() is None:
        p.kill()
        p.wait()
  return codes, [log.read_text() for _, log in procs]


@pytest.fixture(scope='module')
def two_hosts(tmp_path_factory, request):
  """Starts two 2-host jobs (a whole run, and one that stops on a time limit), trains the
  one-process baseline meanwhile (the shared toy_baseline, unless test_trainer.py's fixture
  trained it first), then waits for the jobs."""
  tmp = tmp_path_factory.mktemp('multihost')
  jobs = {'full': _start_job(tmp / 'two_hosts'),
          'timed': _start_job(tmp / 'timed', 'train.max_minutes=0.0001', 'toy.delay=0.05',
                              'toy.uneven_val=true')}
  one, _, cfg = request.getfixturevalue('toy_baseline')
  done = {name: _wait_job(procs) for name, procs in jobs.items()}
  yield dict(work=tmp / 'two_hosts', one=one, timed=tmp / 'timed', cfg=cfg,
             codes=done['full'][0], logs=done['full'][1], timed_codes=done['timed'][0],
             timed_logs=done['timed'][1])


def test_two_hosts_equal_one_process(two_hosts):
  for code, log in zip(two_hosts['codes'], two_hosts['logs']):
    assert code == 0, log
  assert 'on 2 devices (2 processes): batch 4 = 2 per host' in two_hosts['logs'][0]
  two, _ = checkpoint.read_arrays(two_hosts['work'], STATE_FIELDS)
  one, _ = checkpoint.read_arrays(two_hosts['one'], STATE_FIELDS)
  assert sorted(two) == sorted(one)
  for k in one:
    np.testing.assert_allclose(two[k], one[k], rtol=1e-4, atol=1e-5, err_msg=k)
  assert int(two['step']) == two_hosts['cfg'].total_steps


def test_two_hosts_log_once_and_validate_on_the_whole_batch(two_hosts):
  # Host 0 alone writes the logs: every (kind, step) once, and the validation losses, computed on
  # global batches assembled from both hosts' halves, equal the one-process ones.
  lines = [json.loads(line) for line in
           (two_hosts['work'] / 'metrics.jsonl').read_text().splitlines()]
  keys = [(r['kind'], r['step']) for r in lines]
  assert len(keys) == len(set(keys))
  two = metrics.read_jsonl(two_hosts['work'] / 'metrics.jsonl')['val']
  one = metrics.read_jsonl(two_hosts['one'] / 'metrics.jsonl')['val']
  assert sorted(two) == sorted(one) and two
  for step in one:
    np.testing.assert_allclose(two[step]['loss'], one[step]['loss'], rtol=1e-4)


def test_two_hosts_stop_together_on_the_time_limit(two_hosts):
  # Each host measures its own clock and host 0's decision is broadcast (a host that stopped
  # alone would leave the other hanging in the next collective): the job stops early, cleanly.
  # Its hosts also hold different numbers of validation batches (toy.uneven_val): they validate
  # on the batches all of them have, instead of one waiting for the other's extra collective.
  for code, log in zip(two_hosts['timed_codes'], two_hosts['timed_logs']):
    assert code == 0, log
  assert 'train.max_minutes=0.0001 reached' in two_hosts['timed_logs'][0]
  steps = sorted(int(p.name) for p in (two_hosts['timed'] / 'checkpoints').iterdir())
  assert steps and steps[-1] < two_hosts['cfg'].total_steps
  assert steps[-1] in metrics.read_jsonl(two_hosts['timed'] / 'metrics.jsonl')['val']
