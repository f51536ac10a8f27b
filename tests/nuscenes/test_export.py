"""The nuScenes export (cftrack_jax/nuscenes/export.py) of detections: the 500-box cap per sample,
by score and counted; every field the devkit's DetectionBox accepts. (Tracks through the export,
scored by the devkit: tests/e2e/test_gt_tracking.py.)"""

from __future__ import annotations

import types as pytypes

import numpy as np
from nuscenes.eval.detection.data_classes import DetectionBox
import pytest

from cftrack_jax.core import types
from cftrack_jax.nuscenes import export


def test_detection_export_and_the_500_cap():
  t, m = 2, 600
  rng = np.random.default_rng(0)
  out = pytypes.SimpleNamespace(
      id=np.tile(np.arange(m), (t, 1)), score=rng.uniform(0, 1, (t, m)),
      cls=rng.integers(0, 10, (t, m)), location=rng.normal(0, 5, (t, m, 3)) + [0, 0, 20],
      dim=np.ones((t, m, 3)), rot_y=rng.uniform(-3, 3, (t, m)), velocity=np.zeros((t, m, 3)),
      attribute=rng.integers(-1, 8, (t, m)), valid=np.ones((t, m), bool))
  out.valid[1] = False
  seq = export.sequence_boxes(out, np.tile(np.eye(4), (t, 1, 1)), np.tile(np.eye(4), (t, 1, 1)),
                              ['a', 'b'], kind='detection')
  cut = {}
  res = export.results_dict([seq], ['a', 'b', 'c'], kind='detection', cut=cut)
  assert cut == {'a': m - 500}                                # counted, per sample
  assert len(res['results']['a']) == 500 and res['results']['b'] == res['results']['c'] == []
  scores = [b['detection_score'] for b in res['results']['a']]
  assert scores == sorted(scores, reverse=True) and scores[-1] >= np.sort(out.score[0])[-500]
  for b in res['results']['a']:
    DetectionBox.deserialize(b)                              # the devkit accepts every field
    lo, hi = types.ATTRIBUTE_RANGE[b['detection_name']]
    if lo == hi:
      assert b['attribute_name'] == ''
    else:
      assert b['attribute_name'] in types.ATTRIBUTES[lo:hi]
  with pytest.raises(export.ExportError, match='not in the split'):
    export.results_dict([seq], ['a'], kind='detection')


def test_results_written_part_by_part_are_the_one_file(tmp_path):
  """ResultsWriter (one scene batch's samples at a time) writes write_results(results_dict)'s
  file byte for byte; a sample in two parts and an error midway are refused / leave nothing."""
  t, m = 3, 4
  rng = np.random.default_rng(1)

  def seq(tokens):
    out = pytypes.SimpleNamespace(
        id=rng.integers(0, 9, (t, m)), score=rng.uniform(0, 1, (t, m)),
        cls=rng.integers(0, 7, (t, m)), location=rng.normal(0, 5, (t, m, 3)) + [0, 0, 20],
        dim=np.ones((t, m, 3)), rot_y=rng.uniform(-3, 3, (t, m)),
        velocity=rng.normal(0, 1, (t, m, 3)), attribute=rng.integers(-1, 8, (t, m)),
        valid=(rng.uniform(0, 1, (t, m)) < 0.7) & np.array([[tok is not None] for tok in tokens]))
    eye = np.tile(np.eye(4), (t, 1, 1))
    return export.sequence_boxes(out, eye, eye, tokens, kind='tracking')

  parts = [([seq(['a', 'b', 'c']), seq(['a', 'b', 'c'])], ['a', 'b', 'c']),   # two cameras
           ([seq(['d', 'e', None])], ['d', 'e'])]
  export.write_results(tmp_path / 'one.json', export.results_dict(
      [s for p, _ in parts for s in p], [tok for _, toks in parts for tok in toks]))
  with export.ResultsWriter(tmp_path / 'parts.json', 'tracking') as w:
    for per_sequence, tokens in parts:
      w.add(per_sequence, tokens)
  assert (tmp_path / 'parts.json').read_bytes() == (tmp_path / 'one.json').read_bytes()
  assert sorted(p.name for p in tmp_path.iterdir()) == ['one.json', 'parts.json']

  with pytest.raises(export.ExportError, match="'b' was already written"):
    with export.ResultsWriter(tmp_path / 'twice.json') as w:
      w.add(*parts[0])
      w.add([], ['b'])
  with pytest.raises(export.ExportError, match='not in the split'):
    with export.ResultsWriter(tmp_path / 'bad.json') as w:
      w.add(*parts[0])
      w.add(parts[1][0], ['d'])
  assert sorted(p.name for p in tmp_path.iterdir()) == ['one.json', 'parts.json']
