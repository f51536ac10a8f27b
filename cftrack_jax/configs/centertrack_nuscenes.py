"""CenterTrack's nuScenes tracking recipe (CenterTrack experiments/nuScenes_3Dtracking.sh).

The same CFTrack network, trained with CenterTrack's fine-tuning hyper-parameters: batch 64,
lr 2.5e-4, 70 epochs with a drop at 60, random crop (scale 0.6-1.3) and flip, the pre-frame
disturbance, starting from a detection checkpoint (--config.init_from=W).
"""

from cftrack_jax.configs import paper_nuscenes


def get_config():
  c = paper_nuscenes.get_config()
  c.batch_size = 64                  # 4 GPUs x 16
  c.learning_rate = 2.5e-4
  c.train.epochs = 70
  c.train.lr_steps = (60,)
  a = c.data.aug                     # no --not_rand_crop: CenterNet's random crop
  a.not_rand_crop, a.flip = False, 0.5
  a.pre_shift, a.pre_scale = 0.01, 0.05
  a.hm_disturb, a.lost_disturb, a.fp_disturb = 0.05, 0.4, 0.1
  c.track.track_thresh = 0.1         # CenterTrack's nuScenes test setting (new_thresh 0.3)
  c.track.mode = 'camera'            # CenterTrack tracks each camera alone
  c.track.num_slots = 128            # per camera
  c.track.max_age = 2                # camera mode's coasting (cftrack study association)
  return c
