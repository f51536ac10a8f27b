"""`cftrack bench device --quick`: the GPU machine's one command, every section at CPU sizes.

The command must work before it meets a GPU, where it has a few minutes: each section runs here
(the small config instead of the paper's), and its figures land in the JSON as the section ends.
"""

from __future__ import annotations

import json

import pytest

from cftrack_jax import cli


@pytest.fixture(scope='module')
def device_quick(tmp_path_factory):
  path = tmp_path_factory.mktemp('bench') / 'device.json'
  assert cli.main(['bench', 'device', '--quick', '--json', str(path)]) == 0
  return json.loads(path.read_text())


def test_every_section_ran(device_quick):
  fig = device_quick
  assert fig['benchmark'] == 'device' and fig['device_backend'] == 'cpu'
  assert not [k for k in fig if k.endswith(('_error', '_skipped', '_oom'))], fig
  for section in ('train', 'forward', 'scene', 'association', 'demo'):
    assert fig[f'{section}_wall_s'] > 0, section


def test_bfloat16_train_step_and_forward(device_quick):
  # --quick runs bfloat16 only: the float32 step and forward are what the rest of the suite runs.
  fig = device_quick
  assert fig['train_bfloat16_loss_finite'] is True and fig['train_bfloat16_batch_size'] == 2
  assert fig['train_bfloat16_steps_per_s'] > 0 and fig['train_bfloat16_input'] == '224x128'
  assert fig['forward_bfloat16_ms_per_image'] > 0
  assert not any(k.startswith(('train_float32', 'forward_float32')) for k in fig)


def test_tracking_association_and_demo_figures(device_quick):
  fig = device_quick
  assert fig['scene_mode_ms_per_sample'] > 0 and fig['six_cameras_frames'] == 4
  assert fig['association_auto_method'] == 'sequential'   # 'auto' on a CPU
  assert fig['association_fastest'] in ('streamed', 'sequential', 'rounds')
  assert fig['demo_steps'] == 2 == fig['demo_total_steps']
  for key in ('demo_map', 'demo_nds', 'demo_amota', 'demo_recall'):
    assert 0.0 <= fig[key] <= 1.0, key
