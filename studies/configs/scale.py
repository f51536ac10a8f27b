"""`cftrack study scale`'s settings (studies/scale.py): a val-sized run at several sizes."""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.sizes = (15, 50, 150)           # scenes per world (nuScenes val: 150 scenes)
  c.samples_per_scene = 40          # key frames per scene (nuScenes: about 40)
  c.cameras = ('CAM_FRONT',)        # the channels written, converted and tracked
  c.workers = 2                     # cftrack convert --workers
  c.config = 'paper_nuscenes'       # the reader settings and the scene-mode tracker
  # The devkit's evaluation is the slow stage (about 15 s per scene on 2 cores): the sizes at
  # which `cftrack eval` runs, and those at which `--processes 1` (the devkit's own sequential
  # evaluation) is timed beside it; () = every size.
  c.eval_sizes = ()
  c.sequential_eval_sizes = ()
  return c
