"""`cftrack bench device --quick`: the GPU machine's one command, every section at CPU sizes.

The command must work before it meets a GPU, where it has a few minutes: each section runs here
(the small config instead of the paper's), and its figures land in the JSON as the section ends.
Marked slow (about 7 CPU minutes, the suite's longest test): `make test-all` runs it, and `make
device-check` runs it alone, before the device tool is used (BENCHMARKS.md, "device").
"""

from __future__ import annotations

import json

import pytest

from cftrack_jax import cli


@pytest.mark.slow
def test_every_section_runs_at_cpu_sizes(tmp_path):
  """One test (one run of the command): a module fixture would run once per xdist worker."""
  path = tmp_path / 'device.json'
  assert cli.main(['bench', 'device', '--quick', '--json', str(path)]) == 0
  fig = json.loads(path.read_text())
  assert fig['benchmark'] == 'device' and fig['device_backend'] == 'cpu'
  assert not [k for k in fig if k.endswith(('_error', '_skipped', '_oom'))], fig
  for section in ('train', 'forward', 'scene', 'association', 'demo'):
    assert fig[f'{section}_wall_s'] > 0, section
  # --quick runs bfloat16 only: the float32 step and forward are what the rest of the suite runs.
  assert fig['train_bfloat16_loss_finite'] is True and fig['train_bfloat16_batch_size'] == 2
  assert fig['train_bfloat16_steps_per_s'] > 0 and fig['train_bfloat16_input'] == '224x128'
  assert fig['forward_bfloat16_ms_per_image'] > 0
  assert not any(k.startswith(('train_float32', 'forward_float32')) for k in fig)
  assert fig['scene_mode_ms_per_sample'] > 0 and fig['six_cameras_frames'] == 4
  assert fig['association_auto_method'] == 'sequential'   # 'auto' on a CPU
  assert fig['association_fastest'] in ('streamed', 'sequential', 'rounds')
  assert fig['demo_steps'] == 2 == fig['demo_total_steps']
  for key in ('demo_map', 'demo_nds', 'demo_amota', 'demo_recall'):
    assert 0.0 <= fig[key] <= 1.0, key
  assert fig['demo_map'] > 0.05   # the reference detects after two more steps
