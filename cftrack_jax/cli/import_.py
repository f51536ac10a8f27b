"""`cftrack import`: a CenterFusion / CenterTrack PyTorch checkpoint as a run folder
(cftrack_jax/interop/import_weights.py). The module is import_ (import is a keyword)."""

from __future__ import annotations

import argparse

from cftrack_jax.cli import common

WORK = 'cftrack_jax.interop.import_weights'   # its run(args) does the work
HELP = 'import a CenterFusion / CenterTrack PyTorch checkpoint as a run folder'
OVERRIDES = True


def add_flags(p: argparse.ArgumentParser) -> None:
  p.add_argument('--checkpoint', required=True,
                 help='a torch.save file: centerfusion_e60.pth, centernet_baseline_e170.pth, '
                 'nuScenes_3Ddetection_e140.pth, nuScenes_3Dtracking.pth or a training '
                 "script's model_*.pth")
  p.add_argument('--config', required=True,
                 help='configs/X.py describing the network to load it into')
  p.add_argument('--out', required=True,
                 help='the run folder to write (new or empty): for track --checkpoint and '
                 'train --config.init_from')
  p.add_argument('--allow-partial', action='store_true',
                 help="also import a file that fills less than 50%% of the network's parameter "
                 'and BatchNorm elements (import_weights.MIN_SHARE; e.g. one that matches none '
                 "of its keys), the rest at the config's fresh init; refused without it")
  p.epilog = common.overrides_epilog('--config.model.pre_hm=false')

