"""`cftrack synth`: a synthetic world written as a real nuScenes dataset (v1.0-mini layout).

The world (synth_world.py): flat ground, a main road with straights and gentle curves (two lanes
each way), a side road at a junction, parking strips and sidewalks. The ego drives the right
lane at a constant speed. Agents of all 10 detection classes follow paths with closed-form speed
profiles: a lead car; identical twin cars side by side; cars and motorcycles overtaking from
behind; oncoming cars, motorcycles, a bus and a truck towing a trailer; a car turning off into
the side road and one turning in from it; a bus braking to a stop; pedestrians crossing both
roads, walking in a same-coloured group and standing; cyclists in both directions and parked
cycles; parked rows of (often identically coloured) cars with a truck and a trailer; a works zone
of cones, barriers and a slow construction vehicle. Unannotated scenery: poles (which are also the
radar's roadside reflectors) and buildings behind the sidewalks. Agents do not react to each other.
Deliberately hard for association: identical neighbours, crossings at different depths,
occlusions, objects entering and leaving the view.

Cameras (synth_render.py): real nuScenes CAM_FRONT intrinsics and mounting (others with
nuScenes-like yaw offsets), 1600x900 JPEGs of a textured ground, sky, fog and shaded, decorated
boxes drawn far to near with near-plane clipping, per-scene lighting, noise and compression.
Radars (synth_radar.py): the five nuScenes radars at their real mountings, about 13 Hz each with
its own phase; the key-frame sweep is the one nearest each sample, the sweeps in between are
non-key sample_data under sweeps/ chained per sensor; returns from the visible faces of objects
with radial (compensated and raw) velocities, misses, clutter and ghosts, all 18 PCD fields.

Annotations are the agents within 75 m of the ego at each 2 Hz key frame: exact centres, sizes,
yaws, attributes from the motion; visibility from the fraction of the object's projection left
unoccluded in the written cameras; num_lidar_pts from its visible pixels (a 32-beam lidar's
angular density) and num_radar_pts from the key-frame radar returns that pass the devkit's
default filters, both 0 for objects that no written camera sees, so the devkit's evaluation
(which drops boxes with no points) scores only what the cameras could detect. Key-frame
cameras and LIDAR_TOP share the sample's timestamp; LIDAR_TOP files are a few hundred ground
points (the devkit's evaluation reads the LIDAR_TOP ego pose). Everything is a deterministic
function of the seed (and the preset); `synth_world.build_world(i, samples, seed, preset)`
rebuilds scene i's ground truth.

`--preset demo` writes the demo's easier world instead (synth_world.PRESETS['demo']): only the
agents that stay within 40 m ahead of the ego, half-empty parking strips, spaced cones and
barriers, a slower ego, and a radar whose returns sit on more objects (every class at least as
reflective as a car's 0.8, twice the returns) with a third of the roadside clutter, a third of
the ghosts and a third of the multipath behind nearer objects. The default world is unchanged.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
import time

import cv2
import numpy as np

from cftrack_jax.data.synth import radar as sr
from cftrack_jax.data.synth import render as rd
from cftrack_jax.data.synth import world as sw

VERSION = 'v1.0-mini'
KEY_DT_US = 500_000  # key frames at 2 Hz
RADAR_PERIOD_US = 76_923  # about 13 Hz
ANNOTATION_RANGE = 75.0
LIDAR_PIXELS_PER_POINT = 217.0  # (1.33 deg x 0.33 deg) lidar cell / (1 / f^2) pixel solid angle
MINI_TRAIN = ('scene-0061', 'scene-0553', 'scene-0655', 'scene-0757', 'scene-0796', 'scene-1077',
              'scene-1094', 'scene-1100')
MINI_VAL = ('scene-0103', 'scene-0916')
RADARS = ('RADAR_FRONT', 'RADAR_FRONT_LEFT', 'RADAR_FRONT_RIGHT', 'RADAR_BACK_LEFT',
          'RADAR_BACK_RIGHT')
CAMERAS = ('CAM_FRONT', 'CAM_FRONT_LEFT', 'CAM_FRONT_RIGHT', 'CAM_BACK_LEFT', 'CAM_BACK_RIGHT',
           'CAM_BACK')
TABLES = ('attribute', 'calibrated_sensor', 'category', 'ego_pose', 'instance', 'log', 'map',
          'sample', 'sample_annotation', 'sample_data', 'scene', 'sensor', 'visibility')

# Mountings of nuScenes' vehicle n015 (calibrated_sensor.json of scene-0916): translation [3]
# in the ego frame, rotation (w, x, y, z), camera intrinsics.
_CAM_FRONT = dict(
    translation=[1.70079118954, 0.0159456324149, 1.51095763913],
    rotation=[0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755],
    camera_intrinsic=[[1266.417203046554, 0.0, 816.2670197447984],
                      [0.0, 1266.417203046554, 491.50706579294757], [0.0, 0.0, 1.0]])
_LIDAR = dict(
    translation=[0.943713, 0.0, 1.84023],
    rotation=[0.7077955119163518, -0.006492242056004365, 0.010646214713995808,
              -0.7063073142877817])
_RADAR = {
    'RADAR_FRONT': ([3.412, 0.0, 0.5], [0.9999984769132877, 0.0, 0.0, 0.0017453283658983088]),
    'RADAR_FRONT_LEFT': ([2.422, 0.8, 0.78], [0.7171539204983457, 0.0, 0.0, 0.6969148113750004]),
    'RADAR_FRONT_RIGHT': ([2.422, -0.8, 0.77],
                          [0.7010337393110511, 0.0, 0.0, -0.7131281065471795]),
    'RADAR_BACK_LEFT': ([-0.562, 0.628, 0.53], [0.04876260733128922, 0.0, 0.0, 0.9988103964848657]),
    'RADAR_BACK_RIGHT': ([-0.562, -0.618, 0.53],
                         [0.0339401344459428, 0.0, 0.0, -0.9994238676726663]),
}
# Other cameras: CAM_FRONT's optics and tilt turned about the ego's z axis (degrees), nuScenes-like
# positions; CAM_BACK has the shorter focal length (wider view) of nuScenes' rear camera.
_CAM_OTHERS = {'CAM_FRONT_LEFT': (55.0, [1.52, 0.49, 1.51], 1.0),
               'CAM_FRONT_RIGHT': (-55.0, [1.55, -0.49, 1.50], 1.0),
               'CAM_BACK_LEFT': (110.0, [1.04, 0.48, 1.56], 1.0),
               'CAM_BACK_RIGHT': (-110.0, [1.05, -0.48, 1.56], 1.0),
               'CAM_BACK': (180.0, [0.03, 0.0, 1.57], 0.64)}
# nuScenes' category indices (as in its lidarseg tables).
_CATEGORY_INDEX = {
    'vehicle.car': 17, 'vehicle.truck': 23, 'vehicle.bus.rigid': 16, 'vehicle.trailer': 22,
    'vehicle.construction': 18, 'human.pedestrian.adult': 2, 'vehicle.motorcycle': 21,
    'vehicle.bicycle': 14, 'movable_object.trafficcone': 12, 'movable_object.barrier': 9}
_ATTRIBUTES = {
    'vehicle.moving': 'Vehicle is moving.',
    'vehicle.stopped': 'Vehicle with a driver is stationary but about to move.',
    'vehicle.parked': 'Vehicle is stationary with no intent to move.',
    'cycle.with_rider': 'A rider is on the cycle.',
    'cycle.without_rider': 'No rider on the cycle.',
    'pedestrian.sitting_lying_down': 'The pedestrian sits or lies.',
    'pedestrian.standing': 'The pedestrian stands.',
    'pedestrian.moving': 'The pedestrian walks.'}
_VISIBILITY = (('1', 0, 40), ('2', 40, 60), ('3', 60, 80), ('4', 80, 100))  # token, % range
_LOCATIONS = ('singapore-onenorth', 'boston-seaport', 'singapore-queenstown',
              'singapore-hollandvillage')


def _quat(yaw: float) -> list[float]:
  return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def _qmul(a, b):
  w1, x1, y1, z1 = a
  w2, x2, y2, z2 = b
  return [w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
          w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2]


def camera_calibration(channel: str) -> dict:
  """calibrated_sensor fields (translation, rotation, camera_intrinsic) of a camera channel."""
  if channel == 'CAM_FRONT':
    return dict(_CAM_FRONT)
  if channel not in _CAM_OTHERS:
    raise ValueError(f'--cameras: unknown camera channel {channel!r}; '
                     f'choose from {", ".join(CAMERAS)}')
  yaw, t, fscale = _CAM_OTHERS[channel]
  k = np.array(_CAM_FRONT['camera_intrinsic'])
  k[0, 0] *= fscale
  k[1, 1] *= fscale
  rot = _qmul(_quat(np.deg2rad(yaw)), _CAM_FRONT['rotation'])
  return dict(translation=t, rotation=rot, camera_intrinsic=k.tolist())


def scene_names(n: int) -> list[str]:
  """Names for n >= 2 scenes: from mini_val one scene for n < 4 and both for n >= 4 (about 20%
  of 10), the rest from mini_train.

  Beyond 10 scenes the names continue at scene-2000, which no devkit split selects (nuScenes
  scene numbers end at 1110), so those scenes are only reachable by name.
  """
  if n < 2:
    raise ValueError(f'--scenes: need at least 2 scenes so that mini_train and mini_val are '
                     f'both non-empty, got {n}')
  n_val = 1 if n < 4 else len(MINI_VAL)
  n_train = min(n - n_val, len(MINI_TRAIN))
  names = list(MINI_TRAIN[:n_train]) + list(MINI_VAL[:n_val])
  return names + [f'scene-{k:04d}' for k in range(2000, 2000 + n - len(names))]


def scene_lengths(n: int, samples_per_scene: int, spread: int = 1) -> list[int]:
  """Key frames of each of n scenes: samples_per_scene + (i mod (2 spread + 1)) - spread.

  Real nuScenes scenes differ by a few key frames (39 to 41 in trainval); with spread 1 scene i
  has samples_per_scene - 1, + 0, + 1, - 1, ... key frames, so that any two consecutive scenes
  (the two mini_val scenes among them) differ in length. spread 0: all equal.
  """
  if spread < 0:
    raise ValueError(f'--length-spread: must be >= 0, got {spread}')
  if samples_per_scene - spread < 2:
    raise ValueError(f'--samples-per-scene: need at least 2 key frames per scene, got '
                     f'{samples_per_scene} - {spread} (--length-spread)')
  return [samples_per_scene + i % (2 * spread + 1) - spread for i in range(n)]


class Tokens:
  """Deterministic 32-hex tokens: md5 of the seed and a key, e.g. ('instance', scene, agent)."""

  def __init__(self, seed: int):
    self.seed = seed

  def __call__(self, *key) -> str:
    return hashlib.md5(repr((self.seed,) + key).encode()).hexdigest()


def _lidar_points(rng) -> np.ndarray:
  """A few hundred ground returns in the LIDAR_TOP frame: float32 [N,5] (x, y, z, intensity,
  ring); the sensor is 1.84 m above the ground."""
  rings = np.arange(12)
  r, a = np.meshgrid(3.0 + 2.2 * rings, np.linspace(-np.pi, np.pi, 40, endpoint=False),
                     indexing='ij')
  r = r + rng.normal(0, 0.05, r.shape)
  pts = np.stack([r * np.cos(a), r * np.sin(a), np.full_like(r, -1.84),
                  rng.uniform(1, 30, r.shape), np.broadcast_to(rings[:, None], r.shape)], -1)
  return pts.reshape(-1, 5).astype(np.float32)


def _attribute(world: sw.World, i: int, speed: float) -> str | None:
  name = sw.CLASS_NAMES[world.cls[i]]
  if name in ('traffic_cone', 'barrier'):
    return None
  if name == 'pedestrian':
    return 'pedestrian.moving' if speed > 0.3 else 'pedestrian.standing'
  if name in ('bicycle', 'motorcycle'):
    return 'cycle.with_rider' if world.rider[i] else 'cycle.without_rider'
  if speed > 0.3:
    return 'vehicle.moving'
  return 'vehicle.parked' if world.parked[i] else 'vehicle.stopped'


def _chain(records):
  """Links records (in order) through their prev / next tokens."""
  for a, b in zip(records[:-1], records[1:]):
    a['next'], b['prev'] = b['token'], a['token']


def _map_mask(world: sw.World, res: float = 1.0) -> np.ndarray:
  """A small drivable-area mask of the scene (uint8, 255 = road), `res` metres per pixel."""
  lines = (world.road[:, :2], world.side)
  pts = np.concatenate(lines)
  lo = pts.min(0) - 20
  size = np.ceil((pts.max(0) + 20 - lo) / res).astype(int)
  mask = np.zeros((size[1], size[0]), np.uint8)
  for line in lines:
    poly = np.round((line - lo) / res).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(mask, [poly], False, 255, thickness=max(1, int(2 * sw.ROAD_HALF / res)))
  return np.ascontiguousarray(mask[::-1])


def write_dataset(out, scenes: int = 10, samples_per_scene: int = 20, cameras=('CAM_FRONT',),
                  seed: int = 0, length_spread: int = 1, preset: str = 'default') -> pathlib.Path:
  """Writes the synthetic world as a nuScenes dataset under `out` and returns its path.

  Args:
    out: dataset root; gets v1.0-mini/*.json, samples/, sweeps/, maps/.
    scenes: number of scenes (>= 2; named from the devkit's mini_train / mini_val).
    samples_per_scene: key frames per scene, 2 Hz, before the spread (see scene_lengths).
    cameras: camera channels to render (CAM_FRONT, CAM_FRONT_LEFT, ..., CAM_BACK).
    seed: everything (world, images, radar, tokens) is a deterministic function of it.
    length_spread: scenes differ in length by up to this many key frames (0: all equal).
    preset: 'default' (the world described above) or 'demo' (synth_world.PRESETS: objects
      within 40 m ahead, sparser parking and works, a radar that sees more with less clutter).
  """
  return _Writer(out, cameras, seed, preset).write(scenes, samples_per_scene, length_spread)


def write_custom_split(root, name: str) -> int:
  """Every scene of the dataset at `root` as the custom split `name` of root/v1.0-mini/
  splits.json (the devkit's custom splits: `cftrack track/eval --split NAME`, beyond the 10
  scenes that mini_train and mini_val name); returns the number of samples."""
  tables = pathlib.Path(root) / VERSION
  scenes = json.loads((tables / 'scene.json').read_text())
  (tables / 'splits.json').write_text(json.dumps({name: [s['name'] for s in scenes]}) + '\n')
  return sum(s['nbr_samples'] for s in scenes)


class _Writer:
  """Accumulates the 13 tables while writing the sensor files of each scene."""

  def __init__(self, out, cameras, seed: int, preset: str = 'default'):
    self.out, self.seed, self.tok = pathlib.Path(out), seed, Tokens(seed)
    self.preset = sw.get_preset(preset).name
    self.cameras = tuple(cameras)
    if not self.cameras:
      raise ValueError('--cameras: need at least one camera channel')
    cam_cal = {c: camera_calibration(c) for c in self.cameras}
    tok = self.tok
    t = self.tables = {k: [] for k in TABLES}
    t['attribute'] = [dict(token=tok('attribute', n), name=n, description=d)
                      for n, d in _ATTRIBUTES.items()]
    t['visibility'] = [dict(token=v, level=f'v{lo}-{hi}',
                            description=f'visibility of whole object is between {lo} and {hi}%')
                       for v, lo, hi in _VISIBILITY]
    t['category'] = [dict(token=tok('category', c.category), name=c.category,
                          description=f'Synthetic {c.category}.', index=_CATEGORY_INDEX[c.category])
                     for c in sw.CLASSES.values()]
    self.attr_token = {a['name']: a['token'] for a in t['attribute']}
    self.cat_token = {c['name']: c['token'] for c in t['category']}
    self.calib = {}
    for ch in self.cameras + ('LIDAR_TOP',) + RADARS:
      modality = 'camera' if ch.startswith('CAM') else 'lidar' if ch == 'LIDAR_TOP' else 'radar'
      t['sensor'].append(dict(token=tok('sensor', ch), channel=ch, modality=modality))
      if modality == 'camera':
        rec = cam_cal[ch]
      elif modality == 'lidar':
        rec = dict(_LIDAR, camera_intrinsic=[])
      else:
        rec = dict(translation=_RADAR[ch][0], rotation=_RADAR[ch][1], camera_intrinsic=[])
      self.calib[ch] = dict(token=tok('calibrated_sensor', ch), sensor_token=tok('sensor', ch),
                            **rec)
      t['calibrated_sensor'].append(self.calib[ch])
    self.cams = [rd.camera_from_record(c, self.calib[c]) for c in self.cameras]
    self.radars = [sr.Radar(ch, 2 * np.arctan2(self.calib[ch]['rotation'][3],
                                               self.calib[ch]['rotation'][0]),
                            np.array(self.calib[ch]['translation'])) for ch in RADARS]
    self.stats = dict(samples=0, annotations=0, radar_points=0, radar_kept=0, sweeps=0)

  def write(self, scenes: int, samples_per_scene: int, length_spread: int = 1) -> pathlib.Path:
    lengths = scene_lengths(scenes, samples_per_scene, length_spread)
    self.names = scene_names(scenes)
    folders = ([VERSION, 'maps'] + [f'samples/{c}' for c in self.cameras + ('LIDAR_TOP',) + RADARS]
               + [f'sweeps/{c}' for c in RADARS])
    for d in folders:
      (self.out / d).mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(self.names):
      self._scene(i, name, lengths[i])
    for table, rows in self.tables.items():
      (self.out / VERSION / f'{table}.json').write_text(json.dumps(rows, indent=0))
    return self.out

  def _sample_data(self, channel, key, ts, ego_pose, sample_token, filename, key_frame,
                   fileformat, width=0, height=0):
    """Adds a sample_data record and its ego_pose (same token, as in nuScenes)."""
    token = self.tok('sample_data', channel, *key)
    xy, yaw = ego_pose
    self.tables['ego_pose'].append(dict(token=token, timestamp=int(ts), rotation=_quat(yaw),
                                        translation=[float(xy[0]), float(xy[1]), 0.0]))
    rec = dict(token=token, sample_token=sample_token, ego_pose_token=token,
               calibrated_sensor_token=self.calib[channel]['token'], timestamp=int(ts),
               fileformat=fileformat, is_key_frame=key_frame, height=height, width=width,
               filename=filename, prev='', next='')
    self.tables['sample_data'].append(rec)
    return rec

  def _scene(self, i: int, name: str, n_samples: int):
    tok, tables, out = self.tok, self.tables, self.out
    world = sw.build_world(i, n_samples, self.seed, self.preset)
    rng = np.random.default_rng([self.seed, i, 23])
    logfile = f'synth-{self.seed}-{i:03d}'
    t0_us = 1_530_000_000_000_000 + (self.seed % 1000) * 10_000_000_000 + i * 100_000_000
    log_token, map_token, scene_token = tok('log', i), tok('map', i), tok('scene', i)
    tables['log'].append(dict(token=log_token, logfile=logfile, vehicle='synth',
                              date_captured='2018-07-26', location=_LOCATIONS[i % len(_LOCATIONS)]))
    tables['map'].append(dict(category='semantic_prior', token=map_token,
                              filename=f'maps/{map_token}.png', log_tokens=[log_token]))
    cv2.imwrite(str(out / 'maps' / f'{map_token}.png'), _map_mask(world))
    samples = [tok('sample', i, k) for k in range(n_samples)]
    key_us = [t0_us + k * KEY_DT_US for k in range(n_samples)]
    for k, st in enumerate(samples):
      tables['sample'].append(dict(token=st, timestamp=key_us[k], scene_token=scene_token,
                                   prev=samples[k - 1] if k else '',
                                   next=samples[k + 1] if k + 1 < n_samples else ''))
    tables['scene'].append(dict(
        token=scene_token, log_token=log_token, nbr_samples=n_samples,
        first_sample_token=samples[0], last_sample_token=samples[-1], name=name,
        description=f'Synthetic road scene {i} (seed {self.seed}): traffic, turning cars, '
                    'crossing pedestrians, cyclists, parked rows, road works'))

    def ego(ts):
      xy, yaw, _, _ = world.ego_at((ts - t0_us) * 1e-6)
      return xy, yaw

    # Cameras and LIDAR_TOP at the key frames.
    renderer = rd.Renderer(world, self.cams, self.seed, i)
    visible = np.zeros((n_samples, world.num_agents))
    full = np.zeros((n_samples, world.num_agents))
    for cam in self.cams:
      recs = []
      for k in range(n_samples):
        img, vis, area = renderer.render(cam, 0.5 * k, k)
        visible[k] += vis
        full[k] += area
        fn = f'samples/{cam.channel}/{logfile}__{cam.channel}__{key_us[k]}.jpg'
        ok, buf = cv2.imencode('.jpg', img, [cv2.IMWRITE_JPEG_QUALITY, 88])
        if not ok:
          raise RuntimeError(f'{fn}: JPEG encoding failed')
        (out / fn).write_bytes(buf.tobytes())
        recs.append(self._sample_data(cam.channel, (i, k), key_us[k], ego(key_us[k]), samples[k],
                                      fn, True, 'jpg', cam.width, cam.height))
      _chain(recs)
    recs = []
    for k in range(n_samples):
      fn = f'samples/LIDAR_TOP/{logfile}__LIDAR_TOP__{key_us[k]}.pcd.bin'
      (out / fn).write_bytes(_lidar_points(rng).tobytes())
      recs.append(self._sample_data('LIDAR_TOP', (i, k), key_us[k], ego(key_us[k]), samples[k],
                                    fn, True, 'pcd'))
    _chain(recs)

    # Radars at ~13 Hz, each with its own phase, from 2-3 sweeps before the first key frame to
    # the last; a sweep between two key frames belongs to the later sample (as in nuScenes).
    radar_pts = np.zeros((n_samples, world.num_agents), int)
    for radar in self.radars:
      start = key_us[0] - 3.5 * RADAR_PERIOD_US + rng.uniform(0, RADAR_PERIOD_US)
      n_sweeps = int((key_us[-1] - start) / RADAR_PERIOD_US) + 2
      times = np.round(start + np.arange(n_sweeps) * RADAR_PERIOD_US
                       + rng.uniform(-500, 500, n_sweeps)).astype(np.int64)
      key_idx = [int(np.argmin(np.abs(times - t))) for t in key_us]
      times = times[:key_idx[-1] + 1]
      owner_sample = np.searchsorted(np.array(key_idx), np.arange(len(times)))
      sweeps = sr.simulate(world, radar, (times - t0_us) * 1e-6, rng)
      recs = []
      for j, (ts, (points, owners)) in enumerate(zip(times, sweeps)):
        key, k = j in key_idx, int(owner_sample[j])
        folder = 'samples' if key else 'sweeps'
        fn = f'{folder}/{radar.channel}/{logfile}__{radar.channel}__{ts}.pcd'
        sr.write_pcd(out / fn, points)
        recs.append(self._sample_data(radar.channel, (i, j), ts, ego(ts), samples[k], fn, key,
                                      'pcd'))
        self.stats['sweeps'] += 1
        if key:
          kept = sr.default_filter(points)
          self.stats['radar_points'] += len(points)
          self.stats['radar_kept'] += int(kept.sum())
          np.add.at(radar_pts[k], owners[kept & (owners >= 0)], 1)
      _chain(recs)

    # Annotations of the agents near the ego at each key frame.
    per_agent = {}
    for k in range(n_samples):
      centre, yaw, _, speed = world.agents_at(0.5 * k)
      ego_xy, _, _, _ = world.ego_at(0.5 * k)
      near = np.linalg.norm(centre[:, :2] - ego_xy, axis=1) < ANNOTATION_RANGE
      for a in map(int, np.flatnonzero(near)):
        seen = visible[k, a] > 0
        pct = 100 * visible[k, a] / full[k, a] if full[k, a] > 0 else 0.0
        attr = _attribute(world, a, speed[a])
        rec = dict(
            token=tok('sample_annotation', i, a, k), sample_token=samples[k],
            instance_token=tok('instance', i, a),
            visibility_token=[v for v, lo, _ in _VISIBILITY if pct >= lo][-1],
            attribute_tokens=[self.attr_token[attr]] if attr else [],
            translation=[round(float(v), 3) for v in centre[a]],
            size=[round(float(v), 3) for v in world.size[a]], rotation=_quat(float(yaw[a])),
            prev='', next='',
            num_lidar_pts=int(visible[k, a] // LIDAR_PIXELS_PER_POINT) if seen else 0,
            num_radar_pts=int(radar_pts[k, a]) if seen else 0)
        tables['sample_annotation'].append(rec)
        per_agent.setdefault(a, []).append(rec)
    for a, anns in sorted(per_agent.items()):
      _chain(anns)
      category = sw.CLASSES[sw.CLASS_NAMES[world.cls[a]]].category
      tables['instance'].append(dict(
          token=tok('instance', i, a), category_token=self.cat_token[category],
          nbr_annotations=len(anns), first_annotation_token=anns[0]['token'],
          last_annotation_token=anns[-1]['token']))
      self.stats['annotations'] += len(anns)
    self.stats['samples'] += n_samples


def run(args) -> int:
  """CLI entry: writes the dataset and prints a short summary."""
  start = time.time()
  try:
    writer = _Writer(args.out, tuple(args.cameras), args.seed, args.preset)
    out = writer.write(args.scenes, args.samples_per_scene, args.length_spread)
    if args.split:
      write_custom_split(out, args.split)
  except ValueError as e:
    print(f'cftrack synth: {e}')
    return 2
  s, names = writer.stats, writer.names
  n_val = sum(n in MINI_VAL for n in names)
  n_train = sum(n in MINI_TRAIN for n in names)
  kept = s['radar_kept'] / max(s['radar_points'], 1)
  print(f'cftrack synth: {len(names)} scenes ({n_train} mini_train, {n_val} mini_val), '
        f'{s["samples"]} samples, {s["annotations"]} annotations, {s["radar_points"]} key-frame '
        f'radar points ({kept:.0%} pass the default filters) in {s["sweeps"]} radar sweeps, '
        f'cameras {",".join(args.cameras)}, world preset {args.preset} -> {out} '
        f'({time.time() - start:.1f} s)' + (f'; every scene in the custom split {args.split!r}'
                                             if args.split else ''))
  return 0
