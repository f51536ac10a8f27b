"""`cftrack study heldout`'s settings (studies/heldout.py): trained detectors on held-out worlds."""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  # One synthetic world per seed (the demo's world is seed 0: these are held out from it), each
  # with every scene in the custom split 'heldout'; the spread is over these worlds.
  c.seeds = (1, 2, 3)
  c.scenes = 12                     # per world (the demo world's mini_val: 2 scenes)
  c.samples_per_scene = 20          # key frames per scene, as the demo's world
  c.preset = 'demo'                 # the world the demo's reference was trained on
  c.cameras = ('CAM_FRONT',)        # the channels written and tracked
  c.mode = ''                       # cfg.track.mode for tracking ('': the checkpoint's own)
  # key=value overrides of each checkpoint's config for tracking (e.g. scene mode's pool:
  # track.num_slots=256,track.max_age=6; the demo's config sizes its pool for one camera).
  c.overrides = ()
  # Checkpoints (their --checkpoint NAME) whose recorded detections are also replayed with
  # each association variant (`cftrack eval --ablation association`); () = none, ('all',) every.
  c.ablation = ('all',)
  # The checkpoint the paired differences are to ('': the first --checkpoint).
  c.baseline = ''
  return c
