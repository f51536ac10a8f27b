"""Smoke tests of `cftrack bench` (benchmarks/suite.py): the command, its JSON and its table.

Only the cheapest benchmark runs here (`bench data --quick`, on the shared synthetic world via
$CFTRACK_NUSCENES_REAL and $CFTRACK_NUSCENES_REAL_6CAM, which benchmarks/data.py honours); the
heavy ones are run by hand for BENCHMARKS.md.
"""

from __future__ import annotations

import json
import os

import jax
import pytest

from benchmarks import suite
from cftrack_jax import cli


@pytest.fixture(scope='module')
def data_quick(synth_root, tmp_path_factory):
  path = tmp_path_factory.mktemp('bench') / 'sub' / 'data.json'
  with pytest.MonkeyPatch.context() as mp:
    mp.setenv('CFTRACK_NUSCENES_REAL', str(synth_root))
    mp.setenv('CFTRACK_NUSCENES_REAL_6CAM', str(synth_root))
    assert cli.main(['bench', 'data', '--quick', '--json', str(path)]) == 0
  return json.loads(path.read_text())


def _cpuinfo_model() -> str:
  with open('/proc/cpuinfo') as f:
    return next(line.split(':', 1)[1].strip() for line in f if line.startswith('model name'))


def test_data_quick_json_has_machine_and_figures(data_quick):
  fig = data_quick
  assert fig['benchmark'] == 'data' and fig['quick'] is True
  if os.path.exists('/proc/cpuinfo'):
    assert fig['machine_cpu'] == _cpuinfo_model()
  assert fig['machine_cores'] == os.cpu_count()
  assert fig['machine_jax_backend'] == jax.default_backend()
  assert fig['machine_device_kind'] == jax.devices()[0].device_kind
  # --quick runs the small config only, with its batch size and resolution.
  assert fig['small_batch_size'] == 8 and (fig['small_input_w'], fig['small_input_h']) == (224, 128)
  assert not any(k.startswith('paper_') for k in fig)
  for key in ('small_convert_samples_per_s', 'small_pipeline_batches_per_s',
              'small_host_ms_per_sample', 'bench_wall_s', 'convert_workers_1_samples_per_s',
              'convert_workers_2_samples_per_s', 'convert_workers_2_speedup'):
    assert fig[key] > 0, key
  assert fig['convert_workers_1_speedup'] == 1.0 and fig['convert_workers_sequences'] == 4
  assert fig['small_convert_ms_per_sample'] == pytest.approx(
      1e3 / fig['small_convert_samples_per_s'])


def test_json_is_flat_and_names_ratios_speedup(data_quick):
  for key, value in data_quick.items():
    assert isinstance(value, (int, float, str, bool, list)), key
    assert 'speedup' not in key or key.endswith('_speedup'), key


def test_figures_are_checked():
  ok = suite._check_flat('x', {'fusion_speedup': 2.0, 'hw': (1, 2)})
  assert ok == {'fusion_speedup': 2.0, 'hw': [1, 2]}
  with pytest.raises(suite.BenchError, match="'speedup_fusion'.*<what>_speedup"):
    suite._check_flat('x', {'speedup_fusion': 2.0})
  with pytest.raises(suite.BenchError, match="'nested'.*flat"):
    suite._check_flat('x', {'nested': {'a': 1}})
  with pytest.raises(suite.BenchError, match='returned list'):
    suite._check_flat('x', [1.0])


def test_unknown_benchmark_is_refused(capsys):
  with pytest.raises(SystemExit) as e:
    cli.main(['bench', 'nope'])
  assert e.value.code == 2
  assert "invalid choice: 'nope'" in capsys.readouterr().err
  with pytest.raises(suite.BenchError, match="unknown benchmark 'nope'.*data, model, track"):
    suite.run_benchmark('nope')


def test_table_has_a_row_per_figure_with_its_unit():
  fig = {'association_speedup': 3.25, 'small_examples_per_s': 4.0, 'track_ms_per_frame': 1.5,
         'eval_parallel_s': 2.0, 'eval_identical': True, 'small_input': '224x128'}
  rows = suite.table(fig).splitlines()[2:]
  assert len(rows) == len(fig)
  got = {r.split()[0]: r.split()[1:] for r in rows}
  assert got == {'association_speedup': ['3.25', 'x'], 'small_examples_per_s': ['4', 'examples/s'],
                 'track_ms_per_frame': ['1.5', 'ms/frame'], 'eval_parallel_s': ['2', 's'],
                 'eval_identical': ['True'], 'small_input': ['224x128']}


def test_cpu_model_reads_cpuinfo(tmp_path):
  info = tmp_path / 'cpuinfo'
  info.write_text('processor\t: 0\nvendor_id\t: X\nmodel name\t: Test CPU @ 1.00GHz\n\n'
                  'processor\t: 1\nmodel name\t: Test CPU @ 1.00GHz\n')
  assert suite.cpu_model(info) == 'Test CPU @ 1.00GHz'
  assert suite.cpu_model(tmp_path / 'missing')  # falls back to the platform's name
