"""Every config file loads, and its fields are the ones the code reads."""

import pathlib

import pytest

from cftrack_jax.core import config_util

ROOT = pathlib.Path(__file__).resolve().parents[2]
CONFIGS = sorted(p for p in ROOT.glob('cftrack_jax/configs/*.py') if p.stem != '__init__')


@pytest.mark.parametrize('path', CONFIGS, ids=lambda p: p.stem)
def test_config_loads_with_the_paper_fields(path):
  cfg = config_util.load_config(str(path))
  paper = config_util.load_config(str(path.parent / 'paper_nuscenes.py'))
  assert set(cfg.keys()) == set(paper.keys())
  for section in ('data', 'model', 'fusion', 'loss', 'decode', 'track', 'train'):
    assert set(cfg[section].keys()) == set(paper[section].keys()), section
  assert cfg.data.input_h % cfg.data.down_ratio == 0
  assert cfg.data.input_w % cfg.data.down_ratio == 0


def test_recipes_follow_the_digest():
  cf = config_util.load_config(str(ROOT / 'cftrack_jax/configs/centerfusion_nuscenes.py'))
  ct = config_util.load_config(str(ROOT / 'cftrack_jax/configs/centertrack_nuscenes.py'))
  paper = config_util.load_config(str(ROOT / 'cftrack_jax/configs/paper_nuscenes.py'))
  assert (cf.batch_size, cf.learning_rate, tuple(cf.train.lr_steps)) == (32, 2.5e-4, (50,))
  assert not cf.model.pre_img and not cf.model.pre_hm and cf.loss.tracking == 0
  assert (ct.batch_size, ct.learning_rate, ct.train.epochs) == (64, 2.5e-4, 70)
  assert (ct.data.aug.hm_disturb, ct.data.aug.lost_disturb, ct.data.aug.fp_disturb) == (
      0.05, 0.4, 0.1)
  assert (paper.batch_size, paper.learning_rate, paper.train.epochs) == (24, 1.2e-4, 60)
