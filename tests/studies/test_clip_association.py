"""The clip study (studies/clip_association.py): its fit on clips of the synthetic world lowers
the clip loss and hands the hard tracker its weights."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from cftrack_jax.detections import gt
from cftrack_jax.tracking import camera as camera_tracking
from studies import association as association_study
from studies import clip_association


@pytest.fixture(scope='module')
def synth_train(synth_nusc):
  return association_study.prepare('synthetic mini_train', synth_nusc, 'mini_train')


def test_clip_fit_lowers_the_loss_and_drives_the_hard_tracker(synth_train):
  noise = dict(center_px=8.0, depth_m=1.5, velocity_mps=0.5, drop=0.1, fp=1.0)
  cfg = camera_tracking.TrackConfig.from_config({}, num_slots=32)
  data = clip_association.labelled(synth_train, noise, (100,), 'camera', 3)
  fit = clip_association.fit(data, cfg, 'camera', clip_frames=4, steps=40, lr=0.1)
  assert fit['loss_last'] < 0.8 * fit['loss_first']
  assert all(np.isfinite(fit[k]) and fit[k] > 0 for k in ('alpha', 'beta', 'delta', 'max_cost'))
  # Noise 8 px per centre: the fit must leave alpha's start (1e-2) for a smaller weight.
  assert fit['alpha'] < 8e-3
  hard = cfg.replace(**{k: jnp.float32(fit[k]) for k in ('alpha', 'beta', 'delta', 'max_cost')})
  m = association_study.scores(synth_train, hard, gt.Noise.create(seed=0, **noise))
  assert m['amota'] > 0.2
