"""`cftrack study heldout` (studies/heldout.py): checkpoints on held-out worlds, the spread."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from cftrack_jax.configs import synthetic_small
from cftrack_jax.core import config_util
from cftrack_jax.evaluation import demo
from studies import heldout
from studies.configs import heldout as heldout_config


def test_checkpoints_are_named_run_folders(tmp_path):
  (tmp_path / 'a').mkdir()
  (tmp_path / 'a' / 'config.json').write_text('{}')
  assert heldout.checkpoints([f'ref={tmp_path / "a"}']) == {'ref': str(tmp_path / 'a')}
  for bad, match in ((['ref'], 'expected NAME=RUN'), ([f'={tmp_path}'], 'expected NAME=RUN'),
                     ([f'x={tmp_path}'], 'has no config.json'), ([], 'at least one'),
                     ([f'r={tmp_path / "a"}', f'r={tmp_path / "a"}'], 'given twice')):
    with pytest.raises(ValueError, match=match):
      heldout.checkpoints(bad)


def test_summary_is_the_mean_and_sample_spread_over_worlds():
  """Hand-made rows of two checkpoints on three worlds (one row missing a metric's value)."""
  metrics = heldout.DETECTION + heldout.TRACKING
  rows = {}
  for seed, base in ((1, 0.1), (2, 0.2), (3, 0.6)):
    for name, shift in (('a', 0.0), ('b', 0.1)):
      row = {k: base + shift for k in metrics}
      row['per_class_ap'] = {'car': base, 'bus': 2 * base}
      row['ablation'] = {v: {k: base + shift + (0.01 * seed if v == 'full' else 0.0)
                             for k in heldout.ablation_lib.COLUMNS} for v in ('pixel', 'full')}
      rows[f'{name}/{seed}'] = row
  rows['b/3']['mate'] = None                     # the devkit's NaN, as metrics.json holds it
  s = heldout.summarize(rows, ['a', 'b'], (1, 2, 3))
  assert s['a']['map']['mean'] == pytest.approx(0.3)
  assert s['a']['map']['std'] == pytest.approx(np.std([0.1, 0.2, 0.6], ddof=1))
  assert s['b']['amota']['mean'] == pytest.approx(0.4) and s['b']['amota']['n'] == 3
  assert s['b']['mate'] == dict(mean=pytest.approx(0.25), std=pytest.approx(np.std([.2, .3],
                                                                                  ddof=1)), n=2)
  assert s['a']['per_class_ap']['bus']['mean'] == pytest.approx(0.6)
  assert s['b']['ablation']['full']['ids']['mean'] == pytest.approx(0.42)
  # The paired difference to the first variant: 0.01, 0.02, 0.03 on the three worlds.
  assert s['b']['ablation_delta']['full']['amota']['mean'] == pytest.approx(0.02)
  assert s['b']['ablation_delta']['full']['amota']['std'] == pytest.approx(0.01)
  assert s['b']['ablation_delta']['pixel']['ids'] == dict(mean=0.0, std=0.0, n=3)
  assert s['b']['delta']['amota'] == dict(mean=pytest.approx(0.1), std=pytest.approx(0.0), n=3)
  assert s['b']['delta']['mate']['n'] == 2 and s['a']['delta']['map']['mean'] == 0.0
  assert heldout.summarize(rows, ['a', 'b'], (1, 2, 3), 'b')['a']['delta']['amota']['mean'] == \
      pytest.approx(-0.1)
  with pytest.raises(ValueError, match="baseline 'c'"):
    heldout.summarize(rows, ['a', 'b'], (1, 2, 3), 'c')
  assert heldout.summarize(rows, ['a'], (1,))['a']['map'] == dict(mean=0.1, std=0.0, n=1)
  text = heldout.markdown(s, heldout_config.get_config())
  assert '3 held-out worlds' in text and '| a | 0.300 ± 0.265 |' in text
  assert "Association ablation, b's recorded detections" in text
  assert 'Paired differences to a' in text and '| b | 0.100 ± 0.000 |' in text


@pytest.mark.slow
def test_the_reference_on_one_small_heldout_world(tmp_path):
  """The committed reference tracked and scored on a held-out world, its ablation replayed."""
  variables, prov = demo.reference()
  cfg = config_util.apply_overrides(synthetic_small.get_config(),
                                    [f'--config.{o}' for o in prov['overrides']])
  run_dir = demo.reference_run_folder(tmp_path / 'reference', cfg, variables, prov['steps'])
  args = argparse.Namespace(
      config='studies/configs/heldout.py', workdir=str(tmp_path / 'w'),
      checkpoint=[f'ref={run_dir}'],
      overrides=['--config.seeds=1', '--config.scenes=2', '--config.samples_per_scene=4',
                 '--config.overrides=track.num_slots=40,track.max_age=3'])
  assert heldout.run(args) == 0
  out = json.loads((tmp_path / 'w' / 'heldout.json').read_text())
  row = out['rows']['ref/1']
  assert 0 < row['map'] <= 1 and set(row['ablation']) == set(heldout.ablation_lib.VARIANTS)
  assert out['summary']['ref']['map']['n'] == 1
  run = json.loads((tmp_path / 'w' / 'ref' / heldout.world_name(
      config_util.apply_overrides(heldout_config.get_config(), args.overrides), 1) / 'run.json'
                    ).read_text())
  assert run['config']['track']['num_slots'] == 40 and run['config']['track']['max_age'] == 3
  assert (tmp_path / 'w' / 'heldout.md').read_text().startswith('1 held-out worlds')


def test_a_rerun_reuses_only_rows_scored_the_same_way(tmp_path, monkeypatch):
  """Rows are keyed NAME/SEED; one is reused only when the call would score it with the same
  checkpoint, world, mode, overrides and ablation (before: any row of the name was, so a rerun
  with other overrides mixed rows scored two ways in one table)."""
  from cftrack_jax import cli  # pylint: disable=g-import-not-at-top
  run = tmp_path / 'run'
  run.mkdir()
  (run / 'config.json').write_text('{}')
  calls = []

  def fake_score(c, run_dir, data, out, ablation, nusc):
    calls.append((list(c.overrides), ablation))
    return {k: 0.5 for k in heldout.DETECTION + heldout.TRACKING} | {'per_class_ap': {}}

  monkeypatch.setattr(heldout, 'world', lambda c, work, seed: work / f'world{seed}')
  monkeypatch.setattr(heldout, 'score', fake_score)
  monkeypatch.setattr(heldout.nuscenes_reader, 'load_nuscenes', lambda *a: None)
  base = ['study', 'heldout', '--workdir', str(tmp_path / 'w'), '--checkpoint', f'a={run}',
          '--config.seeds=1', '--config.ablation=']
  for extra in ([], [], ['--config.overrides=decode.K=64'], ['--config.overrides=decode.K=64'],
                ['--config.overrides=decode.K=64', '--config.ablation=a']):
    assert heldout.run(cli.parse_args(base + extra)) == 0
  assert calls == [([], False), (['decode.K=64'], False), (['decode.K=64'], True)]
  rows = json.loads((tmp_path / 'w' / 'heldout.json').read_text())['rows']
  assert rows['a/1']['settings'] == dict(checkpoint=str(run), world='world-demo-1cam-12x20-s1',
                                         mode='', overrides=['decode.K=64'], ablation=True)
