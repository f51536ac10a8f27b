"""The CPU-sized copy of the paper's setup on the synthetic world (`cftrack synth`).

Same graph and code path as configs/paper_nuscenes.py, with smaller widths and resolution.
"""

from configs import paper_nuscenes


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

  m = c.model
  m.levels = (1, 1, 1, 1, 1, 1)
  m.channels = (8, 16, 16, 32, 64, 128)
  m.node = 'conv'
  m.head_conv = 32
  m.sec_head_conv = 32

  c.decode.K = 32
  c.track.num_slots = 48
  # A detector trained for minutes on a CPU is under-confident: its peaks stay below the paper's
  # new_thresh 0.3 for a long time, so the demo opens tracks from 0.2.
  c.track.new_thresh = 0.2
  c.train.log_every = 10
  c.train.checkpoint_every = 100
  c.train.eval_every = 100
  return c
