"""Objects moving in 3D before a static camera, as ground-truth scenes of the camera-mode tracker
(tests/tracking/test_camera.py's cases, also tracked softly by tests/tracking/test_soft.py).

T frames of up to O objects, a pool of M track slots, the tracker's input maps HW; CFG the
tracker's settings for them.
"""

from __future__ import annotations

import types as pytypes

import numpy as np

from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.detections import gt
from cftrack_jax.tracking import camera as camera_tracking

T, O, M, HW = 8, 8, 12, (32, 64)
CALIB = np.array([[800.0, 0, 800, 0], [0, 800, 450, 0], [0, 0, 1, 0]], np.float32)
CFG = camera_tracking.TrackConfig.from_config({}, num_slots=M, max_age=1, new_thresh=0.3,
                                       track_thresh=0.1)


def synthetic_records(seed, n_frames=T, n_obj=O):
  """Objects moving in 3D in front of a static camera, as SampleRecord-like objects."""
  rng = np.random.default_rng(seed)
  loc0 = np.stack([rng.uniform(-15, 15, n_obj), rng.uniform(0, 2, n_obj),
                   rng.uniform(10, 40, n_obj)], 1)
  vel = np.stack([rng.normal(0, 2, n_obj), np.zeros(n_obj), rng.normal(0, 2, n_obj)], 1)
  dim = np.tile([1.5, 1.8, 4.5], (n_obj, 1))
  cls = rng.integers(0, 3, n_obj)
  born = rng.integers(0, n_frames // 2, n_obj)
  life = rng.integers(2, n_frames + 1, n_obj)
  records = []
  for f in range(n_frames):
    loc = loc0 + vel * 0.5 * f
    alive = (f >= born) & (f < born + life)
    center = geometry.project_to_image(loc[:, None], CALIB.astype(np.float64))[:, 0]
    half = 800.0 * np.array([2.2, 0.8]) / loc[:, 2:3]
    bbox = np.concatenate([center - half, center + half], 1)
    boxes = types.Boxes(
        bbox=bbox.astype(np.float32), center=center.astype(np.float32),
        location=loc.astype(np.float32), depth=loc[:, 2].astype(np.float32),
        dim=dim.astype(np.float32), rot_y=np.zeros(n_obj, np.float32),
        alpha=np.zeros(n_obj, np.float32), velocity=vel.astype(np.float32),
        velocity_mask=np.ones(n_obj, bool), cls=cls.astype(np.int32),
        attribute=np.full(n_obj, -1, np.int32), track_id=np.arange(n_obj, dtype=np.int32),
        mask=alive)
    records.append(pytypes.SimpleNamespace(
        boxes=boxes, calib=CALIB, cam_to_ego=np.eye(4), ego_to_global=np.eye(4),
        timestamp=int(f * 500_000), image_size=(1600, 900), sample_token=f'{seed}-{f}'))
  return records


def scene_of(seed, num_frames=T, n_frames=T, id_base=0):
  """gt.gt_scene of synthetic_records(seed): the last num_frames - n_frames frames padding."""
  return gt.gt_scene(synthetic_records(seed, n_frames), HW, num_frames=num_frames,
                                id_base=id_base, index_base=seed * 1000)
