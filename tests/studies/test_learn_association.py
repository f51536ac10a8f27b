"""Learning the association weights through the soft association recovers the Gaussian
negative log-likelihood's weights (studies/learn_association.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from studies import learn_association as la


@pytest.mark.parametrize('noise', [la.PairNoise.default(), dataclasses.replace(
    la.PairNoise.default(), center_px=2.0, depth_m=0.5, vel_mps=1.0)])
def test_learned_weights_match_the_likelihood(noise):
  got = la.learn_weights(noise, pairs=256, seed=1)
  want = la.analytic_weights(noise)
  assert got['loss_last'] < 0.5 * got['loss_first']
  for name in ('alpha', 'beta', 'delta'):
    assert got[name] == pytest.approx(want[name], rel=0.2), (name, got, want)


def test_pairs_have_their_true_matches():
  # Detection i of a continuing object and its target track are the same object: with no
  # noise the pixel term is exactly zero there (and the new objects point at the dustbin).
  dets, tracks, target = la.make_pairs(0, 4, la.PairNoise(0.0, 0.0, 0.0, 0.0))
  m = tracks.id.shape[1]
  for n in range(4):
    for i in np.nonzero(dets.valid[n])[0]:
      j = target[n, i]
      if j < m:
        prev = dets.center[n, i] + dets.tracking[n, i]
        np.testing.assert_allclose(prev, tracks.center[n, j], atol=1e-3)
        assert dets.depth[n, i] == pytest.approx(tracks.depth[n, j], abs=1e-4)
  assert (target[dets.valid] == m).sum() == 4 * round(0.2 * 16)


def test_analytic_weights_by_hand():
  # Pixel residual: two 4 px centres and a 2 px displacement, 36 px^2; depth and velocity
  # residuals: both sides, 2 * 1.5^2 m^2 and 2 * 0.5^2 (m/s)^2; weights 1 / (2 variance).
  w = la.analytic_weights(la.PairNoise(center_px=4.0, disp_px=2.0, depth_m=1.5, vel_mps=0.5))
  assert w == {'alpha': 1 / 72, 'beta': 1 / 9, 'delta': 1.0}
