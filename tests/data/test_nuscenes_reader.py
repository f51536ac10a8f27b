"""The nuScenes reader against the devkit's own functions on the real fixture (scene-0916)."""

import json
import pathlib

import numpy as np
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.utils.data_classes import RadarPointCloud
from nuscenes.utils.geometry_utils import BoxVisibility
from nuscenes.utils.geometry_utils import points_in_box
from nuscenes.utils.geometry_utils import view_points
from pyquaternion import Quaternion
import pytest

from cftrack_jax.core import types
from cftrack_jax.data import nuscenes_reader as R

CAM = 'CAM_FRONT'
OPTS = R.ReaderOptions(radar_sweeps=3, max_pc_dist=60.0, max_pc=1000, max_objs=128,
                       occlusion_filter=False)


@pytest.fixture(scope='module')
def records(real_nusc):
  reader = R.Reader(real_nusc, OPTS)
  (seq,) = reader.sequences((CAM,))
  return list(reader.read_sequence(seq))


def _devkit_radar(nusc, sample):
  """The camera's radars aggregated by the devkit's own multisweep, camera frame [3,P]."""
  pts = []
  for chan in R.RADARS_FOR_CAMERA[CAM]:
    pc, _ = RadarPointCloud.from_file_multisweep(nusc, sample, chan, CAM, nsweeps=3)
    pts.append(pc.points[:3])
  pts = np.concatenate(pts, 1)
  sd = nusc.get('sample_data', sample['data'][CAM])
  k = np.array(nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])['camera_intrinsic'])
  uv = view_points(pts, k, normalize=True)
  keep = ((pts[2] <= 60) & (pts[2] > 0) & (uv[0] > 1) & (uv[0] < sd['width'] - 1)
          & (uv[1] > 1) & (uv[1] < sd['height'] - 1))
  return pts[:, keep]


def test_reads_every_sample_in_order(real_nusc, records):
  scene = real_nusc.scene[0]
  assert len(records) == scene['nbr_samples'] == 41
  assert [r.frame_index for r in records] == list(range(41))
  assert np.all(np.diff([r.timestamp for r in records]) > 0)
  r = records[0]
  assert r.sample_token == scene['first_sample_token'] and r.scene_name == 'scene-0916'
  assert r.calib.shape == (3, 4) and np.all(r.calib[:, 3] == 0)
  assert r.radar.shape == (1000, types.NUM_RADAR_FEATURES) and r.boxes.bbox.shape == (128, 4)
  sd = real_nusc.get('sample_data', real_nusc.get('sample', r.sample_token)['data'][CAM])
  cs = real_nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
  np.testing.assert_allclose(r.calib[:, :3], cs['camera_intrinsic'], rtol=1e-6)
  np.testing.assert_allclose(r.cam_to_ego[:3, :3], Quaternion(cs['rotation']).rotation_matrix)
  np.testing.assert_allclose(r.cam_to_ego[:3, 3], cs['translation'])


def test_radar_projects_into_image_and_matches_devkit_multisweep(real_nusc, records):
  total = 0
  for r in records:
    pts = r.radar[r.radar_mask]
    total += len(pts)
    assert np.all(~r.radar_mask[len(pts):]) and np.all(r.radar[len(pts):] == 0)
    f = types.RADAR_FIELD
    uv = pts[:, [f['u'], f['v']]]
    assert np.all((uv[:, 0] > 1) & (uv[:, 0] < 1599) & (uv[:, 1] > 1) & (uv[:, 1] < 899))
    assert np.all(np.diff(pts[:, f['z']]) >= 0) and np.all(pts[:, f['z']] <= 60)
    proj = r.calib[:, :3] @ pts[:, :3].T
    np.testing.assert_allclose((proj[:2] / proj[2]).T, uv, atol=1e-2)
    ref = _devkit_radar(real_nusc, real_nusc.get('sample', r.sample_token))
    assert ref.shape[1] == len(pts)
    np.testing.assert_allclose(np.sort(ref[2]), pts[:, 2], atol=1e-4)
    np.testing.assert_allclose(np.sort(ref[0]), np.sort(pts[:, 0]), atol=1e-4)
  assert total > 41 * 50   # plenty of points projected into the camera


def test_radar_velocity_rotated_into_camera(real_nusc, records):
  """vx, vz of the key sweep of RADAR_FRONT, rotated independently with pyquaternion."""
  r = records[10]
  sample = real_nusc.get('sample', r.sample_token)
  rsd = real_nusc.get('sample_data', sample['data']['RADAR_FRONT'])
  csd = real_nusc.get('sample_data', sample['data'][CAM])
  q = lambda rec: Quaternion(rec['rotation'])
  cam_cs = real_nusc.get('calibrated_sensor', csd['calibrated_sensor_token'])
  cam_pose = real_nusc.get('ego_pose', csd['ego_pose_token'])
  rad_cs = real_nusc.get('calibrated_sensor', rsd['calibrated_sensor_token'])
  rad_pose = real_nusc.get('ego_pose', rsd['ego_pose_token'])
  rot = q(cam_cs).inverse * q(cam_pose).inverse * q(rad_pose) * q(rad_cs)
  pc = RadarPointCloud.from_file(f'{real_nusc.dataroot}/{rsd["filename"]}')
  pc.remove_close(1.0)
  matched = 0
  f = types.RADAR_FIELD
  for p in pc.points.T:
    glob = q(rad_pose).rotate(q(rad_cs).rotate(p[:3]) + rad_cs['translation'])
    glob = glob + rad_pose['translation']
    ego = q(cam_pose).inverse.rotate(glob - cam_pose['translation'])
    xyz = q(cam_cs).inverse.rotate(ego - cam_cs['translation'])
    d = np.abs(r.radar[:, :3] - xyz).max(1)
    if d.min() < 1e-3:
      v = rot.rotate([p[8], p[9], 0.0])
      np.testing.assert_allclose(r.radar[d.argmin(), [f['vx'], f['vz']]], [v[0], v[2]],
                                 atol=1e-4)
      matched += 1
  assert matched >= 10


def test_boxes_agree_with_devkit_get_sample_data(real_nusc, records):
  checked = 0
  for r in records[1::8]:
    sample = real_nusc.get('sample', r.sample_token)
    _, boxes, k = real_nusc.get_sample_data(sample['data'][CAM], box_vis_level=BoxVisibility.ANY)
    boxes = [b for b in boxes if category_to_detection_name(b.name) is not None]
    m = r.boxes.mask
    assert m.sum() == len(boxes)
    checked += len(boxes)
    csd = real_nusc.get('sample_data', sample['data'][CAM])
    cs = real_nusc.get('calibrated_sensor', csd['calibrated_sensor_token'])
    pose = real_nusc.get('ego_pose', csd['ego_pose_token'])
    cam_from_global = (Quaternion(cs['rotation']).inverse * Quaternion(pose['rotation']).inverse)
    for b in boxes:
      i = int(np.argmin(np.abs(r.boxes.location - b.center).sum(1) + 1e9 * ~m))
      np.testing.assert_allclose(r.boxes.location[i], b.center, atol=1e-4)
      np.testing.assert_allclose(r.boxes.dim[i], [b.wlh[2], b.wlh[0], b.wlh[1]], atol=1e-5)
      v = b.orientation.rotate([1.0, 0.0, 0.0])
      assert abs(np.cos(r.boxes.rot_y[i]) - np.cos(-np.arctan2(v[2], v[0]))) < 1e-5
      assert abs(np.sin(r.boxes.rot_y[i]) - np.sin(-np.arctan2(v[2], v[0]))) < 1e-5
      c = k @ b.center
      np.testing.assert_allclose(r.boxes.center[i], c[:2] / c[2], atol=1e-2)
      corners = b.corners()
      corners = corners[:, corners[2] > 0]
      uv = k @ corners
      uv = uv[:2] / uv[2]
      want = [max(uv[0].min(), 0), max(uv[1].min(), 0), min(uv[0].max(), 1600),
              min(uv[1].max(), 900)]
      np.testing.assert_allclose(r.boxes.bbox[i], want, atol=1e-2)
      ann = real_nusc.get('sample_annotation', b.token)
      assert types.DETECTION_CLASSES[r.boxes.cls[i]] == category_to_detection_name(b.name)
      vel = real_nusc.box_velocity(b.token)
      if np.isnan(vel).any():
        assert not r.boxes.velocity_mask[i]
      else:
        assert r.boxes.velocity_mask[i]
        np.testing.assert_allclose(r.boxes.velocity[i], cam_from_global.rotate(vel), atol=1e-4)
      # alpha at the amodal centre (where decoding turns it back into rot_y)
      alpha = r.boxes.rot_y[i] - np.arctan2(c[0] / c[2] - k[0, 2], k[0, 0])
      assert abs(np.sin(alpha - r.boxes.alpha[i])) < 1e-4 and np.cos(alpha - r.boxes.alpha[i]) > 0
      att = [real_nusc.get('attribute', t)['name'] for t in ann['attribute_tokens']]
      assert r.boxes.attribute[i] == (types.ATTRIBUTES.index(att[0]) if att else -1)
      assert r.boxes.num_pts[i] == ann['num_lidar_pts'] + ann['num_radar_pts']
  assert checked > 30
  assert np.all(r.boxes.num_pts[~r.boxes.mask] == -1)


def test_read_boxes_is_read_without_the_sensors(real_nusc, records):
  reader = R.Reader(real_nusc, OPTS)
  for r in records[::20]:
    boxes, stats = reader.read_boxes(r.sample_token, CAM, r.scene_name)
    for name in R.BOX_LAYOUT:
      np.testing.assert_array_equal(getattr(boxes, name), getattr(r.boxes, name), err_msg=name)
    assert stats == {k: r.stats[k] for k in ('occluded', 'truncated_boxes')}
  # Zero-point annotations exist in the view (the devkit does not evaluate them).
  assert any(((x.boxes.num_pts == 0) & x.boxes.mask).any() for x in records)


def test_cache_keeps_the_boxes_and_rebuilds_an_older_format(real_nusc, real_root, records,
                                                            tmp_path):
  from cftrack_jax.data import convert  # pylint: disable=g-import-not-at-top
  r = records[5]
  back = convert.from_arrays(convert.record_arrays(r, np.zeros(4, np.uint8)))['boxes']
  for name in R.BOX_LAYOUT:
    np.testing.assert_array_equal(getattr(back, name), getattr(r.boxes, name), err_msg=name)
  data = dict(radar_sweeps=1, max_pc_dist=60.0, max_pc=8, pc_z_offset=0.0, max_objs=64)
  scene = real_nusc.scene[0]['name']
  convert.convert(str(real_root), 'v1.0-mini', tmp_path, (CAM,), data, progress=False,
                  nusc=real_nusc, scene_names=[scene])
  meta = tmp_path / convert.META
  old = dict(json.loads(meta.read_text()), format=convert.CACHE_FORMAT - 1)
  meta.write_text(json.dumps(old))
  with pytest.raises(R.DataError, match='run `cftrack convert` again'):
    convert.read_index(tmp_path)
  (tmp_path / 'notes.txt').write_text('not the cache\'s')
  stats = convert.convert(str(real_root), 'v1.0-mini', tmp_path, (CAM,), data, progress=False,
                          nusc=real_nusc, scene_names=[scene])
  assert stats['samples_written'] == 41 and stats['old_format_files_removed'] == 43
  assert json.loads(meta.read_text())['format'] == convert.CACHE_FORMAT
  assert (tmp_path / 'notes.txt').exists()
  (seq,) = convert.read_index(tmp_path)
  rec = convert.load_record(pathlib.Path(seq['dir']) / seq['frames'][0]['file'])
  assert rec['boxes'].num_pts.shape == (64,)


def test_track_ids_follow_instances(real_nusc, records):
  seen = {}
  for r in records:
    sample = real_nusc.get('sample', r.sample_token)
    _, boxes, _ = real_nusc.get_sample_data(sample['data'][CAM], box_vis_level=BoxVisibility.ANY)
    by_loc = {tuple(np.round(b.center, 3)): real_nusc.get('sample_annotation', b.token)
              ['instance_token'] for b in boxes}
    for loc, tid in zip(r.boxes.location[r.boxes.mask], r.boxes.track_id[r.boxes.mask]):
      inst = by_loc[tuple(np.round(loc.astype(np.float64), 3))]
      assert seen.setdefault(inst, tid) == tid
  assert len(set(seen.values())) == len(seen) > 10


def _inside_ours(points, loc, dim, rot_y, factor):
  """Points [P,3] inside a camera-frame box (h, w, l, yaw about y), written from the convention."""
  c, s = np.cos(rot_y), np.sin(rot_y)
  rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
  local = (points - loc) @ rot              # rot.T @ (p - loc), row vectors
  h, w, l = dim * factor
  return (np.abs(local[:, 0]) <= l / 2) & (np.abs(local[:, 1]) <= h / 2) & (
      np.abs(local[:, 2]) <= w / 2)


def test_fraction_of_radar_points_in_boxes_agrees_with_devkit(real_nusc, records):
  ours_in = devkit_in = ours_n = devkit_n = 0
  for r in records:
    sample = real_nusc.get('sample', r.sample_token)
    pts = _devkit_radar(real_nusc, sample)
    _, boxes, _ = real_nusc.get_sample_data(sample['data'][CAM], box_vis_level=BoxVisibility.ANY)
    boxes = [b for b in boxes if category_to_detection_name(b.name) is not None]
    hit = np.zeros(pts.shape[1], bool)
    for b in boxes:
      hit |= points_in_box(b, pts, wlh_factor=1.1)
    devkit_in += hit.sum()
    devkit_n += pts.shape[1]
    mine = r.radar[r.radar_mask, :3].astype(np.float64)
    hit = np.zeros(len(mine), bool)
    for loc, dim, ry in zip(r.boxes.location[r.boxes.mask], r.boxes.dim[r.boxes.mask],
                            r.boxes.rot_y[r.boxes.mask]):
      hit |= _inside_ours(mine, loc, dim, ry, 1.1)
    ours_in += hit.sum()
    ours_n += len(mine)
  assert ours_n == devkit_n and devkit_in > 20
  assert abs(ours_in / ours_n - devkit_in / devkit_n) < 0.1 * devkit_in / devkit_n


def test_occlusion_filter_hand_case():
  bbox = np.array([[0, 0, 100, 100], [10, 10, 50, 50], [10, 10, 50, 50], [0, 0, 100, 100.]])
  depth = np.array([10.0, 20.0, 11.0, 30.0])
  dim = np.array([[1.5, 2, 4]] * 4)
  # box 1 is inside box 0 and far behind it; box 2 is inside but not far enough; box 3 is not
  # strictly inside anything (equal to box 0).
  np.testing.assert_array_equal(R.occluded(bbox, depth, dim), [False, True, False, False])


def test_occlusion_filter_option(real_nusc, records):
  reader = R.Reader(real_nusc, R.ReaderOptions(occlusion_filter=True))
  for r in records[::10]:
    filtered = reader.read(r.sample_token, CAM, r.scene_name, r.frame_index)
    m = r.boxes.mask
    hidden = R.occluded(r.boxes.bbox[m], r.boxes.depth[m], r.boxes.dim[m])
    assert filtered.stats['occluded'] == hidden.sum()
    np.testing.assert_array_equal(filtered.boxes.track_id[filtered.boxes.mask],
                                  r.boxes.track_id[m][~hidden])


def test_synthetic_world_through_the_same_reader(synth_nusc):
  """The synthetic world reads like the real one: radar as the devkit aggregates it, boxes as
  get_sample_data gives them, and its radar returns sit on the annotated objects."""
  reader = R.Reader(synth_nusc, OPTS)
  seqs = reader.sequences((CAM,))
  assert [len(s.sample_tokens) for s in seqs] == [sc['nbr_samples'] for sc in synth_nusc.scene]
  assert len(seqs) == 4 and len({len(s.sample_tokens) for s in seqs}) > 1   # unequal lengths
  ours_in = ours_n = devkit_in = 0
  for seq in seqs[:2]:
    for r in reader.read_sequence(seq):
      sample = synth_nusc.get('sample', r.sample_token)
      pts = _devkit_radar(synth_nusc, sample)
      assert pts.shape[1] == r.radar_mask.sum()
      _, boxes, _ = synth_nusc.get_sample_data(sample['data'][CAM],
                                               box_vis_level=BoxVisibility.ANY)
      boxes = [b for b in boxes if category_to_detection_name(b.name) is not None]
      assert r.boxes.mask.sum() == len(boxes)
      hit = np.zeros(pts.shape[1], bool)
      for b in boxes:
        hit |= points_in_box(b, pts, wlh_factor=1.1)
      devkit_in += hit.sum()
      mine = r.radar[r.radar_mask, :3].astype(np.float64)
      hit = np.zeros(len(mine), bool)
      for loc, dim, ry in zip(r.boxes.location[r.boxes.mask], r.boxes.dim[r.boxes.mask],
                              r.boxes.rot_y[r.boxes.mask]):
        hit |= _inside_ours(mine, loc, dim, ry, 1.1)
      ours_in += hit.sum()
      ours_n += len(mine)
  assert ours_n > 100 and devkit_in > 10
  assert abs(ours_in - devkit_in) <= 0.05 * devkit_in + 2
