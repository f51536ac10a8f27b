"""The tracker's defaults: cfg.track of the paper config (cftrack_jax/configs/paper_nuscenes.py
reads it from here), and the value of every key a partial cfg.track leaves out."""

import ml_collections


def track_config() -> ml_collections.ConfigDict:
  """cfg.track, the tracker's settings (camera.py, scene.py): also the defaults that
  camera.TrackConfig.from_config gives any key a partial cfg.track leaves out."""
  t = ml_collections.ConfigDict()
  # M track slots: scene mode's one pool for all six cameras (camera mode: per camera). Chosen
  # by `cftrack study capacity` (docs/capacity_study.md) to hold every object of the densest
  # scene measured with room for the noise's false tracks; every overflow is counted.
  t.num_slots = 512
  # Weights/coasting chosen on synthetic mini_train: cftrack study association
  t.alpha = 1.0                      # px^-2
  t.beta = 0.0                       # m^-2
  t.delta = 16.0                     # (m/s)^-2
  t.max_cost = float('inf')          # a pair costlier than this never matches (inf: none)
  t.gate = 'area'                    # 'area' (CenterTrack) or 'radius'
  t.radius = 0.0                     # px, with gate 'radius'
  t.new_thresh = 0.3
  t.track_thresh = 0.1
  t.pre_thresh = 0.1
  t.max_age = 6                      # frames an unmatched track coasts (0: it dies at once);
                                     # scene mode's, from the capacity study
  t.propagate = False                # True: move unmatched tracks with their velocity
  t.matcher = 'greedy'               # 'greedy' or 'hungarian'
  t.report_lost = False              # True: also report the coasting tracks
  # Scene mode: a matched track keeps this share of its prediction, an exponential filter of
  # its world location / velocity (0: the detection's, CenterTrack's; cftrack study
  # clip-association fits them through the tracker)
  t.smooth_location = 0.0
  t.smooth_velocity = 0.0
  t.learned_weights = True           # a run trained with loss.association: use its alpha..delta
  # 'scene': one world-frame tracker per scene over all its cameras (scene_tracking.py);
  # 'camera': one tracker per (scene, camera) in its image (CenterTrack, CenterFusion).
  t.mode = 'scene'
  t.merge = 'ray'                    # scene mode's cross-camera duplicate rule (world.py)
  return t
