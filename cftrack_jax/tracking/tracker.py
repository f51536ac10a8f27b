"""The tracker's one entry point: a batch of scenes tracked in camera or in scene mode.

    track_scenes(detect_fn, params, scenes, cfg, mode, merge_rule=MERGE, return_detections=False)

The same signature and the same input and detection layout for both modes: `scenes` is a
camera.Scene with leaves [S,C,T,...] (S scenes, C cameras, T padded frames), and the recorded
detections (return_detections) are Detections [S,C,T,K] in both modes. What each mode reports
is its own: camera mode (camera.py, one tracker per (scene, camera), CenterTrack's) reports
camera.FrameOutput [S,C,T,M] per camera; scene mode (scene.py, one world-frame tracker per scene
over all its cameras) reports scene.WorldOutput [S,T,M] per sample.

`merge_rule` (scene mode's cross-camera duplicate rule, world.merge_duplicates) and the mode a
config names (cfg.track.mode, cfg.track.merge) are read by `mode_of` and `merge_of`; their
defaults come from defaults.track_config().
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cftrack_jax.core import errors
from cftrack_jax.tracking import camera
from cftrack_jax.tracking import defaults
from cftrack_jax.tracking import scene

MODES = ('camera', 'scene')
MERGE = str(defaults.track_config().merge)   # scene mode's default duplicate rule


class TrackError(errors.CftrackError, ValueError):
  """Bad arguments or inputs for tracking (`cftrack track`; the message says which)."""


def mode_of(t) -> str:
  """cfg.track.mode of cfg.track `t`: 'camera' (one tracker per (scene, camera), CenterTrack's)
  or 'scene' (one world-frame tracker per scene over all its cameras, scene.py); a run of
  before scene mode has no track.mode and tracked in camera mode. TrackError for an unknown mode
  or for smoothing in camera mode."""
  mode = str(t.get('mode', 'camera'))
  if mode not in MODES:
    raise TrackError(f'cfg.track.mode must be one of {MODES}, got {mode!r}')
  for name in ('smooth_location', 'smooth_velocity'):
    if mode == 'camera' and float(t.get(name, 0.0)) != 0.0:
      raise TrackError(f'cfg.track.{name} = {t[name]} needs cfg.track.mode scene: '
                       'camera mode keeps no ego motion to predict a track with')
  return mode


def merge_of(t) -> str:
  """cfg.track.merge of cfg.track `t` (a run of before scene mode has none: MERGE)."""
  return str(t.get('merge', MERGE))


def track_scenes(detect_fn: camera.DetectFn, params, scenes: camera.Scene,
                 cfg: camera.TrackConfig, mode: str, merge_rule: str = MERGE,
                 return_detections: bool = False):
  """Tracks S scenes of C cameras in `mode` ('camera' or 'scene').

  Args:
    detect_fn: params, frame, pre_hm, pre_image, extra -> Detections [K] (camera.py).
    scenes: camera.Scene with leaves [S,C,T,...].
    cfg: camera.TrackConfig.
    mode: 'camera' (camera.track_scenes) or 'scene' (scene.track_scenes).
    merge_rule: scene mode's duplicate rule (ignored in camera mode).
  Returns:
    (final states, outputs), or (final states, (outputs, Detections [S,C,T,K])) with
    return_detections. Camera mode: types.TrackState [S,C], camera.FrameOutput [S,C,T,M];
    scene mode: scene.WorldTracks [S], scene.WorldOutput [S,T,M].
  """
  if mode not in MODES:
    raise TrackError(f'tracker mode must be one of {MODES}, got {mode!r}')
  if mode == 'camera':
    return camera.track_scenes(detect_fn, params, scenes, cfg, return_detections)
  final, out = scene.track_scenes(detect_fn, params, scenes, cfg, merge_rule, return_detections)
  if return_detections:   # Detections [S,T,C,K] -> [S,C,T,K], camera mode's layout
    out, dets = out
    out = (out, jax.tree.map(lambda x: jnp.swapaxes(x, 1, 2), dets))
  return final, out


# detect_fn, mode, merge_rule and return_detections are static, given by place or by name.
track_scenes_jit = jax.jit(track_scenes, static_argnums=(0, 4, 5, 6),
                           static_argnames=('mode', 'merge_rule', 'return_detections'))
