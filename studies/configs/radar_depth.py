"""`cftrack study radar-depth`'s settings (cftrack_jax/evaluation/radar_depth.py).

The network, its data and its config are the --checkpoint run's (its config.json; --dataroot and
--version replace its dataset); the study reads both depth heads on every frame of `split`.
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.split = 'mini_val'   # the devkit split whose frames are read
  return c
