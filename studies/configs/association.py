"""The association studies' settings (studies/association.py, learn_association.py).

`cftrack study association` (docs/association_study.md) chooses the default cost weights on
synthetic mini_train: `noise`, `seeds`, `search_seeds`, `grid`, `center_px`, `amota_tie`, on
the tracker `track`. `cftrack study gt-ablation` runs the five association variants
(cftrack_jax/evaluation/ablation.py VARIANTS) on perturbed ground truth: `track` with
`gt_ablation.track`, noise `gt_ablation.noise`. `cftrack study learn-association` fits the
weights through the soft association: `learn_association`. `cftrack study clip-association`
fits them through the soft tracker: `clip_association`. Each of these commands reads this file
(or its --config) and takes `--config.key=value` overrides of it (e.g. `--config.seeds=0,1`,
`--config.noise.center_px=4`); its flags name only the dataroots and the files it writes.

Weights: alpha px^-2 (full-resolution 1600x900 pixels), beta m^-2, delta (m/s)^-2.
"""

import ml_collections

from cftrack_jax.tracking import defaults as tracker_defaults


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  # A trained CenterTrack-style detector's errors on nuScenes, roughly: centre ~8 px at
  # 1600x900, depth ~1.5 m, velocity ~0.5 m/s, ~10% missed, ~1 false box per frame
  # (gt_detections.Noise; the seed is each run's).
  c.noise = ml_collections.ConfigDict(
      dict(center_px=8.0, depth_m=1.5, velocity_mps=0.5, drop=0.1, fp=1.0))
  c.seeds = (0, 1)               # noise seeds of the held-out tables
  c.search_seeds = (0,)          # noise seeds of the search (one mini_train evaluation: ~25 CPU-s)
  c.grid = g = ml_collections.ConfigDict()
  g.mode = 'coordinate'          # 'coordinate': beta, then delta at the best beta; 'full': product
  g.betas = (0.0, 1.0, 4.0, 16.0, 64.0, 256.0)
  g.deltas = (0.0, 1.0, 4.0, 16.0, 64.0)
  g.ages = (0, 1, 2)             # max_age x propagates at the chosen weights
  g.propagates = (False, True)
  g.base_age = 1                 # max_age and propagate of the beta x delta search
  g.base_propagate = True
  c.center_px = (4.0, 8.0, 16.0, 32.0)   # the centre-noise sweep (the other noise fixed)
  c.amota_tie = 1e-3             # AMOTA differences below this (mean over seeds) count as ties

  # The tracker the study holds fixed; each run sets beta, delta, max_age, propagate (and the
  # variants the matcher) on top. Keys it leaves are cftrack_jax/configs/paper_nuscenes.py's.
  c.track = t = tracker_defaults.track_config()
  t.update(alpha=1.0, beta=0.0, delta=0.0, num_slots=96, gate='area', new_thresh=0.3,
           track_thresh=0.1, max_age=0, propagate=False)

  # `cftrack study gt-ablation`: the five variants at fixed weights, ground truth with less
  # centre and depth noise than the study's.
  c.gt_ablation = a = ml_collections.ConfigDict()
  a.noise = ml_collections.ConfigDict(
      dict(center_px=4.0, depth_m=1.0, velocity_mps=0.5, drop=0.1, fp=1.0))
  a.track = ml_collections.ConfigDict(dict(beta=25.0, delta=25.0, max_age=2, propagate=True))
  a.split = 'mini_val'

  # `cftrack study learn-association`: per-axis noise stds of the frame pairs (learn_association
  # .PairNoise: centres px, displacement px, depth m, velocity m/s), pairs, data seed.
  c.learn_association = la = ml_collections.ConfigDict()
  la.noise = ml_collections.ConfigDict(dict(center_px=4.0, disp_px=2.0, depth_m=1.5, vel_mps=0.5))
  la.pairs = 256
  la.seed = 0

  # `cftrack study clip-association` (studies/clip_association.py): the association
  # parameters fitted through the soft tracker on clips of synthetic mini_train against frame
  # pairs, scored in camera and scene mode with the paper config's tracker (`track`).
  c.clip_association = ca = ml_collections.ConfigDict()
  ca.modes = ('camera', 'scene')   # the tracker modes fitted and scored
  ca.clip_frames = 8             # frames per clip of the clip-trained fit (pairs: 2)
  ca.steps = 200                 # Adam steps of each fit (full batch)
  ca.lr = 0.05
  ca.train_seeds = (100,)        # noise seeds of the fitted data (the evaluation's: `seeds`)
  ca.seeds = (0, 1, 2)
  ca.straight_through = False    # soft_tracking.SoftWeights.straight_through of the fits
  ca.state_weight = 1.0          # scene mode: the state terms' weight (1/m) in the clip loss
  ca.longer_max_age = 6          # scene mode: two rows also run at this max_age (not fitted)
  ca.merge = tracker_defaults.track_config().merge   # scene mode's duplicate rule
  ca.max_detections = 128        # scene mode: merged detections per sample in the soft plan
  ca.num_slots = ml_collections.ConfigDict(dict(camera=64, scene=128))
  ca.track = tracker_defaults.track_config()
  return c
