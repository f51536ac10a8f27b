"""Ground truth as detections (cftrack_jax/detections/gt.py): the noise's semantics and its
false-box slots, on the moving objects of tests/helpers/camera_cases.py. (gt_scene, the tracker's
input, is exercised by every camera-mode case.)"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from cftrack_jax.detections import gt
from tests.helpers.camera_cases import scene_of

_detect = jax.jit(gt.detect)


def test_gt_detections_noise_semantics():
  scene = scene_of(11)
  frame, extra = jax.tree.map(lambda x: x[3], (scene.frames, scene.extra))
  b, prev = extra.boxes, extra.pre_boxes
  clean = _detect(gt.Noise.create(num_fp_slots=4), frame, None, None, extra)
  valid = np.asarray(clean.valid)
  assert valid.sum() == b.mask.sum()
  tid = b.track_id
  for k in np.nonzero(valid)[0]:
    i = int(np.nonzero(np.isclose(b.center, clean.center[k]).all(1) & b.mask)[0][0])
    np.testing.assert_allclose(clean.location[k], b.location[i], rtol=1e-6)
    j = np.nonzero((prev.track_id == tid[i]) & prev.mask)[0]
    want = prev.center[j[0]] - b.center[i] if len(j) else np.full(2, gt.NEW_SHIFT)
    np.testing.assert_allclose(clean.tracking[k], want, rtol=1e-5, atol=1e-3)
  assert np.all(np.diff(np.asarray(clean.score)[valid]) <= 0)         # descending scores
  gone = _detect(gt.Noise.create(drop=1.0, fp=4.0, num_fp_slots=4), frame, None,
                 None, extra)
  assert int(np.asarray(gone.valid).sum()) == 4                       # only the false boxes
  assert np.all(np.asarray(gone.score)[np.asarray(gone.valid)] < 0.9)


def test_noise_false_boxes_get_the_slots_they_need():
  assert gt.Noise.parse('fp=1').num_fp_slots == gt.MIN_FP_SLOTS
  scene = scene_of(11)
  frame, extra = jax.tree.map(lambda x: x[3], (scene.frames, scene.extra))
  many = _detect(gt.Noise.parse('fp=40,drop=1'), frame, None, None, extra)
  assert 20 < int(np.asarray(many.valid).sum()) < 60          # ~Binomial(80, 1/2), not 8
  with pytest.raises(ValueError, match='do not fit 8'):
    gt.Noise.create(fp=9.0, num_fp_slots=8)
  # (nan values and fp=500's 1000 slots: tests/cli/test_bad_input.py)
  for bad in ('depth_m=inf', 'seed=1.5'):
    with pytest.raises(ValueError, match=bad.split('=')[0]):
      gt.Noise.parse(bad)
