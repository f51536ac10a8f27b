"""The training application (cftrack_jax/training/trainer.py) on the toy task
(tests/helpers/toy_task.py): resume, data parallel, warm start, non-finite guard, config
overrides, report files.

Two subprocesses (a run killed with SIGKILL, and a run on 2 host-platform devices) start in the
module fixture and run while the in-process baseline trains.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from cftrack_jax.core import config_util
from cftrack_jax.training import checkpoint
from cftrack_jax.training import metrics
from cftrack_jax.training import sharding
from cftrack_jax.training import trainer
from tests.helpers import toy_task
from tests.helpers.toy_task import STATE_FIELDS

# One xdist worker runs this module (`--dist loadgroup`), so the shared runs start once.
pytestmark = pytest.mark.xdist_group('train')
ROOT = pathlib.Path(__file__).resolve().parents[2]


def _config(*overrides: str):
  return config_util.apply_overrides(toy_task.get_config(), overrides)


def _command(workdir, *overrides: str) -> list[str]:
  return [sys.executable, '-m', 'tests.helpers.toy_task', '--config',
          'tests/helpers/toy_task.py', '--workdir', str(workdir),
          *[f'--config.{o}' for o in overrides]]


def _popen(argv, log: pathlib.Path, **env):
  """Starts argv with its stdout and stderr going to the file `log` (read with .log.read_text)."""
  with open(log, 'w') as f:
    proc = subprocess.Popen(argv, cwd=ROOT, env={**os.environ, **env}, stdout=f,
                            stderr=subprocess.STDOUT)
  proc.log = log
  return proc


def _steps(workdir) -> list[int]:
  folder = pathlib.Path(workdir) / 'checkpoints'
  return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit()) if folder.is_dir() \
      else []


def _assert_same_state(a: dict, b: dict, rtol: float, atol: float):
  assert sorted(a) == sorted(b)
  for k in a:
    np.testing.assert_allclose(a[k], b[k], rtol=rtol, atol=atol, err_msg=k)


KILL_ARGS = ('toy.delay=0.15',)


@pytest.fixture(scope='module')
def runs(tmp_path_factory, request):
  """Starts the killed and the 2-device subprocesses, then trains the baseline in-process (the
  shared toy_baseline, unless test_trainer_multihost.py's fixture trained it first)."""
  tmp = tmp_path_factory.mktemp('train')
  procs = {
      'two_dev': _popen(_command(tmp / 'two_dev'), tmp / 'two_dev.log',
                        XLA_FLAGS='--xla_force_host_platform_device_count=2'),
      'killed': _popen(_command(tmp / 'killed', *KILL_ARGS), tmp / 'killed.log'),
  }
  base, final, cfg = request.getfixturevalue('toy_baseline')
  yield dict(tmp=tmp, procs=procs, base=base, final=final, cfg=cfg)
  for p in procs.values():
    if p.poll() is None:
      p.kill()
    p.wait()


def test_killed_run_resumes_to_the_uninterrupted_result(runs):
  proc, workdir = runs['procs']['killed'], runs['tmp'] / 'killed'
  deadline = time.monotonic() + 120
  while not _steps(workdir) and proc.poll() is None and time.monotonic() < deadline:
    time.sleep(0.02)
  assert proc.poll() is None, f'the run ended before it was killed:\n{proc.log.read_text()}'
  assert _steps(workdir), 'no checkpoint appeared within 120 s'
  os.kill(proc.pid, signal.SIGKILL)
  assert proc.wait() == -signal.SIGKILL
  total = runs['cfg'].total_steps
  assert max(_steps(workdir)) < total  # killed mid-run
  # The same command again, in this process.
  argv = _command(workdir, *KILL_ARGS)[3:]
  assert trainer.main(argv, toy_task.make_task) == 0
  assert max(_steps(workdir)) == total
  resumed, _ = checkpoint.read_arrays(workdir, STATE_FIELDS)
  base, _ = checkpoint.read_arrays(runs['base'], STATE_FIELDS)
  _assert_same_state(resumed, base, rtol=1e-6, atol=1e-7)
  assert int(resumed['step']) == total
  # Every step of the resumed run was logged once per (kind, step) after de-duplication.
  train_steps = sorted(metrics.read_jsonl(workdir / 'metrics.jsonl')['train'])
  assert train_steps == list(range(2, total + 1, 2))


def test_grain_iterator_state_resumes_the_data_order(runs, tmp_path):
  """grain's DataLoader iterator (bytes state) through the checkpoint: a run cut back to its
  step-4 checkpoint and rerun ends where the uninterrupted one does."""
  cfg = _config('toy.grain=true', 'train.keep=3')
  task = toy_task.make_task(cfg)
  trainer.train(cfg, tmp_path / 'full', task)
  cut = tmp_path / 'cut'
  trainer.train(cfg, cut, task)
  assert _steps(cut) == [4, 8, 12]
  for step in (8, 12):
    shutil.rmtree(cut / 'checkpoints' / str(step))
  resumed = trainer.train(cfg, cut, task)
  assert int(resumed.step) == 12
  a, _ = checkpoint.read_arrays(tmp_path / 'full', STATE_FIELDS)
  b, _ = checkpoint.read_arrays(cut, STATE_FIELDS)
  _assert_same_state(a, b, rtol=1e-6, atol=1e-7)
  # A different data order gives a different result (the comparison above can fail).
  other, _ = checkpoint.read_arrays(runs['base'], STATE_FIELDS)
  assert not np.allclose(other['params/head/kernel'], a['params/head/kernel'])


def test_two_devices_equal_one_device(runs):
  proc = runs['procs']['two_dev']
  assert proc.wait(timeout=180) == 0, proc.log.read_text()
  assert 'on 2 devices' in proc.log.read_text()
  two, _ = checkpoint.read_arrays(runs['tmp'] / 'two_dev', STATE_FIELDS)
  one, _ = checkpoint.read_arrays(runs['base'], STATE_FIELDS)
  _assert_same_state(two, one, rtol=1e-4, atol=1e-5)


def test_final_state_and_reports(runs):
  base, final, cfg = runs['base'], runs['final'], runs['cfg']
  assert int(final.step) == cfg.total_steps and int(final.skipped) == 0
  # Kept: the last `keep` checkpoints, and one best (the validation at 6 or 12).
  assert _steps(base) == [8, 12]
  assert len([p for p in (base / 'best').iterdir() if p.name.isdigit()]) == 1
  records = metrics.read_jsonl(base / 'metrics.jsonl')
  assert sorted(records['train']) == [2, 4, 6, 8, 10, 12]
  assert sorted(records['val']) == [6, 12]
  assert {'loss', 'mse', 'l2', 'grad_norm', 'lr', 'examples_per_s', 'skipped'} <= set(
      records['train'][12])
  # The LR drops x0.1 after 0.75 of the run (lr_steps=(0.75,)): 9 updates, so from step 10.
  assert records['train'][8]['lr'] == pytest.approx(cfg.learning_rate)
  assert records['train'][12]['lr'] == pytest.approx(cfg.learning_rate * 0.1)
  # The model learns: the first logged loss is well above the last.
  assert records['train'][12]['loss'] < records['train'][2]['loss']
  assert list((base / 'tb').glob('events.out.tfevents.*'))
  assert (base / 'loss_curve.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
  saved = json.loads((base / 'config.json').read_text())
  assert saved['batch_size'] == cfg.batch_size and saved['train']['lr_steps'] == [0.75]


def test_init_from_loads_matching_and_reports_new(runs, tmp_path):
  cfg = _config('toy.extra=true', f'init_from={runs["base"]}', 'total_steps=1',
                'train.eval_every=0')
  task = toy_task.make_task(cfg)
  # The warm start itself, on a fresh state.
  it = task.make_train_iter(cfg, 0, 1, cfg.seed)
  example, _ = trainer.split_tokens(next(it))
  mesh = sharding.make_mesh()
  progs = trainer.programs(task, 'adam', cfg.learning_rate, (1,), mesh)  # as train() below
  fresh = trainer.create_train_state(task, progs.tx, cfg.seed, example, mesh, progs.init)
  warm, report = checkpoint.init_from(fresh, runs['base'])
  assert report.step == 12
  assert report.new == ['params/extra/bias', 'params/extra/kernel']
  assert report.skipped == [('params/head/kernel', (4, 1), (8, 1))]
  assert report.unused == []
  source, _ = checkpoint.read_arrays(runs['base'])
  np.testing.assert_array_equal(warm.params['conv']['kernel'], source['params/conv/kernel'])
  np.testing.assert_array_equal(warm.batch_stats['bn']['var'], source['batch_stats/bn/var'])
  np.testing.assert_array_equal(warm.params['extra']['kernel'], fresh.params['extra']['kernel'])
  # Through the loop: the report lands in the workdir.
  trainer.train(cfg, tmp_path, task)
  written = json.loads((tmp_path / 'init_from.json').read_text())
  assert written['new'] == report.new and 'params/conv/kernel' in written['loaded']


def test_nan_stop_names_step_tokens_and_term(tmp_path):
  cfg = _config('toy.nan_step=3', 'train.nan_policy=stop')
  with pytest.raises(trainer.NonFiniteError) as err:
    trainer.train(cfg, tmp_path, toy_task.make_task(cfg))
  text = str(err.value)
  assert 'step 3' in text and "'toy-8'" in text  # step 3's batch (index 2) starts at example 8
  assert 'mse=nan' in text and 'l2=' not in text
  assert _steps(tmp_path) == []  # nothing was saved past the bad step


def test_nan_skip_skips_and_counts(tmp_path):
  cfg = _config('toy.nan_step=3', 'train.nan_policy=skip')
  final = trainer.train(cfg, tmp_path, toy_task.make_task(cfg))
  assert int(final.step) == cfg.total_steps and int(final.skipped) == 1
  arrays, _ = checkpoint.read_arrays(tmp_path, STATE_FIELDS)
  assert all(np.isfinite(v).all() for v in arrays.values())
  assert metrics.read_jsonl(tmp_path / 'metrics.jsonl')['train'][4]['skipped'] == 1


def test_bad_batch_is_a_clear_error(tmp_path):
  cfg = _config('toy.bad_step=2')
  with pytest.raises(trainer.DataError, match=r"step 2 .*toy-4.*\['image'\] is float32"
                     r"\[4, 4, 8, 3\], expected float32\[4, 8, 8, 3\]"):
    trainer.train(cfg, tmp_path, toy_task.make_task(cfg))
  # The one DataError (core/errors.py, the dataset readers' too) is bad input: main() prints it
  # with exit status 2; a run that stops on its own (NonFiniteError, a TrainError) gives 1.
  argv = ['--config', str(ROOT / 'tests' / 'helpers' / 'toy_task.py'), '--workdir']
  assert trainer.main([*argv, str(tmp_path / 'b'), '--config.toy.bad_step=2'],
                      toy_task.make_task) == 2
  assert trainer.main([*argv, str(tmp_path / 'n'), '--config.toy.nan_step=3',
                       '--config.train.nan_policy=stop'], toy_task.make_task) == 1


def test_config_overrides_parse_by_type():
  cfg = _config('total_steps=7', 'learning_rate=3', 'train.nan_policy=skip',
                'model.pre_hm=false', 'train.lr_steps=40,55.5',
                'data.cameras=(CAM_BACK, CAM_FRONT)', 'init_from=runs/x')
  assert cfg.total_steps == 7 and isinstance(cfg.learning_rate, float) and cfg.learning_rate == 3
  assert cfg.train.nan_policy == 'skip' and cfg.model.pre_hm is False
  assert cfg.train.lr_steps == (40, 55.5) and cfg.data.cameras == ('CAM_BACK', 'CAM_FRONT')
  assert cfg.init_from == 'runs/x'
  args = config_util.parse_train_argv(
      ['--config', 'tests/helpers/toy_task.py', '--workdir=W', '--config.seed', '5',
       '--config.train.keep=1', '--num_processes', '1'])
  assert args.config.seed == 5 and args.config.train.keep == 1 and args.workdir == 'W'
  assert args.num_processes == 1 and args.coordinator is None


@pytest.mark.parametrize('override, message', [
    ('train.nonsense=1', "unknown key 'train.nonsense'"),
    ('nonsense.x=1', "unknown key 'nonsense'"),
    ('total_steps=ten', "--config.total_steps='ten': expected int"),
    ('model.pre_hm=maybe', "--config.model.pre_hm='maybe': expected bool"),
    ('train.lr_steps=5,x', "--config.train.lr_steps: element 'x' is not a number"),
    ('train=3', "'train' is a group of keys"),
    ('total_steps', 'not of the form --config.key=value'),
])
def test_bad_overrides_are_rejected(override, message):
  with pytest.raises(config_util.ConfigError, match=None) as err:
    _config(override)
  assert message in str(err.value)


def test_bad_command_lines_are_rejected(tmp_path):
  with pytest.raises(config_util.ConfigError, match='--workdir is required'):
    config_util.parse_train_argv(['--config', 'tests/helpers/toy_task.py'])
  with pytest.raises(config_util.ConfigError, match="unknown argument '--wokdir=W'"):
    config_util.parse_train_argv(['--config', 'tests/helpers/toy_task.py', '--wokdir=W'])
  with pytest.raises(config_util.ConfigError, match='does not exist'):
    config_util.load_config(tmp_path / 'missing.py')
  # main() turns them into a message and exit status 2.
  assert trainer.main(['--config', 'tests/helpers/toy_task.py', '--workdir', str(tmp_path),
                       '--config.bogus=1'], toy_task.make_task) == 2


def test_lr_boundaries_epochs_and_fractions():
  from cftrack_jax.training import state  # pylint: disable=g-import-not-at-top
  assert state.lr_boundaries((50,), total_steps=600, steps_per_epoch=10) == [500]
  assert state.lr_boundaries((0.5, 90), total_steps=1000, steps_per_epoch=5) == [450, 500]
  schedule = state.make_schedule(1.0, [3, 5])
  assert [float(schedule(s)) for s in (0, 2, 3, 4, 5, 9)] == pytest.approx(
      [1, 1, 0.1, 0.1, 0.01, 0.01])
  with pytest.raises(ValueError, match='must be > 0'):
    state.lr_boundaries((0,), 10, 1)


def test_distributed_settings_and_batch_split(monkeypatch):
  for name in (sharding.ENV_COORDINATOR, sharding.ENV_NUM_PROCESSES, sharding.ENV_PROCESS_ID):
    monkeypatch.delenv(name, raising=False)
  assert sharding.initialize_distributed() is False  # single process: nothing to start
  monkeypatch.setenv(sharding.ENV_NUM_PROCESSES, '2')
  with pytest.raises(ValueError, match='needs a coordinator address'):
    sharding.initialize_distributed()
  monkeypatch.setenv(sharding.ENV_COORDINATOR, 'localhost:1234')
  with pytest.raises(ValueError, match='without num_processes/process_id'):
    sharding.initialize_distributed()
  with pytest.raises(ValueError, match=r'process_id=2 outside \[0, num_processes=2\)'):
    sharding.initialize_distributed(process_id=2)
  assert sharding.per_host_batch_size(4) == 4
  mesh = sharding.make_mesh()
  batch = sharding.shard_batch({'x': np.arange(6.0).reshape(3, 2)}, mesh)
  assert batch['x'].shape == (3, 2) and batch['x'].sharding == sharding.data_sharding(mesh)
  np.testing.assert_array_equal(batch['x'], np.arange(6.0).reshape(3, 2))
  with pytest.raises(ValueError, match=r"batch leaf \['x'\] has shape \(\)"):
    sharding.shard_batch({'x': np.float32(1)}, mesh)


def test_a_failing_loss_curve_does_not_stop_training(tmp_path, monkeypatch, capsys):
  # matplotlib once raised a RecursionError from its text layout 2000 steps into a run, which
  # ended it: the picture is now skipped with a warning, the records are all kept.
  def broken(*_):
    raise RecursionError('maximum recursion depth exceeded in comparison')

  monkeypatch.setattr(metrics, 'plot_loss_curve', broken)
  reporter = metrics.Reporter(tmp_path, total_steps=2, initial_step=0)
  reporter.write('train', 1, {'loss': 1.0})
  reporter.plot()
  reporter.write('train', 2, {'loss': 0.5})
  reporter.close()
  assert 'loss_curve.png not redrawn (RecursionError' in capsys.readouterr().err
  assert [r['step'] for r in map(json.loads, (tmp_path / 'metrics.jsonl').read_text()
                                 .splitlines())] == [1, 2]


# ----------------------------------------------------------------------------- data counts
class _CountingIterator(toy_task.ToyIterator):
  """The toy batches, with counts(): 'lost_things' = the batch number from batch `first` on."""

  first = 3

  def counts(self) -> dict:
    return {'lost_things': self.index if self.index >= self.first else 0}


_THINGS = 'things beyond cfg.toy.max_things=1, not trained on: raise cfg.toy.max_things'


def _counting_task(cfg, first: int):
  counting = type('Counting', (_CountingIterator,), {'first': first})
  return dataclasses.replace(toy_task.make_task(cfg), make_train_iter=counting,
                             counts={'lost_things': _THINGS})


def test_data_counts_are_logged_and_warned_about(tmp_path, capsys):
  cfg = _config('total_steps=6', 'train.eval_every=0')
  trainer.train(cfg, tmp_path / 'lost', _counting_task(cfg, first=3))
  records = metrics.read_jsonl(tmp_path / 'lost' / 'metrics.jsonl')['train']
  # Per log interval (2 steps), the sum of its steps' counts.
  assert {s: r['lost_things'] for s, r in records.items()} == {2: 0, 4: 3 + 4, 6: 5 + 6}
  err = capsys.readouterr().err
  assert err.count('[train] warning:') == 2, err
  assert f'[train] warning: 7 lost_things in steps 3-4: {_THINGS}' in err
  assert f'[train] warning: in steps 1-6: 18 lost_things ({_THINGS})' in err
  # Nothing lost: 0 logged, no warning.
  trainer.train(cfg, tmp_path / 'none', _counting_task(cfg, first=100))
  records = metrics.read_jsonl(tmp_path / 'none' / 'metrics.jsonl')['train']
  assert {s: r['lost_things'] for s, r in records.items()} == {2: 0, 4: 0, 6: 0}
  assert '[train] warning' not in capsys.readouterr().err
  # A task that declares counts its iterator cannot give.
  task = dataclasses.replace(toy_task.make_task(cfg), counts={'lost_things': _THINGS})
  with pytest.raises(trainer.TrainError, match=r"counts \['lost_things'\].*no counts\(\)"):
    trainer.train(cfg, tmp_path / 'bad', task)


def _cftrack_run(cfg, workdir):
  """Two CFTrack steps of batch 2 (logged each), no validation; (train records, stderr)."""
  from cftrack_jax.training import cftrack_task  # pylint: disable=g-import-not-at-top
  cfg.batch_size, cfg.total_steps = 2, 2
  cfg.train.log_every, cfg.train.checkpoint_every, cfg.train.eval_every = 1, 100, 0
  task = dataclasses.replace(cftrack_task.make_task(cfg), eval_fn=None, make_val_batches=None)
  trainer.train(cfg, workdir, task)
  return metrics.read_jsonl(pathlib.Path(workdir) / 'metrics.jsonl')['train']


@pytest.mark.slow
def test_cftrack_training_counts_boxes_beyond_max_objs(small_cfg_factory, tmp_path, capsys):
  """The CFTrack task end to end (a cache converted for max_objs 2, one more compile of the
  step: slow; test_data_counts_are_logged_and_warned_about and test_convert's counts cover its
  parts in the default run)."""
  cfg = small_cfg_factory()
  cfg.data.max_objs = 2                     # the synthetic world has ~20 boxes per frame
  cfg.cache_dir = str(tmp_path / 'cache')   # converted for this max_objs by the task
  records = _cftrack_run(cfg, tmp_path / 'tiny')
  assert sorted(records) == [1, 2]
  assert all(r['lost_boxes'] > 0 and r['lost_radar_points'] == 0 for r in records.values())
  err = capsys.readouterr().err
  total = sum(r['lost_boxes'] for r in records.values())
  assert ('lost_boxes in step 1: ground-truth boxes beyond cfg.data.max_objs=2 per image, '
          'not trained on: raise cfg.data.max_objs' in err), err
  assert f'[train] warning: in steps 1-2: {total} lost_boxes (' in err
  assert 'max_pc' not in err                # 0 radar points lost: logged, not warned about


@pytest.mark.slow
def test_cftrack_training_with_the_default_sizes_loses_nothing(small_cfg_factory, tmp_path,
                                                               capsys):
  """The small config's max_objs (32) and max_pc (256) hold every box and point of the
  synthetic world (one more compile of the CFTrack step than the test above: slow)."""
  records = _cftrack_run(small_cfg_factory(), tmp_path / 'default')
  assert sorted(records) == [1, 2]
  assert all(r['lost_boxes'] == 0 and r['lost_radar_points'] == 0 for r in records.values())
  assert '[train] warning' not in capsys.readouterr().err
