"""tracking/split.py: what a split's tracking lost, reported per capacity; the ground-truth box
table."""

import jax
import numpy as np

from cftrack_jax.configs import synthetic_small
from cftrack_jax.data import nuscenes_reader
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


def test_box_table_widens_to_the_fullest_frame_and_reads_only_those_again(dense_root,
                                                                          monkeypatch):
  """The dense world at max_objs 150 (its CAM_FRONT frames hold 112-129 boxes, CAM_BACK
  205-229): the table's O is its fullest frame's box count, and every frame equals a reader
  that never cuts (max_objs = that count) read frame by frame; only the frames that were cut
  are read a second time."""
  cfg = synthetic_small.get_config()
  cfg.dataroot, cfg.version, cfg.data.max_objs = str(dense_root), 'v1.0-mini', 150
  nusc = nuscenes_reader.load_nuscenes(cfg.version, cfg.dataroot)
  scene = nusc.scene[0]
  tokens = [s['token'] for s in nuscenes_reader.scene_samples(nusc, scene)]
  entries = [(scene['name'], cam, tokens) for cam in ('CAM_FRONT', 'CAM_BACK')]
  calls = []
  read_boxes = nuscenes_reader.Reader.read_boxes

  def counted(self, token, camera, scene_name):
    calls.append(self.opts.max_objs)
    return read_boxes(self, token, camera, scene_name)

  monkeypatch.setattr(nuscenes_reader.Reader, 'read_boxes', counted)
  table = split_lib.annotated_box_table(cfg, entries, len(tokens) + 1, nusc)
  monkeypatch.undo()
  full = nuscenes_reader.Reader(nusc, nuscenes_reader.ReaderOptions.from_config(
      cfg.data, occlusion_filter=False, max_objs=1000))
  counts = {(cam, t): int(full.read_boxes(t, cam, scene['name'])[0].mask.sum())
            for _, cam, _ in entries for t in tokens}
  most = max(counts.values())
  assert most > 150 and min(counts.values()) <= 150         # some frames are cut, some are not
  assert calls.count(150) == len(counts)
  assert calls.count(most) == sum(n > 150 for n in counts.values())
  wide = nuscenes_reader.Reader(nusc, nuscenes_reader.ReaderOptions.from_config(
      cfg.data, occlusion_filter=False, max_objs=most))
  for name, cam, _ in entries:
    boxes = table[name, cam]
    assert boxes.mask.shape == (len(tokens) + 1, most) and not boxes.mask[-1].any()
    for i, t in enumerate(tokens):
      want, _ = wide.read_boxes(t, cam, name)
      for got_leaf, want_leaf in zip(jax.tree.leaves(jax.tree.map(lambda x: x[i], boxes)),
                                     jax.tree.leaves(want)):
        np.testing.assert_array_equal(got_leaf, want_leaf)
