"""cftrack_jax/tracking/world.py: world-frame geometry and cross-camera duplicate merging.

Checked against the nuScenes devkit on the real six-camera fixture (scene-0916, CC BY-NC-SA
4.0, never copied into this repository; $CFTRACK_NUSCENES_REAL_6CAM, defaulting to
../shared/fixtures/nuscenes_real_6cam beside the checkout), against file_detections' 2D boxes,
against shapely and a sequential greedy NMS written here.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.utils.geometry_utils import BoxVisibility
from pyquaternion import Quaternion
import pytest

from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.detections import file
from cftrack_jax.tracking import world
from tests.helpers.worlds import CAMERAS6

IMAGE_WH = (1600.0, 900.0)
SAMPLES = (0, 20, 40)       # the samples of the devkit comparisons
NEARBY_M = 5.0              # distinct pairs whose true BEV centres are closer than this
MAX_OBS = 128               # detection slots per sample in the merge measurement (max 95 used)


def _pose(rec) -> np.ndarray:
  m = np.eye(4)
  m[:3, :3] = Quaternion(rec['rotation']).rotation_matrix
  m[:3, 3] = rec['translation']
  return m


def _camera(nusc, sample, cam):
  """(sample_data, calibrated_sensor, ego_pose records, calib [3,4], cam_to_global [4,4])."""
  sd = nusc.get('sample_data', sample['data'][cam])
  cs = nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
  pose = nusc.get('ego_pose', sd['ego_pose_token'])
  calib = np.concatenate([np.array(cs['camera_intrinsic']), np.zeros((3, 1))], 1)
  return sd, cs, pose, calib, world.cam_to_global(_pose(cs), _pose(pose))


def _to_camera_devkit(box, cs, pose):
  """A devkit Box moved into the camera frame as nusc.get_sample_data does."""
  box.translate(-np.array(pose['translation']))
  box.rotate(Quaternion(pose['rotation']).inverse)
  box.translate(-np.array(cs['translation']))
  box.rotate(Quaternion(cs['rotation']).inverse)
  return box


def _tilt(c2g) -> float:
  """Angle (rad) between the camera y axis and global -z."""
  return float(np.arccos(np.clip(-c2g[2, 1], -1, 1)))


@pytest.fixture(scope='module')
def annotations(real6_nusc):
  """Per (sample in SAMPLES, camera): global annotations and the devkit's view of them."""
  from nuscenes.utils.geometry_utils import view_points  # pylint: disable=g-import-not-at-top
  out = []
  for si in SAMPLES:
    sample = real6_nusc.sample[si]
    boxes = [real6_nusc.get_box(t) for t in sample['anns']]
    for cam in CAMERAS6:
      _, cs, pose, calib, c2g = _camera(real6_nusc, sample, cam)
      rec = dict(cam=cam, calib=calib, c2g=c2g, loc_g=[], yaw_g=[], dim=[], center=[],
                 depth=[], corners_uv=[], corners_z=[], vel_g=[])
      for b in boxes:
        rec['loc_g'].append(np.array(b.center))
        rec['yaw_g'].append(b.orientation.yaw_pitch_roll[0])
        rec['dim'].append([b.wlh[2], b.wlh[0], b.wlh[1]])
        v = real6_nusc.box_velocity(b.token)
        rec['vel_g'].append(np.nan_to_num(v))
        bc = _to_camera_devkit(b.copy(), cs, pose)
        rec['center'].append(view_points(bc.center[:, None], calib[:, :3], normalize=True)[:2, 0])
        rec['depth'].append(bc.center[2])
        rec['corners_uv'].append(view_points(bc.corners(), calib[:, :3], normalize=True)[:2].T)
        rec['corners_z'].append(bc.corners()[2])
      out.append({k: (np.array(v) if isinstance(v, list) else v) for k, v in rec.items()})
  return out


# ----------------------------------------------------------------------------- frames
def test_cam_to_global_composes():
  a = np.eye(4)
  a[:3, 3] = [1.0, 2.0, 3.0]
  b = np.eye(4)
  b[:3, :3] = Quaternion(axis=[0, 0, 1], angle=0.3).rotation_matrix
  np.testing.assert_allclose(world.cam_to_global(a, b), b @ a)


def test_heading_is_camera_boxes_to_global_yaw(annotations):
  """yaw_g is the devkit's quaternion_yaw (azimuth of the box x axis, what its evaluation
  compares) of camera_boxes_to_global's quaternion. pyquaternion's yaw_pitch_roll[0] is an
  x-y-z Tait-Bryan angle: the same for upright boxes, off by O(tilt^2) for the slightly pitched
  ones a tilted camera's rot_y makes."""
  from nuscenes.eval.common.utils import quaternion_yaw  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(0)
  for rec in annotations[:6]:
    rot_y = rng.uniform(-math.pi, math.pi, 16)
    loc = rng.uniform(-10, 10, (16, 3))
    dim = rng.uniform(0.5, 5, (16, 3))
    _, yaw_g, _ = world.camera_to_world(loc, rot_y, np.zeros((16, 3)), rec['c2g'])
    _, _, quat, _ = geometry.camera_boxes_to_global(loc, dim, rot_y, np.zeros((16, 3)),
                                                    rec['c2g'], np.eye(4))
    want = np.array([quaternion_yaw(Quaternion(q)) for q in quat])
    np.testing.assert_allclose(geometry.wrap_angle(yaw_g - want), 0, atol=1e-9)
    ypr = np.array([Quaternion(q).yaw_pitch_roll[0] for q in quat])
    np.testing.assert_allclose(geometry.wrap_angle(yaw_g - ypr), 0, atol=_tilt(rec['c2g']) ** 2)
  # Upright boxes (a level camera): pyquaternion's yaw agrees exactly.
  level = _level_cameras()[1]
  _, yaw_g, _ = world.camera_to_world(loc, rot_y, np.zeros((16, 3)), level)
  _, _, quat, _ = geometry.camera_boxes_to_global(loc, dim, rot_y, np.zeros((16, 3)), level,
                                                  np.eye(4))
  ypr = np.array([Quaternion(q).yaw_pitch_roll[0] for q in quat])
  np.testing.assert_allclose(geometry.wrap_angle(yaw_g - ypr), 0, atol=1e-9)


def test_world_to_camera_matches_devkit_and_data_layer(annotations, real6_nusc):
  for rec in annotations:
    loc, rot_y, vel = world.world_to_camera(rec['loc_g'], rec['yaw_g'], rec['vel_g'], rec['c2g'])
    np.testing.assert_allclose(loc[:, 2], rec['depth'], atol=1e-9)
    rot = np.linalg.inv(rec['c2g'])[:3, :3]
    np.testing.assert_allclose(vel, rec['vel_g'] @ rot.T, atol=1e-9)
    # The data layer's rot_y: rot_y_from_rotation_matrix of the box rotation in the camera frame.
    q = [Quaternion(axis=[0, 0, 1], angle=y).rotation_matrix for y in rec['yaw_g']]
    want = geometry.rot_y_from_rotation_matrix(rot @ np.array(q))
    np.testing.assert_allclose(geometry.wrap_angle(rot_y - want), 0, atol=1e-9)


def test_round_trip(annotations):
  rng = np.random.default_rng(1)
  level = np.eye(4)
  level[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]]) @ \
      Quaternion(axis=[0, 1, 0], angle=0.7).rotation_matrix   # camera y = -z, heading 0.7 rad
  level[:3, 3] = [600.0, 1700.0, 1.5]
  worst = 0.0
  for c2g in [level] + [rec['c2g'] for rec in annotations]:
    loc_g = rng.uniform(-50, 50, (64, 3)) + c2g[:3, 3]
    yaw_g = rng.uniform(-math.pi, math.pi, 64)
    vel_g = rng.normal(0, 5, (64, 3))
    back = world.camera_to_world(*world.world_to_camera(loc_g, yaw_g, vel_g, c2g), c2g)
    np.testing.assert_allclose(back[0], loc_g, atol=1e-9)
    np.testing.assert_allclose(back[2], vel_g, atol=1e-9)
    err = np.abs(geometry.wrap_angle(back[1] - yaw_g))
    # Exact for a level camera; the projection on the camera x-z plane costs at most
    # atan(sin(e)^2 / (2 cos e)) ~ e^2 / 2 for a camera tilted by e.
    e = _tilt(c2g)
    assert err.max() <= math.atan(math.sin(e) ** 2 / (2 * math.cos(e))) + 1e-9, (e, err.max())
    worst = max(worst, err.max())
  assert worst > 0  # the real cameras are tilted (up to 5.5 degrees on scene-0916's slopes)
  # Camera -> world -> camera is exact for a level camera.
  loc, rot_y = rng.uniform(-5, 5, (64, 3)), rng.uniform(-math.pi, math.pi, 64)
  out = world.world_to_camera(*world.camera_to_world(loc, rot_y, loc, level), level)
  np.testing.assert_allclose(out[0], loc, atol=1e-9)
  np.testing.assert_allclose(geometry.wrap_angle(out[1] - rot_y), 0, atol=1e-9)


# ----------------------------------------------------------------------------- projection
def _inside(rec):
  """Annotations fully in front of the camera (z > 0.5 at every corner) and inside the image."""
  uv = rec['corners_uv']
  return ((rec['corners_z'] > 0.5).all(1) & (uv[..., 0] >= 0).all(1) & (uv[..., 1] >= 0).all(1)
          & (uv[..., 0] <= IMAGE_WH[0]).all(1) & (uv[..., 1] <= IMAGE_WH[1]).all(1))


def test_project_boxes_matches_view_points_float64(annotations):
  n_inside = 0
  for rec in annotations:
    loc, rot_y, _ = world.world_to_camera(rec['loc_g'], rec['yaw_g'], rec['vel_g'], rec['c2g'])
    rotation = world.world_box_rotation(rec['yaw_g'], rec['c2g'])
    p = world.project_boxes(loc, rec['dim'], rot_y, rec['calib'], IMAGE_WH, rotation=rotation)
    assert isinstance(p.center, np.ndarray) and p.center.dtype == np.float64
    front = rec['depth'] > 0.5
    np.testing.assert_array_equal(p.in_front, front)
    np.testing.assert_allclose(p.center[front], rec['center'][front], atol=1e-3)
    np.testing.assert_allclose(p.depth, rec['depth'], atol=1e-4)
    inside = _inside(rec)
    uv = rec['corners_uv'][inside]
    want = np.concatenate([uv.min(1), uv.max(1)], -1)
    np.testing.assert_allclose(p.bbox[inside], want, atol=1e-3)
    assert p.visible[inside].all()
    n_inside += inside.sum()
  assert n_inside >= 100, n_inside


def test_rot_y_only_boxes_are_exact_for_a_level_camera_only(annotations):
  """rot_y cannot carry a tilted camera's view of an upright box: exact when level, else the
  projected corners move by up to tens of px for near, large boxes (median ~1.5 px here)."""
  rec = annotations[0]
  level = rec['c2g'].copy()
  fwd = level[:3, 2] - level[2, 2] * np.array([0, 0, 1.0])
  fwd /= np.linalg.norm(fwd)
  level[:3, :3] = np.stack([np.cross(fwd, [0, 0, 1.0]), [0, 0, -1.0], fwd], 1)
  for c2g, exact in ((level, True), (rec['c2g'], False)):
    loc, rot_y, _ = world.world_to_camera(rec['loc_g'], rec['yaw_g'], rec['vel_g'], c2g)
    ok = loc[:, 2] > 2
    a = world.project_boxes(loc, rec['dim'], rot_y, rec['calib'], IMAGE_WH)
    b = world.project_boxes(loc, rec['dim'], rot_y, rec['calib'], IMAGE_WH,
                            rotation=world.world_box_rotation(rec['yaw_g'], c2g))
    err = np.abs(a.bbox - b.bbox)[ok & a.visible & b.visible]
    assert err.size
    if exact:
      np.testing.assert_allclose(err, 0, atol=1e-6)
    else:
      assert 0 < np.median(err) < 5


@functools.lru_cache(maxsize=None)
def _projector():
  def f(loc_g, yaw_g, vel_g, dim, c2g, calib):
    loc, rot_y, _ = world.world_to_camera(loc_g, yaw_g, vel_g, c2g)
    rotation = world.world_box_rotation(yaw_g, c2g)
    return world.project_boxes(loc, dim, rot_y, calib, jnp.array(IMAGE_WH), rotation=rotation)
  return jax.jit(f)


def test_project_boxes_float32_jit(annotations):
  recs = annotations[:6]
  stack = lambda k: jnp.asarray(np.stack([r[k] for r in recs]), jnp.float32)
  p = _projector()(stack('loc_g'), stack('yaw_g'), stack('vel_g'), stack('dim'),
                   stack('c2g')[:, None], stack('calib')[:, None])
  assert p.center.dtype == jnp.float32
  for i, rec in enumerate(recs):
    c = rec['center']
    on_image = ((rec['depth'] > 0.5) & (c[:, 0] >= 0) & (c[:, 0] <= IMAGE_WH[0]) & (c[:, 1] >= 0)
                & (c[:, 1] <= IMAGE_WH[1]))
    inside = _inside(rec)
    np.testing.assert_allclose(np.asarray(p.center[i])[on_image], c[on_image], atol=0.05)
    np.testing.assert_allclose(np.asarray(p.depth[i]), rec['depth'], atol=1e-3)
    uv = rec['corners_uv'][inside]
    want = np.concatenate([uv.min(1), uv.max(1)], -1)
    np.testing.assert_allclose(np.asarray(p.bbox[i])[inside], want, atol=0.05)


def test_project_boxes_matches_frame_detections(annotations):
  """Near-plane straddling and clipping as file_detections' 2D boxes (rot_y path)."""
  seen = 0
  for rec in annotations:
    n = len(rec['loc_g'])
    results = []
    for i in range(n):
      q = Quaternion(axis=[0, 0, 1], angle=rec['yaw_g'][i])
      h, w, l = rec['dim'][i]
      results.append(dict(translation=list(rec['loc_g'][i]), size=[w, l, h],
                          rotation=list(q.elements), detection_name='car',
                          detection_score=1.0 - i / (2 * n)))
    dets = file.frame_detections(results, rec['calib'], rec['c2g'], np.eye(4),
                                            np.array(IMAGE_WH), k=n)
    loc, rot_y, _ = world.world_to_camera(rec['loc_g'], rec['yaw_g'], rec['vel_g'], rec['c2g'])
    p = world.project_boxes(loc, rec['dim'], rot_y, rec['calib'], IMAGE_WH, near=0.5)
    m = int(dets['valid'].sum())
    assert m == p.visible.sum()
    np.testing.assert_allclose(dets['bbox'][:m], p.bbox[p.visible], atol=1e-3)
    np.testing.assert_allclose(dets['center'][:m], p.center[p.visible], atol=1e-3)
    seen += m
  assert seen >= 100


def test_project_boxes_behind_and_straddling():
  calib = np.array([[1000.0, 0, 800, 0], [0, 1000, 450, 0], [0, 0, 1, 0]])
  loc = np.array([[0, 0, -5.0], [0, 0, 1.0], [0, 0, 20.0], [100, 0, 5]])
  dim = np.array([[1.5, 2, 4]] * 4)
  p = world.project_boxes(loc, dim, np.zeros(4), calib, IMAGE_WH)
  np.testing.assert_array_equal(p.in_front, [False, True, True, True])
  np.testing.assert_array_equal(p.visible, [False, True, True, False])
  assert np.isfinite(p.center).all()
  # Straddling the near plane: corners at z = 1 - 1 = 0 are dropped, z = 2 kept, clipped.
  np.testing.assert_allclose(p.bbox[1], [0, 75, 1600, 825])


# ----------------------------------------------------------------------------- BEV IoU
def _shapely_iou(ca, sa, ya, cb, sb, yb):
  from shapely.geometry import Polygon  # pylint: disable=g-import-not-at-top
  pa = Polygon(world.bev_corners(np.asarray(ca), np.float64(sa[0]), np.float64(sa[1]), ya))
  pb = Polygon(world.bev_corners(np.asarray(cb), np.float64(sb[0]), np.float64(sb[1]), yb))
  inter = pa.intersection(pb).area
  return inter / (pa.area + pb.area - inter)


def test_bev_iou_known_values():
  c0 = np.zeros(2)
  iou = lambda ca, sa, ya, cb, sb, yb: float(world.bev_iou(
      np.asarray(ca, np.float64), np.asarray(sa, np.float64), np.float64(ya),
      np.asarray(cb, np.float64), np.asarray(sb, np.float64), np.float64(yb)))
  assert iou(c0, [4, 2], 0.3, c0, [4, 2], 0.3) == pytest.approx(1.0, abs=1e-12)
  assert iou(c0, [4, 2], 0.3, [10, 0], [4, 2], 0.3) == 0.0
  assert iou(c0, [2, 2], 0.4, c0, [2, 2], 0.4 + math.pi / 2) == pytest.approx(1.0, abs=1e-9)
  # Axis-aligned 4x2 boxes offset by (1, 1): overlap 3 x 1 = 3, union 8 + 8 - 3 = 13.
  assert iou(c0, [4, 2], 0.0, [1, 1], [4, 2], 0.0) == pytest.approx(3 / 13, abs=1e-12)
  # A unit square and itself turned 45 degrees: the overlap is the regular octagon of
  # inradius 1/2, area 2 (sqrt(2) - 1); IoU = a / (2 - a).
  a = 2 * (math.sqrt(2) - 1)
  assert iou(c0, [1, 1], 0.0, c0, [1, 1], math.pi / 4) == pytest.approx(a / (2 - a), abs=1e-12)
  # Touching edges and a box inside another.
  assert iou(c0, [2, 2], 0.0, [2, 0], [2, 2], 0.0) == pytest.approx(0.0, abs=1e-12)
  assert iou(c0, [4, 4], 0.2, [0.5, 0], [1, 1], 1.0) == pytest.approx(1 / 16, abs=1e-12)


def test_bev_iou_matches_shapely_float32_jit():
  rng = np.random.default_rng(2)
  n = 400
  ca, cb = rng.uniform(-3, 3, (n, 2)), rng.uniform(-3, 3, (n, 2))
  sa, sb = rng.uniform(0.3, 5, (n, 2)), rng.uniform(0.3, 5, (n, 2))
  ya, yb = rng.uniform(-4, 4, n), rng.uniform(-4, 4, n)
  off = np.array([700.0, 1800.0])   # global-frame magnitudes in float32
  got = np.asarray(jax.jit(world.bev_iou)(*(jnp.asarray(x, jnp.float32) for x in
                                             (ca + off, sa, ya, cb + off, sb, yb))))
  want = np.array([_shapely_iou(ca[i], sa[i], ya[i], cb[i], sb[i], yb[i]) for i in range(n)])
  assert (want > 0).sum() > 100
  np.testing.assert_allclose(got, want, atol=1e-4)


# ----------------------------------------------------------------------------- merging
def _greedy_reference(pairs, score, valid):
  """Sequential greedy NMS (score descending, ties by lower index)."""
  order = sorted(range(len(score)), key=lambda i: (-score[i], i))
  keep = np.zeros(len(score), bool)
  for i in order:
    if valid[i] and not any(keep[j] and pairs[i, j] for j in range(len(score))):
      keep[i] = True
  return keep


def _pairs_reference(loc, dim, yaw, cls, cam, valid, rule, threshold, c2g=None):
  n = len(loc)
  out = np.zeros((n, n), bool)
  for i in range(n):
    for j in range(n):
      if i == j or not (valid[i] and valid[j]) or cls[i] != cls[j] or cam[i] == cam[j]:
        continue
      d = loc[i, :2] - loc[j, :2]
      if rule == 'center':
        out[i, j] = np.hypot(*d) < threshold
      elif rule == 'bev_iou':
        out[i, j] = _shapely_iou(loc[i, :2], dim[i, [2, 1]], yaw[i], loc[j, :2], dim[j, [2, 1]],
                                 yaw[j]) > threshold
      else:
        cov = []
        for k in (i, j):
          m = c2g[cam[k]]
          p = m[:3, :3].T @ (loc[k] - m[:3, 3])
          jac = (m[:3, :3] @ (p / max(p[2], 0.5)))[:2]
          cov.append(1.5 ** 2 * np.outer(jac, jac) + 0.5 ** 2 * np.eye(2))
        out[i, j] = d @ np.linalg.solve(cov[0] + cov[1], d) < threshold
  return out


@functools.lru_cache(maxsize=None)
def _merge_fn(rule: str, batched: bool = True):
  f = lambda l, d, y, c, s, cam, v, thr, m: world.merge_duplicates(
      l, d, y, c, s, cam, v, rule=rule, threshold=thr, cam_to_global_mat=m)
  return jax.jit(jax.vmap(f, in_axes=(0,) * 7 + (None, 0)) if batched else f)


def _level_cameras(n: int = 6, origin=(700.0, 1800.0, 1.6)):
  """Level cameras around one ego, yawed 0, 60, ... degrees, at the ego position."""
  mats = []
  for c in range(n):
    m = np.eye(4)
    yaw = 2 * math.pi * c / n
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    m[:3, :3] = np.stack([np.cross(fwd, [0, 0, 1.0]), [0, 0, -1.0], fwd], 1)
    m[:3, 3] = origin
    mats.append(m)
  return np.stack(mats)


def _hand_case(rows, n: int = 8):
  """rows of (x, y, cls, score, camera) from the ego at (700, 1800), padded to n: 4.5 x 1.9 m
  boxes with their length along global y."""
  loc, dim = np.zeros((n, 3), np.float32), np.ones((n, 3), np.float32)
  cls, score = np.zeros(n, np.int32), np.zeros(n, np.float32)
  cam, valid = np.zeros(n, np.int32), np.zeros(n, bool)
  for i, (x, y, c, s, k) in enumerate(rows):
    loc[i] = (700 + x, 1800 + y, 0.8)
    dim[i] = (1.6, 1.9, 4.5)
    cls[i], score[i], cam[i], valid[i] = c, s, k, True
  return loc, dim, np.full(n, math.pi / 2, np.float32), cls, score, cam, valid


@pytest.mark.parametrize('rule', ['ray', 'center', 'bev_iou'])
def test_merge_hand_cases(rule):
  car, ped = 0, types.DETECTION_CLASSES.index('pedestrian')
  cams = jnp.asarray(_level_cameras(), jnp.float32)
  cases = [
      # One car seen by two cameras 0.3 m apart: one kept, the higher score.
      ([(10, 10, car, 0.6, 0, ), (10.3, 10, car, 0.8, 1)], [False, True]),
      # Two cars side by side 3 m apart (across the ray) in two cameras: both kept.
      ([(0, 15, car, 0.9, 0), (3, 15, car, 0.8, 1)], [True, True]),
      # Same-camera duplicates are the detector NMS's business: both kept.
      ([(10, 10, car, 0.9, 2), (10.2, 10, car, 0.8, 2)], [True, True]),
      # Different classes: both kept.
      ([(10, 10, car, 0.9, 0), (10.2, 10, ped, 0.8, 1)], [True, True]),
      # Equal scores: the lower index wins.
      ([(10, 10, car, 0.7, 0), (10.2, 10, car, 0.7, 1)], [True, False]),
      # Chain A > B > C: A suppresses B, B would suppress C, C is far from A: C kept. For the
      # ray rule the steps run across the rays (1.2 m, inside its ~1.7 m reach there).
      ([(15.0, 0, car, 0.9, 0), (15.0, 1.2, car, 0.8, 1), (15.0, 2.4, car, 0.7, 5)],
       [True, False, True]),
  ]
  if rule == 'bev_iou':    # 4.5 m long cars along y: 2.5 m steps overlap, 5 m do not
    cases[-1] = ([(10.0, 0, car, 0.9, 0), (10.0, 2.5, car, 0.8, 1), (10.0, 5.0, car, 0.7, 2)],
                 [True, False, True])
  elif rule == 'center':   # car threshold 2.5 m
    cases[-1] = ([(10.0, 0, car, 0.9, 0), (12.0, 0, car, 0.8, 1), (14.0, 0, car, 0.7, 2)],
                 [True, False, True])
  batch = [_hand_case(rows) for rows, _ in cases]
  args = [jnp.asarray(np.stack(a)) for a in zip(*batch)]
  cams = jnp.broadcast_to(cams, (len(cases),) + cams.shape)
  keep = np.asarray(_merge_fn(rule)(*args, None, cams))
  for (rows, want), k in zip(cases, keep):
    np.testing.assert_array_equal(k[:len(rows)], want, err_msg=str(rows))
    assert not k[len(rows):].any()


def test_ray_rule_needs_cameras():
  with pytest.raises(ValueError, match='cam_to_global_mat'):
    world.merge_duplicates(*_hand_case([(0, 0, 0, 0.5, 0)]))


@pytest.mark.parametrize('rule,threshold', [('ray', 6.0), ('center', 2.0), ('bev_iou', 0.1)])
def test_merge_matches_sequential_greedy(rule, threshold):
  """Random crowded cases (many chains) against the NumPy pair relation + sequential loop."""
  rng = np.random.default_rng(3)
  b, n = 12, 24
  ego = np.array([700.0, 1800.0, 0.0])
  loc = ego + np.concatenate([rng.uniform(-6, 6, (b, n, 2)) + [8, 0], np.zeros((b, n, 1))], -1)
  dim = np.stack([np.full((b, n), 1.6), rng.uniform(1, 2.5, (b, n)), rng.uniform(1, 5, (b, n))],
                 -1)
  yaw = rng.uniform(-math.pi, math.pi, (b, n))
  cls = rng.integers(0, 2, (b, n)).astype(np.int32)
  score = np.round(rng.uniform(0, 1, (b, n)), 1)   # many ties
  cam = rng.integers(0, 3, (b, n)).astype(np.int32)
  valid = rng.uniform(size=(b, n)) < 0.9
  cams = _level_cameras(origin=ego)
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  keep = np.asarray(_merge_fn(rule)(f32(loc), f32(dim), f32(yaw), jnp.asarray(cls), f32(score),
                                    jnp.asarray(cam), jnp.asarray(valid), threshold,
                                    f32(np.broadcast_to(cams, (b,) + cams.shape))))
  merged = 0
  for i in range(b):
    pairs = _pairs_reference(loc[i], dim[i], yaw[i], cls[i], cam[i], valid[i], rule, threshold,
                             cams)
    want = _greedy_reference(pairs, score[i], valid[i])
    np.testing.assert_array_equal(keep[i], want, err_msg=f'case {i}')
    merged += valid[i].sum() - want.sum()
  assert merged > b   # the cases do merge


def test_greedy_suppress_long_chain():
  """A chain 0-1-2-...: the greedy result alternates (the parallel rounds follow the chain)."""
  n = 33
  pairs = np.zeros((n, n), bool)
  idx = np.arange(n - 1)
  pairs[idx, idx + 1] = pairs[idx + 1, idx] = True
  score = np.linspace(1, 0, n)
  keep = np.asarray(jax.jit(world.greedy_suppress)(pairs, jnp.asarray(score), jnp.ones(n, bool)))
  np.testing.assert_array_equal(keep, np.arange(n) % 2 == 0)


# ----------------------------------------------------------------------------- measurement
def scene_observations(nusc, seed: int = 0, center_m: float = 0.5, depth_m: float = 1.5):
  """Every camera's view of every annotation of scene-0916, as noisy detections.

  Each (sample, camera, annotation) that the devkit finds in the image (BoxVisibility.ANY) and
  that has a detection class is one detection: its camera-frame centre plus N(0, center_m^2)
  on each axis, then moved along its camera ray so that its depth changes by N(0, depth_m^2)
  (depth floored at 0.5 m), back in the global frame by camera_to_world with the true yaw and
  size; score uniform in [0, 1). The same annotation in two cameras is a true duplicate.
  Returns a dict of [S, MAX_OBS, ...] NumPy arrays (`inst`: the object's index within its
  sample, -1 padding; `true`: the annotation's global centre) and `c2g` [S, 6, 4, 4].
  """
  rng = np.random.default_rng(seed)
  s_n = len(nusc.sample)
  out = dict(loc=np.zeros((s_n, MAX_OBS, 3)), dim=np.ones((s_n, MAX_OBS, 3)),
             yaw=np.zeros((s_n, MAX_OBS)), cls=np.zeros((s_n, MAX_OBS), np.int32),
             score=np.zeros((s_n, MAX_OBS)), cam=np.zeros((s_n, MAX_OBS), np.int32),
             valid=np.zeros((s_n, MAX_OBS), bool), inst=np.full((s_n, MAX_OBS), -1),
             true=np.zeros((s_n, MAX_OBS, 3)), c2g=np.zeros((s_n, len(CAMERAS6), 4, 4)))
  for si, sample in enumerate(nusc.sample):
    insts, i = {}, 0
    for ci, cam in enumerate(CAMERAS6):
      _, _, _, _, c2g = _camera(nusc, sample, cam)
      out['c2g'][si, ci] = c2g
      _, boxes, _ = nusc.get_sample_data(sample['data'][cam], box_vis_level=BoxVisibility.ANY)
      for b in boxes:
        name = category_to_detection_name(b.name)
        if name is None:
          continue
        p = np.array(b.center) + rng.normal(0, center_m, 3)
        p *= max(p[2] + rng.normal(0, depth_m), 0.5) / p[2]
        rot_y = geometry.rot_y_from_rotation_matrix(b.rotation_matrix)
        loc_g, yaw_g, _ = world.camera_to_world(p, rot_y, np.zeros(3), c2g)
        ann = nusc.get('sample_annotation', b.token)
        out['loc'][si, i], out['yaw'][si, i] = loc_g, yaw_g
        out['dim'][si, i] = (b.wlh[2], b.wlh[0], b.wlh[1])
        out['cls'][si, i] = types.DETECTION_CLASSES.index(name)
        out['score'][si, i], out['cam'][si, i], out['valid'][si, i] = rng.uniform(), ci, True
        out['inst'][si, i] = insts.setdefault(ann['instance_token'], len(insts))
        out['true'][si, i] = ann['translation']
        i += 1
  return out


def merge_stats(obs, rule: str, threshold=None) -> dict:
  """Merging quality of one rule on scene_observations (pairs: different cameras, same class).

  dup_pairs_merged: fraction of true-duplicate pairs the rule calls one object;
  nearby_pairs_merged: the same for pairs of distinct objects whose true BEV centres are within
  NEARBY_M; after greedy merging, objects_merged: fraction of the objects seen by >= 2 cameras
  left with exactly one detection; objects_lost: fraction of the objects left with none (merged
  into another object); nearby_objects_lost: the same among objects in a nearby distinct pair.
  """
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  args = (f32(obs['loc']), f32(obs['dim']), f32(obs['yaw']), jnp.asarray(obs['cls']),
          jnp.asarray(obs['cam']), jnp.asarray(obs['valid']))
  pairs_fn = jax.jit(jax.vmap(lambda l, d, y, c, cam, v, m: world.duplicate_pairs(
      l, d, y, c, cam, v, rule=rule, threshold=threshold, cam_to_global_mat=m)))
  pairs = pairs_fn(*args, f32(obs['c2g']))
  keep = np.asarray(jax.vmap(world.greedy_suppress)(pairs, f32(obs['score']),
                                                     jnp.asarray(obs['valid'])))
  pairs = np.asarray(pairs)
  inst, cam, cls, valid = obs['inst'], obs['cam'], obs['cls'], obs['valid']
  cand = (valid[:, :, None] & valid[:, None, :] & (cls[:, :, None] == cls[:, None, :])
          & (cam[:, :, None] != cam[:, None, :]))
  same = inst[:, :, None] == inst[:, None, :]
  true_xy = obs['true'][..., :2]
  near = np.linalg.norm(true_xy[:, :, None] - true_xy[:, None, :], axis=-1) < NEARBY_M
  dup, nearby = cand & same, cand & ~same & near
  merged, lost, near_lost = [], [], []
  for si in range(len(inst)):
    near_inst = set(inst[si][np.nonzero(nearby[si])[0]])
    for k in np.unique(inst[si][valid[si]]):
      sel = valid[si] & (inst[si] == k)
      kept = keep[si][sel].sum()
      if len(set(cam[si][sel])) >= 2:
        merged.append(kept == 1)
      lost.append(kept == 0)
      if k in near_inst:
        near_lost.append(kept == 0)
  return dict(dup_pairs=int(dup.sum() // 2),
              dup_pairs_merged=float((pairs & dup).sum() / dup.sum()),
              nearby_pairs=int(nearby.sum() // 2),
              nearby_pairs_merged=float((pairs & nearby).sum() / nearby.sum()),
              multi_camera_objects=len(merged), objects_merged=float(np.mean(merged)),
              objects=len(lost), objects_lost=float(np.mean(lost)),
              nearby_objects=len(near_lost), nearby_objects_lost=float(np.mean(near_lost)))


def test_merge_rules_on_real_duplicates(real6_nusc):
  """The numbers quoted in world.duplicate_pairs' docstring (seed 0)."""
  obs = scene_observations(real6_nusc)
  assert obs['valid'].sum(1).max() < MAX_OBS
  stats = {rule: merge_stats(obs, rule) for rule in ('ray', 'center', 'bev_iou')}
  wide = merge_stats(obs, 'center', 5.0)
  print({k: {m: round(v, 4) for m, v in s.items()} for k, s in stats.items()}, wide)
  ray = stats['ray']
  assert ray['dup_pairs'] > 500 and ray['nearby_pairs'] > 1000
  # The default rule: >= 90% of the true duplicate pairs merge and >= 90% of the objects seen
  # by two cameras end as one detection; < 3% of all objects vanish into a neighbour (2.1%
  # measured, 1.8% to 2.3% over seeds 0-4) and < 8% of those with a same-class neighbour
  # within NEARBY_M seen by another camera (6.4%; 5.6% to 6.8%).
  assert ray['dup_pairs_merged'] >= 0.9 and ray['objects_merged'] >= 0.9
  assert ray['objects_lost'] < 0.03 and ray['nearby_objects_lost'] < 0.08
  # The isotropic rules: at their defaults they lose fewer objects but leave 35% to 50% of the
  # duplicates; a centre distance that merges about as many (5 m) loses more than twice as many.
  for rule in ('center', 'bev_iou'):
    assert stats[rule]['objects_merged'] < 0.7
    assert stats[rule]['objects_lost'] < ray['objects_lost']
  assert wide['objects_merged'] < ray['objects_merged']
  assert wide['objects_lost'] > 2 * ray['objects_lost']
