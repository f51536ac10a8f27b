"""The association study (studies/association.py, `cftrack study ...`) on the small synth
world.

The ground truth it feeds (`cftrack track --detections gt`'s path) must be what the devkit
evaluates in the camera's view, by the devkit's own functions; a tiny study must run end to end
and give a finite AMOTA for every reported variant; its tables must be the association variants
of cftrack_jax/evaluation/ablation.py at the study config's weights; the selection rule, the run
cache and the command line are checked by hand. That its scores are the devkit's own is
tests/evaluation/test_evaluate.py's (`evaluate_tracking` with a precomputed, restricted ground
truth).
"""

from __future__ import annotations

import json
import math

from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.utils.geometry_utils import BoxVisibility
import pytest

from cftrack_jax import cli
from cftrack_jax.core import config_util
from cftrack_jax.evaluation import ablation
from studies import association as ab
from studies import configs as study_configs
from studies.configs import association as study_config


@pytest.fixture(scope='module')
def val(synth_nusc):
  """The world's one mini_val scene (6 samples): each devkit evaluation costs seconds."""
  return ab.prepare('synth val', synth_nusc, 'mini_val')


def test_study_feeds_what_the_devkit_evaluates_in_view(val, synth_nusc):
  """The fed (sample, instance) pairs are, by the devkit's own functions, every annotation of
  the 10 classes with a lidar or radar point that the camera sees (a corner in the image,
  BoxVisibility.ANY): no occlusion filter, no box cut."""
  want = set()
  for seq in val.sequences:
    for token in seq.sample_tokens:
      sample = synth_nusc.get('sample', token)
      _, boxes, _ = synth_nusc.get_sample_data(sample['data'][seq.camera],
                                               box_vis_level=BoxVisibility.ANY)
      for b in boxes:
        a = synth_nusc.get('sample_annotation', b.token)
        if (category_to_detection_name(a['category_name']) is not None
            and a['num_lidar_pts'] + a['num_radar_pts'] > 0):
          want.add((token, a['instance_token']))
  assert val.restrict == want and len(want) > 30
  assert val.gt.restricted and val.gt.split == 'mini_val'


def test_tiny_study_gives_finite_amota_per_variant(val, tmp_path):
  train = val   # the selection is no claim here: this only runs the driver end to end
  scfg = study_config.get_config()
  scfg.seeds = (0,)
  scfg.grid.update(betas=(0.0, 16.0), deltas=(0.0,), ages=(1,), propagates=(True,))
  scfg.center_px = (8.0,)
  cache = ab.RunCache.load(str(tmp_path / 'cache.json'))
  report = ab.study(train, [val], scfg, cache, log=lambda s: None)
  chosen = report['chosen']
  assert chosen['beta'] in (0.0, 16.0) and chosen['delta'] == 0.0 and chosen['max_age'] == 1
  rows = report['tables']['synth val']
  assert set(rows) == set(ab.variants_of(chosen, scfg.noise.to_dict()))
  for name, row in rows.items():
    assert math.isfinite(row['amota']) and 0.0 <= row['amota'] <= 1.0, name
    assert math.isfinite(row['ids']) and row['ids'] >= 0, name
  sweep = report['center_px_sweep']['synth val']['8.0']
  full = next(v for k, v in rows.items() if k.startswith('full, chosen ('))
  assert sweep['full'] == full   # the same run, from the cache
  text = ab.markdown(report)
  assert '| full, chosen, hungarian |' in text and '| 8 |' in text
  # The cache persisted every row: a rerun with the same file evaluates nothing.
  again = ab.RunCache.load(str(tmp_path / 'cache.json'))
  assert again.rows == cache.rows
  assert all(row in again.rows.values() for row in rows.values())
  json.dumps(report)


def test_variants_of_is_the_ablation_table_plus_coasting_rows():
  """The study's eight rows, as the study defined them before its variants came from
  ablation.variant_overrides (the literal table of the previous code)."""
  noise = study_config.get_config().noise.to_dict()
  m = ab.matched_weights(noise)
  for b, d, age, prop in ((0.0, 16.0, 2, False), (4.0, 0.0, 1, True), (4.0, 16.0, 0, False)):
    b1 = b if b > 0 else round(m['beta'], 1)
    d1 = d if d > 0 else round(m['delta'], 1)
    coast = max(age, 1)
    want = {
        'pixel (CenterTrack)': dict(beta=0.0, delta=0.0, max_age=age, propagate=prop),
        f'+ depth (beta {b1:g})': dict(beta=b1, delta=0.0, max_age=age, propagate=prop),
        f'+ velocity (delta {d1:g})': dict(beta=0.0, delta=d1, max_age=age, propagate=prop),
        f'full, chosen (beta {b:g}, delta {d:g})': dict(beta=b, delta=d, max_age=age,
                                                        propagate=prop),
        f'full, matched (beta {m["beta"]:.0f}, delta {m["delta"]:.0f})': dict(
            beta=m['beta'], delta=m['delta'], max_age=age, propagate=prop),
        'full, chosen, hungarian': dict(beta=b, delta=d, max_age=age, propagate=prop,
                                        matcher='hungarian'),
        f'full, chosen, max_age {coast}, frozen': dict(beta=b, delta=d, max_age=coast,
                                                       propagate=False),
        f'full, chosen, max_age {coast}, propagated': dict(beta=b, delta=d, max_age=coast,
                                                           propagate=True),
    }
    chosen = dict(alpha=1.0, beta=b, delta=d, max_age=age, propagate=prop)
    assert ab.variants_of(chosen, noise) == want


def test_gt_ablation_weights_come_from_the_study_config():
  """`cftrack study gt-ablation`'s five variants at the study config's weights: beta and delta
  25, max_age 2, propagated, greedy but for hungarian (the previous code's fixed table)."""
  scfg = study_config.get_config()
  base = dict(scfg.track.to_dict(), **scfg.gt_ablation.track.to_dict())
  want = {'pixel': (0.0, 0.0, 'greedy'), 'pixel_depth': (25.0, 0.0, 'greedy'),
          'pixel_velocity': (0.0, 25.0, 'greedy'), 'full': (25.0, 25.0, 'greedy'),
          'hungarian': (25.0, 25.0, 'hungarian')}
  for name in ablation.VARIANTS:
    cfg = ablation.variant_track_config(name, base)
    assert (float(cfg.beta), float(cfg.delta), cfg.matcher) == want[name], name
    assert (float(cfg.alpha), cfg.num_slots, cfg.max_age, cfg.propagate, cfg.gate,
            cfg.new_thresh, cfg.track_thresh) == (1.0, 96, 2, True, 'area', 0.3, 0.1)
  with pytest.raises(ValueError, match='unknown association variant'):
    ablation.variant_overrides('depth_only', base)


def test_matched_weights_by_hand():
  m = ab.matched_weights(dict(center_px=8.0, depth_m=1.5, velocity_mps=0.5))
  assert m['beta'] == 3.0 * 8.0 ** 2 / (2.0 * 1.5 ** 2)     # 42.67 m^-2, bit for bit
  assert m['delta'] == 3.0 * 8.0 ** 2 / (2.0 * 0.5 ** 2)    # 384 (m/s)^-2


def test_best_prefers_amota_then_fewer_ids_then_grid_order():
  tie = study_config.get_config().amota_tie
  rows = [dict(beta=0.0, amota=0.5000, ids=9.0), dict(beta=1.0, amota=0.5005, ids=4.0),
          dict(beta=4.0, amota=0.5008, ids=4.0), dict(beta=16.0, amota=0.4, ids=0.0)]
  assert ab._best(rows, ('beta',), tie) == {'beta': 1.0}   # within the tie of 0.5008: fewest IDS
  rows[2]['amota'] = 0.6
  assert ab._best(rows, ('beta',), tie) == {'beta': 4.0}


def test_empty_split_names_the_dataset(synth_nusc):
  with pytest.raises(ValueError, match='no scene of split'):
    ab.prepare('none', synth_nusc, 'test')   # no mini scene is in nuScenes test


def test_cli_study_config_and_overrides():
  """Every study reads its --config (a study config by default) with --config.key=value
  overrides; its flags name only the data and the files it writes."""
  parse = cli.parse_args
  args = parse(['study', 'association', '--synth', 'runs/x', '--real', '', '--out', 'o.json',
                '--config.seeds=0,1', '--config.search_seeds=2', '--config.grid.betas=0,4',
                '--config.grid.deltas=0', '--config.grid.ages=1', '--config.grid.mode=full',
                '--config.noise.center_px=4'])
  assert args.study == 'association' and args.study_module == 'studies.association'
  assert args.synth == 'runs/x' and args.real == '' and args.out == 'o.json'
  scfg = ab.study_config_of(args)
  assert scfg.grid.betas == (0.0, 4.0) and all(isinstance(b, float) for b in scfg.grid.betas)
  assert scfg.seeds == (0, 1) and scfg.search_seeds == (2,) and scfg.grid.mode == 'full'
  assert scfg.noise.center_px == 4.0 and scfg.noise.depth_m == 1.5   # the others kept
  line = ab.command_line(args, scfg)
  assert line.startswith("cftrack study association --synth runs/x --real '' --version "
                         'v1.0-mini --out o.json')
  assert '--config.grid.betas=0,4 ' in line and '--config.noise.center_px=4 ' in line
  # The defaults are the study config's, from any folder.
  default = ab.study_config_of(parse(['study', 'association']))
  assert default.to_dict() == study_config.get_config().to_dict()
  learn = parse(['study', 'learn-association', '--config.learn_association.noise.center_px=2'])
  la = study_configs.load(learn).learn_association
  assert (la.noise.center_px, la.noise.disp_px, la.pairs) == (2.0, 2.0, 256)
  gt = parse(['study', 'gt-ablation', '--root', 'a', '--root', 'b'])
  assert gt.root == ['a', 'b'] and ab.study_config_of(gt).gt_ablation.split == 'mini_val'
  capacity = study_configs.load(parse(['study', 'capacity', '--root', 'a', '--config.slots=64']))
  assert capacity.slots == (64,) and capacity.ages == (2, 4, 6, 10, 20, 50)
  assert capacity.noise.to_dict() == study_config.get_config().noise.to_dict()
  clip = study_configs.load(parse(['study', 'clip-association',
                                   '--config.clip_association.modes=scene']))
  assert clip.clip_association.modes == ('scene',)
  depth = parse(['study', 'radar-depth', '--checkpoint', 'W'])
  assert study_configs.load(depth).split == 'mini_val'
  assert parse(['study', 'demo-curve', '--name', 'x']).config == 'synthetic_small'
  # Bad settings are ConfigErrors naming the key, before any data is read.
  with pytest.raises(config_util.ConfigError, match='grid.mode'):
    ab.study_config_of(parse(['study', 'association', '--config.grid.mode=random']))
  with pytest.raises(config_util.ConfigError, match="unknown key 'nope'"):
    ab.study_config_of(parse(['study', 'association', '--config.nope=1']))
  with pytest.raises(SystemExit):
    parse(['study', 'association', '--seeds', '0,1'])   # the old per-setting flags are gone
  with pytest.raises(SystemExit):
    parse(['study', 'demo-curve', '--name', 'x', '--override', 'data.input_w=320'])
  with pytest.raises(SystemExit):
    parse(['study', 'gt-ablation'])   # --root is required
  with pytest.raises(SystemExit):
    parse(['study'])
