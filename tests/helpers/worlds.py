"""The datasets the tests read (tests/conftest.py's session fixtures give them).

The real fixtures (scene-0916, CC BY-NC-SA 4.0, never copied into this repository) lie beside
the checkout by default: CAM_FRONT only ($CFTRACK_NUSCENES_REAL) and all six cameras
($CFTRACK_NUSCENES_REAL_6CAM). The synthetic worlds are written by cftrack_jax/data/synth/ with
these settings.
"""

from __future__ import annotations

import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[2]   # the checkout
REAL_DEFAULT = ROOT.parent / 'shared' / 'fixtures' / 'nuscenes_real'
REAL6_DEFAULT = ROOT.parent / 'shared' / 'fixtures' / 'nuscenes_real_6cam'

# The one synthetic world the tests share: small enough to write in seconds.
SYNTH_KW = dict(scenes=4, samples_per_scene=6, cameras=('CAM_FRONT',), seed=0)
CAMERAS6 = ('CAM_FRONT', 'CAM_FRONT_RIGHT', 'CAM_BACK_RIGHT', 'CAM_BACK', 'CAM_BACK_LEFT',
            'CAM_FRONT_LEFT')
# The crowded world that fills the buffers sized for sparser data (one mini_val scene).
DENSE_KW = dict(scenes=2, samples_per_scene=4, cameras=CAMERAS6, seed=0, length_spread=0,
                preset='dense')
