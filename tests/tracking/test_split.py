"""tracking/split.py: what a split's tracking lost, reported per capacity."""

from cftrack_jax.configs import synthetic_small
from cftrack_jax.tracking import split as split_lib


def test_capacity_warnings_name_the_scenes_and_the_key():
  lost = {'scene-1': dict.fromkeys(split_lib.CAPACITIES, 0),
          'scene-2': dict.fromkeys(split_lib.CAPACITIES, 0)}
  assert not split_lib.capacity_warnings(lost, synthetic_small.get_config())
  lost['scene-1']['detections'], lost['scene-2']['detections'] = 4, 7
  lost['scene-2']['radar_points'] = 12
  lines = split_lib.capacity_warnings(lost, synthetic_small.get_config())
  assert len(lines) == 2
  assert lines[0].startswith('warning: 11 detections') and 'scene-1 (4), scene-2 (7)' in lines[0]
  assert 'raise --config.decode.K (now 32)' in lines[0]
  assert lines[1].startswith('warning: 12 radar points') and 'data.max_pc (now 256)' in lines[1]
