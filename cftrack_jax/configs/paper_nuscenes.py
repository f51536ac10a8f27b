"""The paper's setup: CFTrack on nuScenes at 800x448 with DLA-34 (DCN neck).

  cftrack train --config paper_nuscenes --workdir runs/paper \
      --config.dataroot=/data/nuscenes --config.version=v1.0-trainval
"""

import ml_collections

from cftrack_jax.tracking import defaults as tracker_defaults

CAMERAS = ('CAM_FRONT', 'CAM_FRONT_RIGHT', 'CAM_BACK_RIGHT', 'CAM_BACK', 'CAM_BACK_LEFT',
           'CAM_FRONT_LEFT')


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  # Top-level keys that scripts and the README rely on.
  c.dataroot = '/data/nuscenes'
  c.version = 'v1.0-trainval'
  c.cache_dir = ''                 # '' = <workdir>/cache
  c.total_steps = 0                # 0 = derived from train.epochs
  c.batch_size = 24
  c.learning_rate = 1.2e-4
  c.init_from = ''                 # a detection-trained checkpoint to start the tracker from
  c.seed = 317

  c.data = d = ml_collections.ConfigDict()
  d.cameras = CAMERAS
  d.train_split = 'train'
  d.val_split = 'val'
  d.image_w, d.image_h = 1600, 900   # full-res camera size
  d.input_w, d.input_h = 800, 448
  d.down_ratio = 4
  d.num_classes = 10
  d.max_objs = 128
  d.radar_sweeps = 3
  d.max_pc_dist = 60.0
  d.max_pc = 1000
  d.pc_z_offset = 0.0
  d.pillar_dims = (1.5, 0.2, 0.2)    # h, w, l (m); CenterFusion hard-codes this
  d.max_frame_dist = 3               # previous frame drawn from |df| < 3
  d.num_workers = 4
  d.convert_workers = 0              # processes converting on demand (0: one per CPU core)
  # Augmentation (CenterFusion's radar recipe; CenterTrack's pre-frame disturbance).
  d.aug = a = ml_collections.ConfigDict()
  a.flip = 0.5
  a.not_rand_crop = True
  a.shift = 0.1
  a.scale = 0.0
  a.color = True
  a.same_aug_pre = False
  a.pre_shift = 0.01
  a.pre_scale = 0.05
  a.hm_disturb = 0.05
  a.lost_disturb = 0.4
  a.fp_disturb = 0.1

  c.model = m = ml_collections.ConfigDict()
  m.levels = (1, 1, 1, 2, 2, 1)
  m.channels = (16, 32, 64, 128, 256, 512)
  m.node = 'dcn'                     # 'dcn' (DCNv2) or 'conv'
  m.head_conv = 256
  m.sec_head_conv = 256
  m.num_sec_head_convs = 3
  m.pre_img = True
  m.pre_hm = True
  m.dtype = 'float32'                # 'bfloat16' compute on accelerators
  m.dep_prior = 0.0                  # depth (m) the depth heads start at; 0 = zero bias (1 m)

  c.fusion = f = ml_collections.ConfigDict()
  f.radar = True                     # False: pc_hm = 0, the secondary heads see no radar
  f.parity = False                   # True: reproduce CenterFusion's quirks exactly
  f.hm_to_box_ratio = 0.3
  f.frustum_expansion = 0.0
  f.normalize_depth = True

  c.loss = w = ml_collections.ConfigDict()
  w.hm = 1.0
  w.reg = 1.0
  w.wh = 0.1
  w.tracking = 1.0
  w.dep = 1.0
  w.dep_sec = 1.0
  w.dim = 1.0
  w.rot = 1.0
  w.rot_sec = 1.0
  w.amodel_offset = 1.0
  w.velocity = 1.0
  w.nuscenes_att = 1.0
  w.rot_ce_masked = False            # True = CenterFusion HEAD (PR #64); False = published
  w.association = 0.0                # > 0: learn alpha, beta, delta (association_loss.py)
  w.clip_frames = 0                  # >= 2: train on clips of consecutive frames; the
  #                                    association term is then the clip loss through the soft
  #                                    tracker (association_loss.clip_loss)
  w.remat = False                    # clips: the network one frame at a time under
  #                                    jax.checkpoint (cftrack_task.forward): backward memory
  #                                    of one frame's activations, BatchNorm over each frame's B

  c.decode = dc = ml_collections.ConfigDict()
  dc.K = 100
  dc.velocity_mode = 'paper'         # 'paper' keeps the predicted direction; 'parity' = CF
  dc.amodal_origin = 'bbox'          # 'bbox' = CF (biased by reg); 'peak' = as trained (decode.py)

  c.track = tracker_defaults.track_config()

  c.train = tr = ml_collections.ConfigDict()
  tr.epochs = 60
  tr.optimizer = 'adam'
  tr.lr_steps = (50,)
  tr.log_every = 50
  tr.checkpoint_every = 1000
  tr.keep = 3
  tr.nan_policy = 'stop'             # 'stop' or 'skip'
  tr.eval_every = 5000               # steps between validations (0 = at the end only)
  tr.best_metric = 'loss'            # validation scalar (lower is better) for W/best
  tr.async_checkpoint = True
  tr.max_minutes = 0.0               # wall-time budget (0 = none); the demo bounds its training
  return c
