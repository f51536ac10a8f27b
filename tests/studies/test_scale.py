"""`cftrack study scale` (studies/scale.py): stage measurement, the custom split, the growth fit."""

from __future__ import annotations

import argparse
import json
import sys

import pytest

from cftrack_jax.data import pipeline
from studies import scale


def test_measure_reports_the_stage_and_its_children():
  # A child that holds ~200 MiB, under a parent that holds little: the stage's peak is the child's.
  code = ('import subprocess, sys; subprocess.run([sys.executable, "-c", '
          '"import time; b = bytearray(200 * 2**20); b[::4096] = b\\"x\\" * len(b[::4096]); '
          'time.sleep(0.5)"], check=True)')
  got = scale.measure([sys.executable, '-c', code], every_s=0.02)
  assert got['peak_rss_mib'] > 190 and got['wall_s'] > 0
  assert got['peak_tree_mib'] > 190   # parent and child together, sampled
  with pytest.raises(RuntimeError, match='failed .1.'):
    scale.measure([sys.executable, '-c', 'raise SystemExit(1)'])


def test_fit_is_the_least_squares_line():
  rows = [dict(scenes=n, track=dict(wall_s=2.0 + 0.5 * n, peak_rss_mib=900.0, peak_tree_mib=1.0))
          for n in (2, 4, 8)]
  f = scale.fit(rows, 'track')
  assert f['wall_s']['a'] == pytest.approx(2.0) and f['wall_s']['b_per_scene'] == pytest.approx(0.5)
  assert f['wall_s']['trainval'] == pytest.approx(2.0 + 0.5 * 850, abs=0.1)
  assert f['peak_rss_mib']['b_per_scene'] == pytest.approx(0.0, abs=1e-9)


def test_every_scene_is_one_custom_split_that_track_and_eval_read(tmp_path, synth_root):
  import shutil  # pylint: disable=g-import-not-at-top
  data = tmp_path / 'world'
  shutil.copytree(synth_root, data)
  samples = scale.write_split(data)
  scenes = json.loads((data / 'v1.0-mini' / 'scene.json').read_text())
  assert samples == sum(s['nbr_samples'] for s in scenes)
  names = pipeline.split_scenes(scale.SPLIT, data, 'v1.0-mini')
  assert names == {s['name'] for s in scenes}
  with pytest.raises(ValueError, match="unknown split 'nope'.*splits.json"):
    pipeline.split_scenes('nope', data, 'v1.0-mini')


@pytest.mark.slow
def test_a_small_scale_run_measures_every_stage(tmp_path):
  args = argparse.Namespace(config='studies/configs/scale.py', workdir=str(tmp_path),
                            overrides=['--config.sizes=2,3', '--config.samples_per_scene=3'])
  assert scale.run(args) == 0
  out = json.loads((tmp_path / 'scale.json').read_text())
  assert [r['scenes'] for r in out['rows']] == [2, 3]
  for row in out['rows']:
    for stage in scale.STAGES:
      assert row[stage]['wall_s'] > 0 and row[stage]['peak_rss_mib'] > 0, (row['scenes'], stage)
  assert set(out['fits']) == set(scale.STAGES)
  assert out['fits']['track']['wall_s']['trainval'] > 0
