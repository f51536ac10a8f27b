"""`cftrack study capacity`'s settings (studies/capacity.py, docs/capacity_study.md).

The scene-mode tracker of cftrack_jax/configs/paper_nuscenes.py (tracking/defaults.py) on the
ground truth of each --root's mini_val, every row at one num_slots x max_age of `slots` x
`ages`, noise-free and perturbed by `noise` (the association study's: studies/configs/
association.py) with each of the noise seeds `seeds`.
"""

import ml_collections

from studies.configs import association


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.slots = (128, 256, 512)         # num_slots values
  c.ages = (2, 4, 6, 10, 20, 50)    # max_age values
  c.noise = association.get_config().noise   # the noisy rows' gt noise (gt_detections.Noise)
  c.seeds = (0,)                    # noise seeds of the noisy rows
  return c
