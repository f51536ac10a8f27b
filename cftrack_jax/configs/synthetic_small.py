"""The CPU-sized copy of the paper's setup on the synthetic world (`cftrack synth`).

Same graph and code path as cftrack_jax/configs/paper_nuscenes.py, with smaller widths and
resolution.
"""

from cftrack_jax.configs import paper_nuscenes


def get_config():
  c = paper_nuscenes.get_config()
  c.dataroot = 'runs/synth'
  c.version = 'v1.0-mini'
  c.total_steps = 600
  c.batch_size = 8
  c.learning_rate = 2e-3           # measured: depth losses fall ~1.5x faster than at 5e-4
  c.seed = 0

  d = c.data
  d.cameras = ('CAM_FRONT',)
  d.train_split = 'mini_train'
  d.val_split = 'mini_val'
  d.input_w, d.input_h = 224, 128
  d.max_objs = 32
  d.max_pc = 256
  d.num_workers = 0
  d.convert_workers = 1

  m = c.model
  m.levels = (1, 1, 1, 1, 1, 1)
  m.channels = (8, 16, 16, 32, 64, 128)
  m.node = 'conv'
  m.head_conv = 32
  m.sec_head_conv = 32
  # Start the depth heads at 20 m (the synthetic objects' median depth is 26 m), not at 1 m:
  # measured on one fixed batch, the zero bias's early depth gradients hold every head back
  # (300 Adam steps: hm 0.128 -> 0.020, dep 2.0 m -> 0.67 m with the prior).
  m.dep_prior = 20.0

  c.decode.K = 32
  # One output pixel is ~28 full-res pixels here: decode the amodal centre from the integer peak,
  # as its target was built, not from the sub-pixel centre (the reference's bias of ~1/2 pixel).
  c.decode.amodal_origin = 'peak'
  c.track.num_slots = 48
  c.track.max_age = 2              # camera mode's coasting (cftrack study association)
  c.track.mode = 'camera'          # one camera (CAM_FRONT): CenterTrack's per-camera tracker
  # The learning rate drops 10x after 2/3 of the run (40 of the 60 epochs total_steps stands for):
  # a short run must reach its low-rate phase (measured after 898 steps: 200 more at 2e-4 take
  # the validation loss from 16.3 to 14.9 and mini_val mAP from 0.023 to 0.033).
  c.train.lr_steps = (40,)
  c.train.log_every = 10
  c.train.checkpoint_every = 100
  c.train.eval_every = 100
  return c
