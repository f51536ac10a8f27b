"""Reads nuScenes (real or written by `cftrack synth`) into host-side per-camera sample records.

The unit is a *sequence*: the key frames of one scene seen by one camera, in time order (a
"video" in CenterTrack's sense, docs/reference.md §1.1). For every sample the reader returns
a `SampleRecord` of NumPy arrays:

* the camera: full-res image path, calib [3,4] = [K|0], cam_to_ego and ego_to_global [4,4];
* the radar: `radar_sweeps` sweeps of the radars that cover the camera (CenterFusion's
  RADARS_FOR_CAMERA), loaded with the devkit's default filters, `remove_close(1.0)`, moved into the
  camera frame at the camera timestamp through the chain
  cam <- ego(cam time) <- global <- ego(sweep time) <- radar, their compensated radial velocity
  [vx_comp, vy_comp, 0] rotated by the rotation part of the same chain; kept when
  depth <= max_pc_dist and 1 < u < W-1, 1 < v < H-1; sorted by depth, padded to max_pc;
* the ground truth as `types.Boxes` (NumPy leaves, padded to max_objs) in the camera frame,
  from `nusc.get_sample_data(..., BoxVisibility.ANY)`, with each annotation's lidar + radar point
  count (`num_pts`), plus CenterFusion's occlusion filter (`occlusion_filter`: a choice of
  training targets; `Reader.read_boxes` gives the boxes alone, e.g. unfiltered for evaluation).

Everything goes through the devkit's API (get_sample_data, box_velocity, RadarPointCloud,
view_points, transform_matrix); the only file parsing here is a header check that turns a truncated,
empty or mis-described PCD into a clear `DataError` or an empty cloud instead of a devkit assertion
or wrongly decoded points. `load_nuscenes` loads the devkit's tables, naming the table file that
is missing or not valid JSON.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Iterator, Sequence

import numpy as np
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.utils.data_classes import RadarPointCloud
from nuscenes.utils.geometry_utils import BoxVisibility
from nuscenes.utils.geometry_utils import transform_matrix
from nuscenes.utils.geometry_utils import view_points
from pyquaternion import Quaternion

from cftrack_jax.core import errors
from cftrack_jax.core import geometry
from cftrack_jax.core import types

# The radars whose field of view overlaps each camera (CenterFusion's RADARS_FOR_CAMERA).
RADARS_FOR_CAMERA = {
    'CAM_FRONT_LEFT': ('RADAR_FRONT_LEFT', 'RADAR_FRONT'),
    'CAM_FRONT_RIGHT': ('RADAR_FRONT_RIGHT', 'RADAR_FRONT'),
    'CAM_FRONT': ('RADAR_FRONT_RIGHT', 'RADAR_FRONT_LEFT', 'RADAR_FRONT'),
    'CAM_BACK_LEFT': ('RADAR_BACK_LEFT', 'RADAR_FRONT_LEFT'),
    'CAM_BACK_RIGHT': ('RADAR_BACK_RIGHT', 'RADAR_FRONT_RIGHT'),
    'CAM_BACK': ('RADAR_BACK_RIGHT', 'RADAR_BACK_LEFT'),
}
# Indices of the 18 PCD fields that are used (devkit order: x y z dyn_prop id rcs vx vy vx_comp
# vy_comp is_quality_valid ambig_state x_rms y_rms invalid_state pdh0 vx_rms vy_rms).
_PCD_RCS, _PCD_VX_COMP, _PCD_VY_COMP = 5, 8, 9
_PCD_USED = (0, 1, 2, _PCD_RCS, _PCD_VX_COMP, _PCD_VY_COMP)
# The header of a nuScenes radar scan, line by line (the devkit parses it by position), and each
# field's (TYPE, SIZE in bytes); every COUNT is 1.
PCD_HEADER_KEYS = ('#', 'VERSION', 'FIELDS', 'SIZE', 'TYPE', 'COUNT', 'WIDTH', 'HEIGHT',
                   'VIEWPOINT', 'POINTS', 'DATA')
PCD_FIELDS = {
    'x': ('F', 4), 'y': ('F', 4), 'z': ('F', 4), 'dyn_prop': ('I', 1), 'id': ('I', 2),
    'rcs': ('F', 4), 'vx': ('F', 4), 'vy': ('F', 4), 'vx_comp': ('F', 4), 'vy_comp': ('F', 4),
    'is_quality_valid': ('I', 1), 'ambig_state': ('I', 1), 'x_rms': ('I', 1), 'y_rms': ('I', 1),
    'invalid_state': ('I', 1), 'pdh0': ('I', 1), 'vx_rms': ('I', 1), 'vy_rms': ('I', 1)}


# A dataset file or record that cannot be used: DataError(path, field, problem), the message
# naming the file and the field (core/errors.py; here for the readers' callers).
DataError = errors.DataError


# The tables NuScenes(version, dataroot) loads, in its order.
NUSCENES_TABLES = ('category', 'attribute', 'visibility', 'instance', 'sensor',
                   'calibrated_sensor', 'ego_pose', 'log', 'scene', 'sample', 'sample_data',
                   'sample_annotation', 'map')


def load_nuscenes(version: str, dataroot: str | os.PathLike, verbose: bool = False):
  """`nuscenes.nuscenes.NuScenes(version, dataroot)`, with a DataError naming the table file
  instead of the devkit's assertion or traceback when the table folder or a table is missing or
  a table is not valid JSON."""
  from nuscenes.nuscenes import NuScenes  # pylint: disable=g-import-not-at-top
  tables = os.path.join(str(dataroot), version)
  if not os.path.isdir(tables):
    raise DataError(tables, 'version', 'no such table folder (check --dataroot and --version)')
  for name in NUSCENES_TABLES:
    path = os.path.join(tables, f'{name}.json')
    if not os.path.isfile(path):
      raise DataError(path, 'file', 'missing nuScenes table')
  try:
    return NuScenes(version, str(dataroot), verbose=verbose)
  except json.JSONDecodeError:
    _raise_invalid_table(tables)
    raise  # every table parses on its own: the error is not a table's


def _raise_invalid_table(tables: str) -> None:
  """Raises DataError for the first table file in `tables` that is not valid JSON, if any."""
  names = list(NUSCENES_TABLES) + sorted(
      f[:-len('.json')] for f in os.listdir(tables)
      if f.endswith('.json') and f[:-len('.json')] not in NUSCENES_TABLES)
  for name in names:
    path = os.path.join(tables, f'{name}.json')
    if not os.path.isfile(path):
      continue
    try:
      with open(path) as f:
        json.load(f)
    except json.JSONDecodeError as e:
      raise DataError(path, 'json', f'not valid JSON ({e}): a truncated or corrupt table') from None


@dataclasses.dataclass(frozen=True)
class ReaderOptions:
  """The data settings the reader follows (a subset of cfg.data)."""
  radar_sweeps: int = 3
  max_pc_dist: float = 60.0
  max_pc: int = 1000
  pc_z_offset: float = 0.0
  max_objs: int = 128
  occlusion_filter: bool = True

  @classmethod
  def from_config(cls, data_cfg, **overrides) -> 'ReaderOptions':
    kw = {f.name: data_cfg[f.name] for f in dataclasses.fields(cls) if f.name in data_cfg}
    kw.update(overrides)
    return cls(**kw)


@dataclasses.dataclass
class SampleRecord:
  """One (sample, camera): everything the pipeline needs, as NumPy arrays.

  image_path: full-res image file; image_size: (W, H).
  calib: [3,4] f32 [K|0]; cam_to_ego, ego_to_global: [4,4] f64.
  timestamp: camera timestamp (microseconds); frame_index: position in the sequence.
  radar: [max_pc,8] f32 (types.RADAR_FEATURES); radar_mask: [max_pc] bool.
  boxes: types.Boxes with NumPy leaves, O = max_objs.
  stats: counts: radar_raw (points after the devkit filters and remove_close), nan_radar
    (dropped: a NaN in x, y, z, rcs or the velocities), truncated_radar (beyond max_pc, the
    farthest), missing_radars (channels absent from the sample), occluded (removed by the
    occlusion filter), truncated_boxes (beyond max_objs).
  """
  image_path: str
  image_size: tuple[int, int]
  calib: np.ndarray
  cam_to_ego: np.ndarray
  ego_to_global: np.ndarray
  timestamp: int
  sample_token: str
  scene_name: str
  camera: str
  frame_index: int
  radar: np.ndarray
  radar_mask: np.ndarray
  boxes: types.Boxes
  stats: dict


def _pose_matrix(record: dict, inverse: bool = False) -> np.ndarray:
  return transform_matrix(record['translation'], Quaternion(record['rotation']), inverse=inverse)


# ----------------------------------------------------------------------------- radar
def _check_pcd(path: str) -> int:
  """Validates a binary PCD's header and size; returns its number of points (0 = empty).

  The header must describe a nuScenes radar scan: the lines PCD_HEADER_KEYS in order, the 18
  PCD_FIELDS in order with their TYPE and SIZE, COUNT 1, HEIGHT 1, POINTS = WIDTH, DATA binary.
  (The devkit decodes whatever SIZE says: a wrong one shifts every later field and point.)
  """
  if not os.path.isfile(path):
    raise DataError(path, 'file', 'missing radar point cloud')
  lines = []
  with open(path, 'rb') as f:
    for _ in range(len(PCD_HEADER_KEYS)):
      line = f.readline()
      if not line:
        raise DataError(path, 'header', 'file ends inside the PCD header')
      lines.append(line.decode('utf-8', 'replace').strip())
      if lines[-1].startswith('DATA'):
        break
    payload = len(f.read())
  header = {}
  for number, (want, line) in enumerate(zip(PCD_HEADER_KEYS, lines), 1):
    key, _, value = line.partition(' ')
    if want == '#' and key.startswith('#'):
      continue
    if key != want:
      raise DataError(path, want, f'missing from the PCD header (line {number} is '
                      f'{line[:40]!r}; a nuScenes radar PCD has the lines '
                      f'{" ".join(PCD_HEADER_KEYS)} in this order)')
    header[key] = value.split()
  _check_pcd_fields(path, header)
  if header['DATA'] != ['binary']:
    raise DataError(path, 'DATA', f'{" ".join(header["DATA"])!r}, only binary PCD is supported')
  try:
    width, height, points = (int(header[k][0]) for k in ('WIDTH', 'HEIGHT', 'POINTS'))
  except (ValueError, IndexError):
    raise DataError(path, 'WIDTH/HEIGHT/POINTS',
                    f'not integers: {header["WIDTH"]} {header["HEIGHT"]} {header["POINTS"]}'
                    ) from None
  if height != 1 or width < 0 or points != width:
    raise DataError(path, 'WIDTH/HEIGHT/POINTS', f'WIDTH {width}, HEIGHT {height}, POINTS '
                    f'{points}: a radar scan is one row (HEIGHT 1, POINTS = WIDTH >= 0)')
  point_bytes = sum(size for _, size in PCD_FIELDS.values())
  if width * point_bytes > payload:
    raise DataError(path, 'data', f'truncated: {payload} bytes for {width} points of '
                    f'{point_bytes} bytes')
  return width


def _check_pcd_fields(path: str, header: dict) -> None:
  """DataError unless FIELDS, TYPE, SIZE and COUNT are the 18 fields of PCD_FIELDS."""
  names = header['FIELDS']
  if names != list(PCD_FIELDS):
    raise DataError(path, 'FIELDS', f'{" ".join(names)!r}: not the {len(PCD_FIELDS)} fields of '
                    f'a nuScenes radar scan ({" ".join(PCD_FIELDS)})')
  for key in ('TYPE', 'SIZE', 'COUNT'):
    if len(header[key]) != len(names):
      raise DataError(path, key, f'{len(header[key])} entries for {len(names)} FIELDS')
  for name, kind, size, count in zip(names, header['TYPE'], header['SIZE'], header['COUNT']):
    want_kind, want_size = PCD_FIELDS[name]
    if (kind, size, count) != (want_kind, str(want_size), '1'):
      bad = next(k for k, v, w in (('TYPE', kind, want_kind), ('SIZE', size, str(want_size)),
                                   ('COUNT', count, '1')) if v != w)
      raise DataError(path, f'{bad} of {name}', f'TYPE {kind} SIZE {size} COUNT {count}; a '
                      f'nuScenes radar scan has TYPE {want_kind} SIZE {want_size} COUNT 1')


def load_radar_sweep(path: str) -> np.ndarray:
  """One radar scan with the devkit's default filters and remove_close(1.0) -> [18,P] f64."""
  if _check_pcd(path) == 0:
    return np.zeros((RadarPointCloud.nbr_dims(), 0))
  try:
    pc = RadarPointCloud.from_file(path)
  except (AssertionError, ValueError, KeyError, IndexError) as e:
    raise DataError(path, 'data', f'unreadable PCD ({type(e).__name__}: {e})') from None
  pc.remove_close(1.0)
  return pc.points


def radar_in_camera(nusc, sample: dict, camera: str, opts: ReaderOptions
                    ) -> tuple[np.ndarray, np.ndarray, dict]:
  """Aggregated radar of the camera's radars, in the camera frame (docs/reference.md §2.1-2.2).

  Returns (radar [max_pc,8] f32, mask [max_pc] bool, stats).
  """
  cam_sd = nusc.get('sample_data', sample['data'][camera])
  cam_cs = nusc.get('calibrated_sensor', cam_sd['calibrated_sensor_token'])
  cam_pose = nusc.get('ego_pose', cam_sd['ego_pose_token'])
  cam_from_global = _pose_matrix(cam_cs, inverse=True) @ _pose_matrix(cam_pose, inverse=True)
  stats = dict(radar_raw=0, nan_radar=0, truncated_radar=0, missing_radars=0)
  chunks = []
  for channel in RADARS_FOR_CAMERA.get(camera, ()):
    if channel not in sample['data']:
      stats['missing_radars'] += 1
      continue
    sd = nusc.get('sample_data', sample['data'][channel])
    for _ in range(opts.radar_sweeps):
      path = os.path.join(nusc.dataroot, sd['filename'])
      points = load_radar_sweep(path)
      finite = np.isfinite(points[list(_PCD_USED)]).all(0)
      stats['nan_radar'] += int((~finite).sum())
      points = points[:, finite]
      cs = nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
      pose = nusc.get('ego_pose', sd['ego_pose_token'])
      cam_from_radar = cam_from_global @ _pose_matrix(pose) @ _pose_matrix(cs)
      xyz = geometry.transform_points(cam_from_radar, points[:3].T)
      vel = np.stack([points[_PCD_VX_COMP], points[_PCD_VY_COMP],
                      np.zeros_like(points[_PCD_VX_COMP])], -1)
      vel = geometry.rotate_vectors(cam_from_radar, vel)
      chunks.append(np.concatenate(
          [xyz, vel[:, [0, 2]], points[_PCD_RCS][:, None]], -1))
      stats['radar_raw'] += points.shape[1]
      if not sd['prev']:
        break
      sd = nusc.get('sample_data', sd['prev'])
  pts = np.concatenate(chunks, 0) if chunks else np.zeros((0, 6))
  pts = pts[pts[:, 2] <= opts.max_pc_dist]
  pts[:, 1] -= opts.pc_z_offset
  w, h = cam_sd['width'], cam_sd['height']
  uv = view_points(pts[:, :3].T, np.asarray(cam_cs['camera_intrinsic']), normalize=True)[:2].T
  keep = ((pts[:, 2] > 0) & (uv[:, 0] > 1) & (uv[:, 0] < w - 1) & (uv[:, 1] > 1)
          & (uv[:, 1] < h - 1))
  feats = np.concatenate([pts[keep], uv[keep]], -1)   # x y z vx vz rcs u v
  feats = feats[np.argsort(feats[:, 2], kind='stable')]
  stats['truncated_radar'] = max(0, feats.shape[0] - opts.max_pc)
  feats = feats[:opts.max_pc]
  radar = np.zeros((opts.max_pc, types.NUM_RADAR_FEATURES), np.float32)
  radar[:feats.shape[0]] = feats
  mask = np.arange(opts.max_pc) < feats.shape[0]
  return radar, mask, stats


# ----------------------------------------------------------------------------- boxes
def _bbox_of_corners(corners: np.ndarray, calib: np.ndarray, size: tuple[int, int]):
  """Bounding rectangle of the projected corners [3,8] with z > 0, clipped; None if empty."""
  front = corners[:, corners[2] > 0]
  if front.shape[1] == 0:
    return None
  uv = view_points(front, calib[:, :3], normalize=True)[:2]
  x1, y1 = max(0.0, uv[0].min()), max(0.0, uv[1].min())
  x2, y2 = min(float(size[0]), uv[0].max()), min(float(size[1]), uv[1].max())
  if x1 >= x2 or y1 >= y2:
    return None
  return np.array([x1, y1, x2, y2])


def check_annotation(nusc, ann: dict) -> None:
  """DataError naming the table and the annotation's token unless its `size` (w, l, h in m) is
  three finite numbers > 0 (a negative extent would enter the cache as a negative `dim`)."""
  size = ann.get('size')
  ok = (isinstance(size, (list, tuple)) and len(size) == 3
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in size)
        and bool(np.all(np.isfinite(size))) and min(size) > 0)
  if not ok:
    raise DataError(os.path.join(nusc.dataroot, nusc.version, 'sample_annotation.json'),
                    f'sample_annotation[{ann["token"]!r}].size',
                    f'{size!r}: must be 3 finite numbers > 0 (w, l, h in m)')


def occluded(bbox: np.ndarray, depth: np.ndarray, dim: np.ndarray) -> np.ndarray:
  """CenterFusion's occlusion filter (docs/reference.md §1.1): [O] True if box i is strictly inside
  a box j and depth_i - min(dim_i)/2 > depth_j + max(dim_j)/2. bbox [O,4], depth [O], dim [O,3]."""
  bi, bj = bbox[:, None], bbox[None, :]
  inside = ((bi[..., 0] > bj[..., 0]) & (bi[..., 1] > bj[..., 1]) & (bi[..., 2] < bj[..., 2])
            & (bi[..., 3] < bj[..., 3]))
  behind = (depth - dim.min(-1) / 2)[:, None] > (depth + dim.max(-1) / 2)[None, :]
  return (inside & behind).any(1)


# Boxes field -> (per-object shape, dtype, padding value), as types.empty_boxes.
BOX_LAYOUT = {
    'bbox': ((4,), np.float32, 0), 'center': ((2,), np.float32, 0),
    'location': ((3,), np.float32, 0), 'depth': ((), np.float32, 0),
    'dim': ((3,), np.float32, 0), 'rot_y': ((), np.float32, 0), 'alpha': ((), np.float32, 0),
    'velocity': ((3,), np.float32, 0), 'velocity_mask': ((), bool, False),
    'cls': ((), np.int32, -1), 'attribute': ((), np.int32, -1), 'track_id': ((), np.int32, -1),
    'mask': ((), bool, False), 'num_pts': ((), np.int32, -1)}


def pad_boxes(fields: dict, max_objs: int) -> tuple[types.Boxes, int]:
  """types.Boxes with NumPy leaves from per-object arrays (any O); returns (boxes, #truncated)."""
  n = len(fields['cls'])
  out = {}
  for name, (shape, dtype, fill) in BOX_LAYOUT.items():
    base = np.full((max_objs,) + shape, fill, dtype)
    if name == 'mask':
      base[:min(n, max_objs)] = True
    elif n:
      base[:min(n, max_objs)] = np.asarray(fields[name])[:max_objs]
    out[name] = base
  return types.Boxes(**out), max(0, n - max_objs)


def boxes_in_camera(nusc, sample: dict, camera: str, calib: np.ndarray, size: tuple[int, int],
                    cam_to_global: np.ndarray, track_ids: dict, opts: ReaderOptions
                    ) -> tuple[types.Boxes, dict]:
  """Ground-truth boxes of the 10 detection classes in the camera frame (docs/reference.md §1.1).

  Every annotation of the sample is checked first (`check_annotation`), the ones no camera
  sees too: a converted sample holds no annotation of a bad size, whichever cameras it has.
  """
  for token in sample['anns']:
    check_annotation(nusc, nusc.get('sample_annotation', token))
  _, boxes, _ = nusc.get_sample_data(sample['data'][camera], box_vis_level=BoxVisibility.ANY)
  rows = []
  for box in boxes:
    ann = nusc.get('sample_annotation', box.token)
    name = category_to_detection_name(ann['category_name'])
    if name is None:
      continue
    bbox = _bbox_of_corners(box.corners(), calib, size)
    if bbox is None:
      continue
    rot_y = float(geometry.rot_y_from_rotation_matrix(box.rotation_matrix))
    v_global = nusc.box_velocity(ann['token'])
    v_cam = cam_to_global[:3, :3].T @ v_global
    att = (nusc.get('attribute', ann['attribute_tokens'][0])['name']
           if ann['attribute_tokens'] else None)
    center = view_points(box.center[:, None], calib[:, :3], normalize=True)[:2, 0]
    # alpha is taken at the amodal centre, where decoding turns it back into rot_y. (CenterFusion's
    # converter uses the 2D box centre here and the amodal centre when decoding: up to 0.28 rad
    # of yaw error on truncated boxes of the real fixture.)
    rows.append(dict(
        bbox=bbox, center=center,
        location=box.center, depth=box.center[2], dim=(box.wlh[2], box.wlh[0], box.wlh[1]),
        rot_y=rot_y, alpha=float(geometry.rot_y_to_alpha(rot_y, center[0], calib)),
        velocity=np.nan_to_num(v_cam), velocity_mask=bool(np.isfinite(v_cam).all()),
        cls=types.DETECTION_CLASSES.index(name),
        attribute=types.ATTRIBUTES.index(att) if att in types.ATTRIBUTES else -1,
        track_id=track_ids[ann['instance_token']],
        num_pts=ann['num_lidar_pts'] + ann['num_radar_pts']))
  fields = {k: np.array([r[k] for r in rows]) for k in rows[0]} if rows else {'cls': []}
  stats = dict(occluded=0)
  if rows and opts.occlusion_filter:
    hidden = occluded(fields['bbox'], fields['depth'], fields['dim'])
    stats['occluded'] = int(hidden.sum())
    fields = {k: v[~hidden] for k, v in fields.items()}
  out, stats['truncated_boxes'] = pad_boxes(fields, opts.max_objs)
  return out, stats


# ----------------------------------------------------------------------------- sequences
def scene_samples(nusc, scene: dict) -> list[dict]:
  """The samples of a scene in time order (following the `next` links)."""
  out, token = [], scene['first_sample_token']
  while token:
    sample = nusc.get('sample', token)
    out.append(sample)
    token = sample['next']
  return out


def scene_track_ids(nusc, samples: Sequence[dict]) -> dict:
  """instance_token -> per-scene index in order of first appearance (shared by all cameras)."""
  ids = {}
  for sample in samples:
    for ann_token in sample['anns']:
      inst = nusc.get('sample_annotation', ann_token)['instance_token']
      ids.setdefault(inst, len(ids))
  return ids


@dataclasses.dataclass(frozen=True)
class SequenceInfo:
  """One (scene, camera) sequence: the scene's name and its samples' tokens in time order."""
  scene_name: str
  camera: str
  sample_tokens: tuple[str, ...]


def sequences(nusc, cameras: Sequence[str], scene_names: Sequence[str] | None = None
              ) -> list[SequenceInfo]:
  """The (scene, camera) sequences of the dataset (scenes in table order, then cameras)."""
  out = []
  for scene in nusc.scene:
    if scene_names is not None and scene['name'] not in scene_names:
      continue
    samples = scene_samples(nusc, scene)
    for cam in cameras:
      tokens = tuple(s['token'] for s in samples if cam in s['data'])
      if tokens:
        out.append(SequenceInfo(scene['name'], cam, tokens))
  return out


class Reader:
  """Builds SampleRecords from a devkit NuScenes object.

  >>> reader = Reader(NuScenes('v1.0-mini', root), ReaderOptions.from_config(cfg.data))
  >>> for seq in reader.sequences(('CAM_FRONT',)):
  ...   records = list(reader.read_sequence(seq))
  """

  def __init__(self, nusc, opts: ReaderOptions = ReaderOptions()):
    self.nusc, self.opts = nusc, opts
    self._scene_ids = {}   # scene name -> its instance_token -> track_id map

  def sequences(self, cameras: Sequence[str], scene_names: Sequence[str] | None = None):
    return sequences(self.nusc, cameras, scene_names)

  def track_ids(self, scene_name: str) -> dict:
    """instance_token -> track_id of a scene (the ids its Boxes carry, shared by its cameras)."""
    if scene_name not in self._scene_ids:
      scene = next((s for s in self.nusc.scene if s['name'] == scene_name), None)
      if scene is None:
        raise DataError(self.nusc.dataroot, 'scene.name', f'no scene named {scene_name!r}')
      self._scene_ids[scene_name] = scene_track_ids(self.nusc, scene_samples(self.nusc, scene))
    return self._scene_ids[scene_name]

  def timestamp(self, sample_token: str, camera: str) -> int:
    """The camera image's timestamp (us) of a sample (SampleRecord.timestamp, no file read)."""
    sample = self.nusc.get('sample', sample_token)
    return int(self.nusc.get('sample_data', sample['data'][camera])['timestamp'])

  def read_sequence(self, seq: SequenceInfo) -> Iterator[SampleRecord]:
    for i, token in enumerate(seq.sample_tokens):
      yield self.read(token, seq.camera, seq.scene_name, i)

  def _camera(self, sample: dict, camera: str):
    """(image_path, size (W, H), calib [3,4] f64, cam_to_ego, ego_to_global) of a sample."""
    nusc = self.nusc
    sd = nusc.get('sample_data', sample['data'][camera])
    cs = nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
    pose = nusc.get('ego_pose', sd['ego_pose_token'])
    image_path = os.path.join(nusc.dataroot, sd['filename'])
    size = (int(sd['width']), int(sd['height']))
    k = np.asarray(cs['camera_intrinsic'], np.float64)
    if k.shape != (3, 3) or not np.isfinite(k).all():
      raise DataError(image_path, 'calibrated_sensor.camera_intrinsic', f'invalid value {k}')
    calib = np.concatenate([k, np.zeros((3, 1))], 1)
    return image_path, size, calib, _pose_matrix(cs), _pose_matrix(pose)

  def read_boxes(self, sample_token: str, camera: str, scene_name: str
                 ) -> tuple[types.Boxes, dict]:
    """The ground-truth Boxes of one (sample, camera) alone (no image or radar is read)."""
    sample = self.nusc.get('sample', sample_token)
    _, size, calib, cam_to_ego, ego_to_global = self._camera(sample, camera)
    return boxes_in_camera(self.nusc, sample, camera, calib, size, ego_to_global @ cam_to_ego,
                           self.track_ids(scene_name), self.opts)

  def read(self, sample_token: str, camera: str, scene_name: str, frame_index: int
           ) -> SampleRecord:
    nusc, opts = self.nusc, self.opts
    sample = nusc.get('sample', sample_token)
    sd = nusc.get('sample_data', sample['data'][camera])
    image_path, size, calib, cam_to_ego, ego_to_global = self._camera(sample, camera)
    if not os.path.isfile(image_path):
      raise DataError(image_path, 'file', 'missing camera image')
    radar, radar_mask, stats = radar_in_camera(nusc, sample, camera, opts)
    boxes, box_stats = boxes_in_camera(nusc, sample, camera, calib, size,
                                       ego_to_global @ cam_to_ego, self.track_ids(scene_name),
                                       opts)
    return SampleRecord(
        image_path=image_path, image_size=size, calib=calib.astype(np.float32),
        cam_to_ego=cam_to_ego, ego_to_global=ego_to_global, timestamp=int(sd['timestamp']),
        sample_token=sample_token, scene_name=scene_name, camera=camera,
        frame_index=frame_index, radar=radar, radar_mask=radar_mask, boxes=boxes,
        stats={**stats, **box_stats})
