"""CenterFusion's detection recipe (CenterFusion experiments/train.sh), as a named variant.

The detector without the tracking inputs: the first stage of the two-stage schedule
(detection, then tracking fine-tuning with
cftrack_jax/configs/paper_nuscenes.py --config.init_from=W).

  cftrack train --config cftrack_jax/configs/centerfusion_nuscenes.py --workdir runs/det \
      --config.dataroot=/data/nuscenes
"""

from cftrack_jax.configs import paper_nuscenes


def get_config():
  c = paper_nuscenes.get_config()
  c.batch_size = 32                  # 2 GPUs x 16
  c.learning_rate = 2.5e-4
  c.train.epochs = 60
  c.train.lr_steps = (50,)
  c.model.pre_img = False            # CenterFusion never feeds the previous frame
  c.model.pre_hm = False
  c.loss.tracking = 0.0              # no displacement head loss
  a = c.data.aug                     # --not_rand_crop --flip 0.5 --shift 0.1 (scale 0)
  a.not_rand_crop, a.flip, a.shift, a.scale = True, 0.5, 0.1, 0.0
  a.hm_disturb = a.lost_disturb = a.fp_disturb = 0.0
  return c
