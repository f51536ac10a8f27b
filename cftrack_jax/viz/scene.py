"""What the pictures of one scene are made of: tracked boxes, cameras, radar points, poses.

Reads a tracking submission's `results` and the devkit's tables: the key frames of a scene, each
camera's image, intrinsics and poses, each radar scan in the global frame. The pose maths is the
devkit's (`transform_matrix`, `Box.translate` / `Box.rotate`, `PointCloud.transform`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import dataclasses
import os
import pathlib

import numpy as np
from nuscenes.utils.data_classes import Box
from nuscenes.utils.data_classes import RadarPointCloud
from nuscenes.utils.geometry_utils import transform_matrix
from pyquaternion import Quaternion

from cftrack_jax.core import errors
from cftrack_jax.data import nuscenes_reader
from cftrack_jax.nuscenes import results_format

# The fields of a tracked box that the pictures need (`velocity` too, when given; NaN = unknown).
READS = ('translation', 'size', 'rotation', 'tracking_id')


class VizError(errors.CftrackError, ValueError):
  """Bad input to the visualisation: unknown scene or camera, results that do not fit."""


# ----------------------------------------------------------------------------- results
def load_results(path) -> Mapping[str, list[dict]]:
  """`results` of a tracking submission: from a json file or a folder's tracking_results.json."""
  path = pathlib.Path(path)
  if path.is_dir():
    path = path / 'tracking_results.json'
  if not path.is_file():
    raise VizError(f'tracking results not found: {path}')
  return results_format.results_of(results_format.load_json(path, VizError), path, VizError)


def check_results(results: Mapping[str, Sequence[Mapping]], sample_tokens: Sequence[str],
                  scene_name: str) -> None:
  """Raises VizError unless `results` has a well-formed list of boxes for every sample token.

  The boxes need READS (results_format's checks: finite, positive sizes, unit quaternions).
  """
  missing = [t for t in sample_tokens if t not in results]
  if missing:
    raise VizError(f'the results lack {len(missing)} of the {len(sample_tokens)} samples of '
                   f'{scene_name} (first missing sample_token: {missing[0]})')
  for token in sample_tokens:
    problem = next(results_format.sample_problems(token, results[token], 'tracking',
                                                  reads=READS), None)
    if problem is not None:
      raise VizError(problem)


def result_boxes(entries: Sequence[Mapping]) -> list[Box]:
  """Checked submission entries (`check_results`) -> devkit `Box`es in the global frame.

  `token` is the tracking id, `score` the tracking_score (NaN if none), `velocity` [3] the
  global (vx, vy, 0) in m/s (NaN if none).
  """
  boxes = []
  for e in entries:
    vx, vy = e.get('velocity', (np.nan, np.nan))
    boxes.append(Box(e['translation'], e['size'], Quaternion(e['rotation']),
                     score=float(e.get('tracking_score', np.nan)), velocity=(vx, vy, 0.0),
                     name=e.get('tracking_name', ''), token=str(e['tracking_id'])))
  return boxes


# ----------------------------------------------------------------------------- poses
def pose_matrix(pose: Mapping, inverse: bool = False) -> np.ndarray:
  """[4,4] frame -> parent matrix of a nuScenes pose record (parent -> frame if inverse)."""
  return transform_matrix(pose['translation'], Quaternion(pose['rotation']), inverse=inverse)


def transform(mat: np.ndarray, points: np.ndarray) -> np.ndarray:
  """[4,4] rigid transform x [3,N] points -> [3,N]."""
  return mat[:3, :3] @ points + mat[:3, 3:4]


def box_in(box: Box, pose: Mapping) -> Box:
  """A copy of `box` in the frame whose pose (translation, rotation) is given in box's frame."""
  out = Box(box.center, box.wlh, box.orientation, label=box.label, score=box.score,
            velocity=box.velocity, name=box.name, token=box.token)
  out.translate(-np.asarray(pose['translation']))
  out.rotate(Quaternion(pose['rotation']).inverse)
  return out


def _sensor_to_global(nusc, sd: Mapping) -> np.ndarray:
  """[4,4] sensor -> global matrix of a sample_data record (its calibration and ego pose)."""
  return (pose_matrix(nusc.get('ego_pose', sd['ego_pose_token']))
          @ pose_matrix(nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])))


# ----------------------------------------------------------------------------- a scene
def scene_sample_tokens(nusc, scene_name: str) -> list[str]:
  """The key-frame sample tokens of a scene, in time order."""
  scenes = {s['name']: s for s in nusc.scene}
  if scene_name not in scenes:
    raise VizError(f'scene {scene_name!r} is not in {nusc.dataroot} ({nusc.version}); '
                   f'scenes there: {", ".join(sorted(scenes))}')
  return [s['token'] for s in nuscenes_reader.scene_samples(nusc, scenes[scene_name])]


@dataclasses.dataclass
class Camera:
  """One camera of one sample: image path, intrinsics [3,3], its poses and image size."""
  channel: str
  path: str
  intrinsic: np.ndarray
  ego_pose: dict  # ego vehicle in the global frame at the image's timestamp
  calib: dict  # camera in the ego frame
  size: tuple[int, int]  # width, height

  def camera_to_global(self) -> np.ndarray:
    """[4,4] camera frame -> global frame."""
    return pose_matrix(self.ego_pose) @ pose_matrix(self.calib)

  def global_to_camera(self) -> np.ndarray:
    """[4,4] global frame -> camera frame."""
    return pose_matrix(self.calib, inverse=True) @ pose_matrix(self.ego_pose, inverse=True)

  def box(self, box: Box) -> Box:
    """A global-frame box in this camera's frame."""
    return box_in(box_in(box, self.ego_pose), self.calib)


def camera(nusc, sample: Mapping, channel: str, scene_name: str) -> Camera:
  """Camera `channel` of a sample; VizError if the scene has no such camera or image."""
  if channel not in sample['data']:
    cams = sorted(c for c in sample['data'] if c.startswith('CAM'))
    raise VizError(f'camera {channel!r} is not in the samples of {scene_name} '
                   f'(cameras there: {", ".join(cams) or "none"})')
  sd = nusc.get('sample_data', sample['data'][channel])
  if sd['sensor_modality'] != 'camera':
    raise VizError(f'{channel!r} is a {sd["sensor_modality"]}, not a camera')
  path = os.path.join(nusc.dataroot, sd['filename'])
  if not os.path.isfile(path):
    raise VizError(f'image of {channel} for sample {sample["token"]} not found: {path}')
  calib = nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
  return Camera(channel, path, np.asarray(calib['camera_intrinsic']),
                nusc.get('ego_pose', sd['ego_pose_token']), calib, (sd['width'], sd['height']))


def radar_points(nusc, sample: Mapping) -> np.ndarray:
  """All radar points of a sample in the global frame: [N,4] = x, y, z, radial velocity [m/s].

  Each scan goes through its own calibration and ego pose; the radial velocity is the
  ego-motion compensated velocity (vx_comp, vy_comp) along the sensor's line of sight (> 0 away).
  The devkit's default point filters (valid, non-ambiguous clusters) apply.
  """
  out = [np.zeros((0, 4))]
  for channel, token in sorted(sample['data'].items()):
    sd = nusc.get('sample_data', token)
    if sd['sensor_modality'] != 'radar':
      continue
    path = os.path.join(nusc.dataroot, sd['filename'])
    if not os.path.isfile(path):
      raise VizError(f'radar scan of {channel} for sample {sample["token"]} not found: {path}')
    scan = RadarPointCloud.from_file(path)  # points [18, N], sensor frame
    xy, vxy = scan.points[:2], scan.points[8:10]
    radial = (xy * vxy).sum(0) / np.maximum(np.linalg.norm(xy, axis=0), 1e-6)
    scan.transform(_sensor_to_global(nusc, sd))
    out.append(np.concatenate([scan.points[:3].T, radial[:, None]], 1))
  return np.concatenate(out)
