"""Devkit annotations as our Boxes, and the Frame of their camera image, at the decoding tests'
shapes (input 128x224, output 32x56 of a 1600x900 image; O = 64 box slots).

Used by tests/model/test_decode.py (the encode -> decode round trip) and tests/e2e/test_overfit.py.
"""

from __future__ import annotations

import jax
import numpy as np
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.utils.geometry_utils import BoxVisibility
from nuscenes.utils.geometry_utils import transform_matrix
from nuscenes.utils.geometry_utils import view_points
from pyquaternion import Quaternion

from cftrack_jax.core import geometry
from cftrack_jax.core import types

FULL_WH = (1600, 900)
INPUT_HW = (128, 224)
OUTPUT_HW = (32, 56)
O = 64
TRANS_IN = geometry.get_affine_transform((800.0, 450.0), 1600.0, INPUT_HW[::-1])
TRANS_OUT = geometry.get_affine_transform((800.0, 450.0), 1600.0, OUTPUT_HW[::-1])


def make_frame(calib, cam_to_ego=None, ego_to_global=None) -> types.Frame:
  """A blank Frame of a camera with intrinsics `calib` [3,4] (poses default to identity)."""
  eye = np.eye(4, dtype=np.float32)
  return types.Frame(
      image=np.zeros(INPUT_HW + (3,), np.uint8), pre_image=np.zeros(INPUT_HW + (3,), np.uint8),
      calib=np.asarray(calib, np.float32), trans_input=TRANS_IN, trans_output=TRANS_OUT,
      radar=np.zeros((4, types.NUM_RADAR_FEATURES), np.float32), radar_mask=np.zeros(4, bool),
      pc_dep=np.zeros(OUTPUT_HW + (3,), np.float32),
      cam_to_ego=eye if cam_to_ego is None else np.asarray(cam_to_ego, np.float32),
      ego_to_global=eye if ego_to_global is None else np.asarray(ego_to_global, np.float32),
      timestamp=np.float32(0), valid=np.bool_(True))


def pad(rows: list[dict]) -> types.Boxes:
  """Boxes [O] holding `rows` (dicts of the Boxes fields) first, then empty slots."""
  base = jax.tree.map(np.array, types.empty_boxes(O))
  fields = {}
  for name in ('bbox', 'center', 'location', 'depth', 'dim', 'rot_y', 'alpha', 'velocity',
               'velocity_mask', 'cls', 'attribute', 'track_id', 'mask'):
    arr = np.array(getattr(base, name))
    if rows:
      arr[:len(rows)] = np.array([r[name] for r in rows])
    fields[name] = arr
  return types.Boxes(**fields)


def real_boxes(nusc, sample_data_token):
  """Boxes (alpha from the amodal centre) and the Frame of one camera image of the devkit."""
  sd = nusc.get('sample_data', sample_data_token)
  cs = nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
  pose = nusc.get('ego_pose', sd['ego_pose_token'])
  calib = np.concatenate([np.array(cs['camera_intrinsic']), np.zeros((3, 1))], 1)
  cam_to_ego = transform_matrix(cs['translation'], Quaternion(cs['rotation']))
  ego_to_global = transform_matrix(pose['translation'], Quaternion(pose['rotation']))
  cam_rot = (ego_to_global @ cam_to_ego)[:3, :3]
  _, boxes, _ = nusc.get_sample_data(sample_data_token, box_vis_level=BoxVisibility.ANY)
  rows, tokens = [], []
  for box in boxes:
    ann = nusc.get('sample_annotation', box.token)
    name = category_to_detection_name(ann['category_name'])
    if name is None or box.center[2] < 1.0:  # depth must be positive for the sigmoid depth
      continue
    corners = box.corners()
    uv = view_points(corners[:, corners[2] > 0], calib[:, :3], normalize=True)[:2]
    x1, y1 = max(0.0, uv[0].min()), max(0.0, uv[1].min())
    x2, y2 = min(FULL_WH[0], uv[0].max()), min(FULL_WH[1], uv[1].max())
    if x1 >= x2 or y1 >= y2:
      continue
    center = view_points(box.center[:, None], calib[:, :3], normalize=True)[:2, 0]
    rot_y = float(geometry.rot_y_from_rotation_matrix(box.rotation_matrix))
    v = cam_rot.T @ nusc.box_velocity(box.token)
    att = (nusc.get('attribute', ann['attribute_tokens'][0])['name']
           if ann['attribute_tokens'] else None)
    rows.append(dict(
        bbox=[x1, y1, x2, y2], center=center, location=box.center, depth=box.center[2],
        dim=[box.wlh[2], box.wlh[0], box.wlh[1]], rot_y=rot_y,
        alpha=float(geometry.rot_y_to_alpha(rot_y, center[0], calib)),
        velocity=np.nan_to_num(v), velocity_mask=bool(np.isfinite(v).all()),
        cls=types.DETECTION_CLASSES.index(name),
        attribute=types.ATTRIBUTES.index(att) if att in types.ATTRIBUTES else -1,
        track_id=len(rows), mask=True))
    tokens.append(box.token)
  assert 0 < len(rows) <= O
  return pad(rows), make_frame(calib, cam_to_ego, ego_to_global), tokens
