"""Hand-built multi-camera scenes: blank frames of cameras on a level ego, and the detections they
would make of objects at given world-frame positions (tests/tracking/test_scene.py's hand-offs,
also tracked softly by tests/tracking/test_soft.py).
"""

from __future__ import annotations

import jax
import numpy as np

from benchmarks import track as bench_track
from cftrack_jax.core import types
from cftrack_jax.detections import gt as gt_detections
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import world

FULL_WH = (1600, 900)
INPUT_HW = (64, 112)
K = 8
CALIB = np.array([[1266.0, 0, 800, 0], [0, 1266.0, 450, 0], [0, 0, 1, 0]], np.float32)


def camera_frames(cam_to_ego, t: int, ego_x=None) -> types.Frame:
  """T blank frames of one camera, 2 Hz; the ego drives along x by ego_x[f] (default still)."""
  frames = []
  for f in range(t):
    ego = np.eye(4, dtype=np.float32)
    ego[0, 3] = 0.0 if ego_x is None else ego_x[f]
    frames.append(gt_detections.blank_frame(CALIB, cam_to_ego, ego, 0.5 * f, FULL_WH, INPUT_HW))
  return jax.tree.map(lambda *a: np.stack(a), *frames)


def camera_detections(frames: types.Frame, location_g, cls, score, velocity_g=None
                ) -> types.Detections:
  """Detections [T,K] of one camera of objects at global centres location_g [T,N,3]: centre,
  box and depth as world.project_boxes gives them, true displacement, velocity velocity_g
  [T,N,3] (default 0); objects not visible in the camera are not detected."""
  t, n = location_g.shape[:2]
  to_global = world.cam_to_global(frames.cam_to_ego, frames.ego_to_global)
  dim = np.tile(np.array([1.5, 1.8, 4.5], np.float32), (t, n, 1))
  yaw = np.zeros((t, n), np.float32)
  velocity_g = np.zeros_like(location_g) if velocity_g is None else velocity_g
  loc, rot_y, vel = world.world_to_camera(location_g, yaw, velocity_g, to_global[:, None])
  proj = world.project_boxes(loc, dim, rot_y, CALIB, FULL_WH)
  out = {name: np.zeros((t, K) + shape, dtype) for name, shape, dtype in (
      ('score', (), np.float32), ('cls', (), np.int32), ('center', (2,), np.float32),
      ('bbox', (4,), np.float32), ('tracking', (2,), np.float32), ('depth', (), np.float32),
      ('dim', (3,), np.float32), ('rot_y', (), np.float32), ('velocity', (3,), np.float32),
      ('attribute', (), np.int32), ('location', (3,), np.float32), ('valid', (), bool))}
  for f in range(t):
    slots = [i for i in np.argsort(-score) if proj.visible[f, i]]
    for k, i in enumerate(slots):
      prev = proj.center[max(f - 1, 0), i]
      for name, value in (('score', score[i]), ('cls', cls[i]), ('center', proj.center[f, i]),
                          ('bbox', proj.bbox[f, i]), ('tracking', prev - proj.center[f, i]),
                          ('depth', proj.depth[f, i]), ('dim', dim[f, i]),
                          ('rot_y', rot_y[f, i]), ('location', loc[f, i]), ('valid', True),
                          ('velocity', vel[f, i]),
                          ('attribute', -1)):
        out[name][f, k] = value
  return types.Detections(**out)


def two_cameras(location_g, t, ego_x=None, yaws=(0.0, -60.0), velocity_g=None):
  """Scene [C=2,T] of a front camera and one turned right, objects at location_g [T,N,3]."""
  cams = []
  for yaw in yaws:
    frames = camera_frames(bench_track.level_camera_to_ego(yaw), t, ego_x)
    n = location_g.shape[1]
    dets = camera_detections(frames, location_g, np.zeros(n, np.int32), np.linspace(0.9, 0.8, n),
                       velocity_g)
    cams.append(camera_tracking.Scene(frames=frames, extra=dets, id_base=np.int32(0)))
  return jax.tree.map(lambda *a: np.stack(a), *cams)
