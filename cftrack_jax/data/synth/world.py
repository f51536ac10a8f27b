"""The synthetic world behind `cftrack synth`: a road, an ego vehicle and agents of 10 classes.

Geometry is flat (ground z = 0, boxes stand on it). Each scene has a main road (two lanes each
way, 3.5 m wide, right-hand traffic) whose curvature is piecewise constant (straight stretches and
gentle curves, radius >= 120 m), a perpendicular side road at an intersection ahead, parking
strips and sidewalks. Every moving thing follows a path (a polyline sampled every `DS` metres,
with heading) at an arc length s(t) = s0 + integral of a speed profile that is constant, then
ramps at a constant acceleration, then is clipped (a car braking to a stop, or a stopped bus
pulling away), so positions, headings and velocities are exact closed forms at any time:
`World.agents_at(t)` evaluates all agents at once with array gathers.

Agents (see `_populate`): a lead car and a truck ahead; cars and motorcycles overtaking from
behind (they enter the front camera from its edge); oncoming cars, a motorcycle, a bus and a truck
towing a trailer, which pass and leave; a car braking and turning off into the side road and one
turning in from it; a bus braking to a stop in a bus bay; parked rows of cars with trucks and a
trailer; pedestrians crossing both roads, walking and standing on the sidewalks; cyclists at the
road edges and parked cycles without rider; road works (cones, barriers, a slow construction
vehicle). Agents do not react to each other; lanes, speeds and spacings keep bodies apart.
Unannotated scenery: poles along the roadside (the radar's static reflectors) and buildings
behind the sidewalks. What makes association hard is deliberate: pairs of identical neighbours
(same class, same colour, side by side), crossings at different depths (pedestrians in front of
traffic), occlusions (parked rows, big vehicles), objects entering and leaving the view.

A `Preset` (PRESETS) sets the numbers behind this: 'default' is the world above, 'demo' an
easier one for the CPU demo (nearer, sparser, a radar that sees more); see PRESETS['demo'].
"""

from __future__ import annotations

import dataclasses

import numpy as np

DS = 0.25  # path sampling step, metres
LANE = 3.5
ROAD_HALF = 2 * LANE  # main road: |lateral| < 7 m
PARK = 8.6  # parking strip lateral offset
WALK = 11.5  # sidewalk lateral offset


@dataclasses.dataclass(frozen=True)
class ClassSpec:
  category: str  # nuScenes category name
  size: tuple[float, float, float]  # mean (w, l, h), metres
  palette: tuple[tuple[int, int, int], ...]  # body colours, BGR
  rcs: float  # mean radar cross-section, dBsm


CLASSES = {
    'car': ClassSpec('vehicle.car', (1.95, 4.6, 1.7),
                     ((200, 200, 205), (40, 40, 200), (150, 80, 30), (30, 30, 35), (230, 235, 240),
                      (60, 140, 200)), 10.0),
    'truck': ClassSpec('vehicle.truck', (2.5, 6.9, 2.9),
                       ((235, 235, 235), (40, 190, 230), (150, 60, 30)), 16.0),
    'bus': ClassSpec('vehicle.bus.rigid', (2.9, 11.0, 3.4),
                     ((40, 40, 190), (60, 150, 40), (230, 230, 225)), 20.0),
    'trailer': ClassSpec('vehicle.trailer', (2.9, 11.5, 3.8), ((215, 215, 210), (120, 120, 125)),
                         18.0),
    'construction_vehicle': ClassSpec('vehicle.construction', (2.8, 6.4, 3.2),
                                      ((20, 180, 240), (20, 120, 230)), 16.0),
    'pedestrian': ClassSpec('human.pedestrian.adult', (0.67, 0.73, 1.75),
                            ((60, 40, 150), (160, 110, 40), (40, 40, 40), (80, 170, 60),
                             (200, 200, 200)), -2.0),
    'motorcycle': ClassSpec('vehicle.motorcycle', (0.8, 2.1, 1.45), ((25, 25, 30), (30, 30, 170)),
                            4.0),
    'bicycle': ClassSpec('vehicle.bicycle', (0.6, 1.75, 1.3), ((50, 160, 50), (170, 60, 60)), 0.0),
    'traffic_cone': ClassSpec('movable_object.trafficcone', (0.42, 0.42, 0.95), ((0, 110, 250),),
                              -6.0),
    'barrier': ClassSpec('movable_object.barrier', (2.4, 0.55, 1.0),
                         ((40, 40, 210), (150, 160, 165)), 1.0),
}
CLASS_NAMES = tuple(CLASSES)  # detection names, in a fixed order


@dataclasses.dataclass(frozen=True)
class Preset:
  """What a world holds and how its radar sees it: `PRESETS['default']`, the hard world of
  `cftrack synth`, or `PRESETS['demo']`, a nearer, sparser world whose radar sees more.

  World:
    v_ego: (low, high) ego speed, m/s (uniform).
    ahead: factor on the distances ahead of the ego at which the set pieces start (junction,
      oncoming traffic, works zone, walking group, parked cycles).
    far: parked rows and standing pedestrians fill the road up to the ego's last position + far.
    park_fill: probability that a parking slot holds a vehicle.
    park_car: probability that a parked vehicle is a car (else a truck or a trailer).
    cone_gap, barrier_gap: spacing of the works zone's cones and barriers along the road, m.
    max_ahead: agents that are ever farther ahead of the ego than this at a key frame (m, along
      the ego's heading) are left out of the scene (inf: none).
  Radar (synth_radar.simulate):
    radar_gain: factor on the expected number of returns of every object.
    radar_min_gain: floor of the class reflectivity (synth_radar._GAIN) before that factor.
    radar_inset: how far inside the body a return lies, m (the std of a half-normal).
    reflector_p: probability that a roadside reflector in view returns in a sweep.
    ghost_rate: mean number of ghost points per sweep (one more always, so a sweep is never empty).
    multipath: probability that a return behind a nearer object survives.
  """
  name: str = 'default'
  v_ego: tuple[float, float] = (4.0, 11.0)
  far: float = 60.0
  park_fill: float = 0.75
  park_car: float = 0.8
  cone_gap: float = 3.5
  barrier_gap: float = 2.6
  ahead: float = 1.0
  max_ahead: float = float('inf')
  radar_gain: float = 1.0
  radar_min_gain: float = 0.0
  radar_inset: float = 0.12
  reflector_p: float = 0.3
  ghost_rate: float = 1.5
  multipath: float = 0.15
  park_back: float = 0.0
  traffic_gap: float = float('inf')
  cycle_gap: float = float('inf')
  median_gap: float = float('inf')
  crowd_gap: float = float('inf')
  cycle_strip: tuple[int, ...] = ()
  rack_gap: float = 1.0

  @property
  def crowded(self) -> bool:
    """Whether the world adds the extra traffic, cyclists, median or sidewalk crowd (`_crowd`)."""
    return bool(self.cycle_strip) or any(np.isfinite(g) for g in (
        self.traffic_gap, self.cycle_gap, self.median_gap, self.crowd_gap))


PRESETS = {
    'default': Preset(),
    # The demo's world: set pieces (junction, oncoming traffic, works, walking group, parked
    # cycles) start at half the distance, and agents that are ever more than 40 m ahead are left
    # out (objects larger in the image, depths within reach of a 224x128 network); a slower ego
    # (the scene stays populated); parking strips half full, more trucks and trailers among the
    # parked cars, spaced cones and barriers (fewer shared peaks); a radar that returns from
    # every class at least as often as from a car's 0.8 reflectivity, twice as much, from up to
    # ~0.5 m inside the body (inside the frustum's depth window), with a third of the clutter.
    'demo': Preset(name='demo', v_ego=(3.0, 7.0), far=25.0, park_fill=0.45, park_car=0.6,
                   cone_gap=6.0, barrier_gap=3.4, ahead=0.5, max_ahead=40.0, radar_gain=2.0,
                   radar_min_gain=0.8, radar_inset=0.5, reflector_p=0.1, ghost_rate=0.5,
                   multipath=0.05),
    'dense': Preset(name='dense', v_ego=(2.0, 5.0), far=50.0, park_fill=0.95, park_car=0.85,
                    park_back=45.0, traffic_gap=6.0, cycle_gap=8.0, median_gap=3.0,
                    crowd_gap=1.2, cycle_strip=(-1,), rack_gap=0.6),
}


def get_preset(name: str) -> Preset:
  """The preset called `name` ('default' or 'demo')."""
  if name not in PRESETS:
    raise ValueError(f'--preset: unknown world preset {name!r}; choose from '
                     f'{", ".join(PRESETS)}')
  return PRESETS[name]


@dataclasses.dataclass
class World:
  """One scene: ego path, agent paths and speed profiles (all float64, A agents, S path samples).

  Attributes:
    duration: scene length in seconds (key frames at 0, 0.5, ..., duration).
    road: [R,3] main-road centreline (x, y, heading); side: [2,2] side-road axis end points.
    paths: [A+1,S,3] path polylines (x, y, heading); row 0 is the ego.
    profile: [A+1,6] speed profile (s0, v0, t_go, a, v_end, _); see `_arc_length`.
    cls: [A] index into CLASS_NAMES; size: [A,3] (w, l, h); color: [A,3] BGR body colour.
    parked: [A] bool, stationary by intent (parked / without rider); rider: [A] bool.
    reflectors: [P,2] static roadside radar reflectors (poles, rails, kerbs), world xy.
    scenery: [K,10] static unannotated boxes (x, y, yaw, w, l, h, B, G, R, kind): kind 0 are the
      reflectors' poles, kind 1 buildings behind the sidewalks.
    junction: arc length of the side road's crossing on the main road (metres).
    light: per-scene lighting (sun direction, ambient, sky colours, exposure).
    preset: the Preset the world was built with (its radar settings drive synth_radar).
  """
  duration: float
  road: np.ndarray
  side: np.ndarray
  paths: np.ndarray
  profile: np.ndarray
  cls: np.ndarray
  size: np.ndarray
  color: np.ndarray
  parked: np.ndarray
  rider: np.ndarray
  reflectors: np.ndarray
  scenery: np.ndarray
  light: dict
  junction: float = 0.0
  preset: Preset = Preset()

  @property
  def num_agents(self) -> int:
    return len(self.cls)

  def states(self, t):
    """Ego (row 0) and agents at time(s) t (scalar or [T]); leading [T] axis when t is an array.

    Returns: xy [..,A+1,2], yaw [..,A+1], velocity [..,A+1,2], yaw rate [..,A+1].
    """
    t = np.asarray(t, float)
    s, v = _arc_length(self.profile, t[..., None])
    idx = np.clip(s / DS, 0, self.paths.shape[1] - 1.001)
    i0 = np.floor(idx).astype(int)
    f = idx - i0
    rows = np.arange(len(self.paths))
    p0, p1 = self.paths[rows, i0], self.paths[rows, i0 + 1]
    xy = p0[..., :2] * (1 - f[..., None]) + p1[..., :2] * f[..., None]
    dh = np.angle(np.exp(1j * (p1[..., 2] - p0[..., 2])))
    yaw = p0[..., 2] + f * dh
    vel = v[..., None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    return xy, yaw, vel, v * dh / DS

  def ego_at(self, t: float):
    """Ego pose at time t: (xy [2], yaw, velocity [2], yaw rate)."""
    xy, yaw, vel, rate = self.states(t)
    return xy[0], float(yaw[0]), vel[0], float(rate[0])

  def agents_at(self, t):
    """Agents at time(s) t: centres [..,A,3] (z = h/2), yaw [..,A], velocity [..,A,3], speed [..,A].
    """
    xy, yaw, vel, _ = self.states(t)
    xy, yaw, vel = xy[..., 1:, :], yaw[..., 1:], vel[..., 1:, :]
    z = np.broadcast_to(self.size[:, 2] / 2, yaw.shape)[..., None]
    centre = np.concatenate([xy, z], -1)
    vel3 = np.concatenate([vel, np.zeros_like(z)], -1)
    return centre, yaw, vel3, np.linalg.norm(vel, axis=-1)


def _arc_length(profile: np.ndarray, t: float):
  """Arc length and speed [N] of the profiles (s0, v0, t_go, a, v_end, _) at time t.

  Speed is v0 until t_go, then changes at a (m/s^2) until it reaches v_end, then stays.
  """
  s0, v0, t_go, a, v_end = profile[:, :5].T
  safe_a = np.where(a == 0, 1.0, a)
  t_ramp = np.where(a == 0, 0.0, np.maximum((v_end - v0) / safe_a, 0.0))
  ta = np.clip(t - t_go, 0.0, t_ramp)
  tb = np.maximum(t - t_go - t_ramp, 0.0)
  v_after = np.where(a == 0, v0, v_end)
  s = s0 + v0 * np.minimum(t, t_go) + v0 * ta + 0.5 * a * ta ** 2 + v_after * tb
  v = np.where(t < t_go, v0, v0 + a * ta)
  return s, v


def _integrate(x, y, heading, kappa):
  """Polyline from a start pose following curvatures kappa [S] (1/m) at step DS: [S+1,3]."""
  th = heading + np.concatenate([[0.0], np.cumsum(kappa * DS)])
  mid = th[:-1] + 0.5 * kappa * DS
  xs = x + np.concatenate([[0.0], np.cumsum(np.cos(mid) * DS)])
  ys = y + np.concatenate([[0.0], np.cumsum(np.sin(mid) * DS)])
  return np.stack([xs, ys, th], -1)


def offset(line, d):
  """Polyline [S,3] shifted by d metres to its left."""
  n = np.stack([-np.sin(line[:, 2]), np.cos(line[:, 2])], -1)
  return np.concatenate([line[:, :2] + d * n, line[:, 2:]], -1)


def _resample(line):
  """The polyline [S,3] resampled at true arc-length steps DS (offset lanes stretch on curves)."""
  seg = np.linalg.norm(np.diff(line[:, :2], axis=0), axis=1)
  arc = np.concatenate([[0.0], np.cumsum(seg)])
  if arc[-1] < DS:
    return line
  keep = np.concatenate([[True], seg > 1e-9])
  arc, line = arc[keep], line[keep]
  q = np.arange(0.0, arc[-1], DS)
  th = np.unwrap(line[:, 2])
  return np.stack([np.interp(q, arc, line[:, 0]), np.interp(q, arc, line[:, 1]),
                   np.interp(q, arc, th)], -1)


def along(line, s, d):
  """Point (x, y, heading) at arc length s and lateral offset d of polyline `line`."""
  i = int(np.clip(round(s / DS), 0, len(line) - 1))
  p = line[i]
  return np.array([p[0] - d * np.sin(p[2]), p[1] + d * np.cos(p[2]), p[2]])


class _Builder:
  """Collects agents: a path per agent plus its speed profile and appearance."""

  def __init__(self, rng: np.random.Generator, length: int):
    self.rng, self.length = rng, length
    self.rows = []

  def add(self, name, path, s0=0.0, v0=0.0, t_go=1e9, a=0.0, v_end=0.0, parked=False,
          rider=True, color=None, size=None):
    spec = CLASSES[name]
    if size is None:
      size = np.array(spec.size) * self.rng.uniform(0.92, 1.08, 3)
    if color is None:
      color = spec.palette[self.rng.integers(len(spec.palette))]
    path = _resample(path)
    if path.shape[0] < self.length:  # extend straight so every path has S samples
      last = path[-1]
      k = np.arange(1, self.length - path.shape[0] + 1) * DS
      ext = np.stack([last[0] + k * np.cos(last[2]), last[1] + k * np.sin(last[2]),
                      np.full_like(k, last[2])], -1)
      path = np.concatenate([path, ext])
    self.rows.append(dict(name=name, path=path[:self.length], profile=[s0, v0, t_go, a, v_end, 0.0],
                          parked=parked, rider=rider, color=color, size=np.asarray(size, float)))
    return len(self.rows) - 1

  def static(self, name, pose, **kw):
    """A stationary agent at pose (x, y, heading)."""
    return self.add(name, _integrate(pose[0], pose[1], pose[2], np.zeros(4)), **kw)


def _light(rng):
  dusk = rng.random() < 0.25
  sun_az, sun_el = rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 1.1)
  return dict(
      sun=np.array([np.cos(sun_el) * np.cos(sun_az), np.cos(sun_el) * np.sin(sun_az),
                    np.sin(sun_el)]),
      ambient=rng.uniform(0.55, 0.7),
      exposure=rng.uniform(0.6, 0.75) if dusk else rng.uniform(0.85, 1.1),
      sky_top=np.array([rng.uniform(150, 230), rng.uniform(110, 170), rng.uniform(60, 110)]),
      sky_low=np.array([rng.uniform(200, 245), rng.uniform(190, 230), rng.uniform(170, 220)]),
      fog=rng.uniform(60.0, 200.0), road_tone=rng.uniform(70, 110),
      grass_tone=rng.uniform(0.7, 1.2),
      noise=rng.uniform(3.0, 7.0))


def build_world(scene_index: int, samples: int, seed: int, preset: str = 'default') -> World:
  """Builds scene `scene_index` of the world of `seed` ((samples - 1) / 2 seconds long).

  preset: 'default' or 'demo' (PRESETS); the default world does not depend on the other presets.
  """
  pre = get_preset(preset)
  rng = np.random.default_rng([seed, scene_index, 7])
  duration = 0.5 * (samples - 1)
  v_ego = rng.uniform(*pre.v_ego)
  # Main road: 60 m run-up behind the ego, then straights and gentle curves.
  n_road = int((120 + 60 + v_ego * duration + 160) / DS)
  kappa = np.zeros(n_road)
  pos = int(rng.uniform(70, 110) / DS)
  while pos < n_road:
    seg = int(rng.uniform(40, 90) / DS)
    if rng.random() < 0.6:
      kappa[pos:pos + seg] = rng.choice([-1, 1]) / rng.uniform(120, 400)
    pos += seg + int(rng.uniform(20, 60) / DS)
  origin = rng.uniform(300, 1800, 2)
  road = _integrate(origin[0], origin[1], rng.uniform(-np.pi, np.pi), kappa)
  length = n_road + 1 + int(200 / DS)
  s_ego = 60.0
  s_end = s_ego + v_ego * duration
  b = _Builder(rng, length)

  b.add('car', offset(road, -1.5 * LANE), s0=s_ego, v0=v_ego, size=(1.73, 4.08, 1.56))
  s_x = _populate(b, rng, road, s_ego, s_end, v_ego, duration, pre)
  cross = along(road, s_x, 0.0)
  nrm = np.array([-np.sin(cross[2]), np.cos(cross[2])])
  side = np.stack([cross[:2] - 60 * nrm, cross[:2] + 60 * nrm])

  # Roadside reflectors: poles and rails on both sides, every few metres.
  ss = np.arange(10.0, (n_road - 1) * DS, 4.0)
  ss = ss[rng.random(len(ss)) < 0.5]
  sides = rng.choice([-1, 1], len(ss)) * rng.uniform(13.0, 16.0, len(ss))
  ss, sides = ss[np.abs(ss - s_x) > 9], sides[np.abs(ss - s_x) > 9]
  refl = np.array([along(road, s, d)[:2] for s, d in zip(ss, sides)])
  scenery = [(*p, 0.0, 0.2, 0.2, rng.uniform(3.5, 6.0), 150, 150, 155, 0) for p in refl]  # poles
  for sign in (-1, 1):  # buildings behind the sidewalks, a gap for the side road
    s = rng.uniform(0, 10)
    while s < (n_road - 1) * DS:
      length, depth = rng.uniform(12, 30), rng.uniform(8, 16)
      if abs(s + length / 2 - s_x) > length / 2 + 12:
        p = along(road, s + length / 2, sign * (rng.uniform(18, 24) + depth / 2))
        tone = rng.uniform(110, 200)
        scenery.append((p[0], p[1], p[2], depth, length, rng.uniform(6, 22),
                        tone * rng.uniform(0.8, 1.0), tone * rng.uniform(0.85, 1.0), tone, 1))
      s += length + rng.uniform(2, 12)

  rows = b.rows
  world = World(
      duration=duration, road=road, side=side,
      paths=np.stack([r['path'] for r in rows]),
      profile=np.array([r['profile'] for r in rows], float),
      cls=np.array([CLASS_NAMES.index(r['name']) for r in rows[1:]]),
      size=np.stack([r['size'] for r in rows[1:]]),
      color=np.array([r['color'] for r in rows[1:]], float),
      parked=np.array([r['parked'] for r in rows[1:]]),
      rider=np.array([r['rider'] for r in rows[1:]]),
      reflectors=refl, scenery=np.array(scenery, float), light=_light(rng), junction=s_x,
      preset=pre)
  return _keep_near(world, samples, pre.max_ahead) if np.isfinite(pre.max_ahead) else world


def ahead_distance(world: World, times) -> np.ndarray:
  """[T,A] distance of each agent's centre ahead of the ego along its heading at times [T]."""
  xy, yaw, _, _ = world.states(np.asarray(times, float))
  fwd = np.stack([np.cos(yaw[:, 0]), np.sin(yaw[:, 0])], -1)  # [T,2]
  return np.einsum('tad,td->ta', xy[:, 1:] - xy[:, :1], fwd)


def _keep_near(world: World, samples: int, max_ahead: float) -> World:
  """The world without the agents that are farther than max_ahead ahead at some key frame."""
  keep = ahead_distance(world, 0.5 * np.arange(samples)).max(0) < max_ahead  # [A]
  rows = np.r_[True, keep]  # the ego stays
  return dataclasses.replace(
      world, paths=world.paths[rows], profile=world.profile[rows], cls=world.cls[keep],
      size=world.size[keep], color=world.color[keep], parked=world.parked[keep],
      rider=world.rider[keep])


def _populate(b: _Builder, rng, road, s_ego, s_end, v_ego, duration,
              pre: Preset = PRESETS['default']) -> float:
  """Adds the scene's agents around the ego's stretch [s_ego, s_end]; returns the junction's s.

  `pre` sets how far ahead the set pieces start, how far the parked rows reach and how full they
  are, and the works zone's spacing.

  The ego drives the outer (right) lane. Agents do not react to each other; their lanes, speeds
  and spacings are chosen so that bodies rarely interpenetrate within a scene.
  """
  u = rng.uniform
  lane_l, lane_o = -LANE / 2, -1.5 * LANE  # same-direction lanes (inner, outer = ego's)
  back = road[::-1].copy()
  back[:, 2] += np.pi
  total = (len(road) - 1) * DS
  far = s_end + pre.far
  ahead = pre.ahead  # scales how far ahead of the ego the scene's set pieces start
  busy = []  # occupied stretches of the right verge (bus stop, works), no parking there

  def rev(s):  # arc length on the reversed road of main-road arc length s
    return total - s

  # Lead car in the ego lane; the junction with the side road ahead.
  b.add('car', offset(road, lane_o), s0=s_ego + u(18, 30), v0=v_ego * u(0.95, 1.05))
  s_x = s_ego + ahead * max(u(45, 60), 0.6 * (s_end - s_ego))
  # Identical neighbours side by side (same class, size and colour), pulling away.
  twin_col = CLASSES['car'].palette[rng.integers(len(CLASSES['car'].palette))]
  twin_size = np.array(CLASSES['car'].size) * u(0.95, 1.05, 3)
  s_twin, v_twin = s_ego + u(40, 50), v_ego * u(1.05, 1.15)
  b.add('car', offset(road, lane_o), s0=s_twin, v0=v_twin, color=twin_col, size=twin_size)
  b.add('car', offset(road, lane_l), s0=s_twin + u(-1, 1), v0=v_twin, color=twin_col,
        size=twin_size)
  # Overtakers from behind in the inner lane (they enter the view from its edge).
  b.add('car', offset(road, lane_l), s0=s_ego - u(8, 16), v0=v_ego + u(3, 6))
  b.add('motorcycle', offset(road, lane_l), s0=s_ego - u(25, 35), v0=v_ego + u(5, 8))
  b.add('truck', offset(road, lane_l), s0=s_ego + u(22, 30), v0=v_ego * u(1.0, 1.05))
  # Oncoming traffic in both lanes (passes the ego and leaves the view).
  v_on, d0 = u(7, 12), s_ego + ahead * u(30, 50)
  for k, name in enumerate(('car', 'motorcycle', 'car')):
    b.add(name, offset(back, lane_l), s0=rev(d0 + ahead * 28 * k + u(-3, 3)), v0=v_on)
  v_on, d0 = u(6, 10), s_ego + ahead * u(50, 80)
  b.add('bus', offset(back, -5.0), s0=rev(d0), v0=v_on)
  truck = b.add('truck', offset(back, -5.0), s0=rev(d0 + ahead * 35), v0=v_on)  # with a trailer
  gap = 0.5 * (b.rows[truck]['size'][1] + CLASSES['trailer'].size[1]) + 0.6
  b.add('trailer', offset(back, -5.0), s0=rev(d0 + ahead * 35 + gap), v0=v_on)
  # A car turning left off the inner lane into the side road, one turning in from the side road.
  r = 9.0
  s_a = s_x + LANE / 2 - r
  entry = along(road, s_a, lane_l)
  turn_off = np.concatenate([offset(road, lane_l)[:int(s_a / DS)],
                             _integrate(entry[0], entry[1], entry[2],
                                        np.r_[np.full(int(np.pi / 2 * r / DS), 1 / r),
                                              np.zeros(int(80 / DS))])])
  v_turn = min(5.0, v_ego + 1)  # brakes from the ego's speed to 5 m/s before turning
  b.add('car', turn_off, s0=s_a - 25, v0=v_ego + 1, t_go=0.0, a=-3.0, v_end=v_turn)
  r_in = 10.0
  start = along(road, s_x - LANE / 2, 60.0)
  into = _integrate(start[0], start[1], start[2] - np.pi / 2,
                    np.r_[np.zeros(int((60.0 - (r_in + lane_l)) / DS)),
                          np.full(int(np.pi / 2 * r_in / DS), 1 / r_in), np.zeros(int(150 / DS))])
  b.add('car', into, s0=u(15, 25), v0=u(0.0, 1.0), t_go=u(0.2, 1.0), a=2.0, v_end=u(5, 7))
  # Pedestrians crossing the main road beyond the junction and crossing the side road.
  for _ in range(rng.integers(2, 5)):
    sign = rng.choice([-1, 1])
    p = along(road, s_x + r + 2 + u(-1.5, 1.5), sign * (WALK - 1))
    b.add('pedestrian', _integrate(p[0], p[1], p[2] - sign * np.pi / 2, np.zeros(int(40 / DS))),
          s0=u(1, 6), v0=u(1.0, 1.6))
  for k in range(rng.integers(1, 3)):
    p = along(road, s_x - r - 3 + 2 * k + u(-1, 1), -(WALK + 2 + 6 * u()))
    b.add('pedestrian', _integrate(p[0], p[1], p[2], np.zeros(int(40 / DS))), s0=u(1, 4),
          v0=u(0.9, 1.4))
  # Left sidewalk: a group walking in identical clothes; standing pedestrians on both sides.
  grp_col = CLASSES['pedestrian'].palette[rng.integers(5)]
  s_grp = s_ego + ahead * u(15, 40)
  for k in range(2):
    b.add('pedestrian', offset(road, WALK + 0.7 * k), s0=s_grp + 0.3 * k, v0=1.2, color=grp_col)
  stand = [s_ego + u(5, far - s_ego - 20) for _ in range(rng.integers(2, 5))]
  # A bus braking to a stop in the bus bay on the right verge.
  v_bus = u(6, 9)
  s_bus = s_ego + u(20, 30)
  b.add('bus', offset(road, -8.3), s0=s_bus, v0=v_bus, t_go=u(0.0, 1.0), a=-2.5)
  busy.append((s_bus - 8, s_bus + v_bus ** 2 / 5 + v_bus + 20))
  # Cyclists at the road edges, parked cycles without rider on the sidewalks.
  b.add('bicycle', offset(road, -6.6), s0=s_ego + u(8, 25), v0=u(3.5, 5.5))
  b.add('bicycle', offset(back, -6.6), s0=rev(s_ego + ahead * u(40, 70)), v0=u(3.5, 5.0))
  for name in ('bicycle', 'bicycle', 'motorcycle'):
    b.static(name, along(road, s_ego + ahead * u(5, 50), 10.4)
             + np.r_[0, 0, np.pi / 2 + u(-0.2, 0.2)], parked=True, rider=False)
  # Works on the right verge: cones along the road edge, barriers, a slow construction vehicle.
  s_cz = s_ego + ahead * u(12, 25) + ahead * 0.3 * v_ego * duration
  n_cone, n_bar = rng.integers(6, 10), rng.integers(3, 6)
  for k in range(n_cone):
    b.static('traffic_cone', along(road, s_cz + pre.cone_gap * k, -7.3)
             + np.r_[0, 0, u(-np.pi, np.pi)])
  for k in range(n_bar):
    b.static('barrier', along(road, s_cz + 3 + pre.barrier_gap * k, -8.4)
             + np.r_[0, 0, u(-0.1, 0.1)])
  b.add('construction_vehicle', offset(road, -10.2), s0=s_cz + 3 + pre.barrier_gap * n_bar + 4,
        v0=u(0.0, 1.0))
  busy.append((s_cz - 5, s_cz + pre.cone_gap * n_cone + 25))
  busy.append((s_x - 14, s_x + 14))
  s_tr = s_ego + u(8, 30)  # a parked trailer on the left
  b.static('trailer', along(road, s_tr, PARK + 0.3) + np.r_[0, 0, np.pi + u(-0.03, 0.03)],
           parked=True)
  left_busy = [(s_tr - 7, s_tr + 7)]
  for s in stand:
    sign = 1 if any(lo < s < hi for lo, hi in busy) else rng.choice([-1, 1])
    b.static('pedestrian', along(road, s, sign * u(11, 13)) + np.r_[0, 0, u(-np.pi, np.pi)])
  # Parked rows (runs of identical colour), a parked truck or trailer among them.
  for sign in [s for s in (-1, 1) if s not in pre.cycle_strip]:
    s, row_col = s_ego - pre.park_back + u(-5, 10), CLASSES['car'].palette[rng.integers(6)]
    while s < far:
      hit = [hi for lo, hi in (busy if sign < 0 else left_busy) if lo < s + 13 and s < hi] + [
          s_x + 14 for _ in range(1) if s_x - 14 < s + 13 and s < s_x + 14]
      if hit:
        s = max(hit)
        continue
      if rng.random() < pre.park_fill:
        name = ('car' if rng.random() < pre.park_car
                else ('truck' if rng.random() < 0.5 else 'trailer'))
        half = 0.5 * CLASSES[name].size[1]
        col = row_col if (name == 'car' and rng.random() < 0.5) else None
        heading = 0.0 if sign < 0 else np.pi
        b.static(name, along(road, s + half, sign * PARK) + np.r_[0, 0, heading + u(-0.04, 0.04)],
                 parked=True, color=col)
        s += 2 * half + u(1.0, 4.0)
      else:
        s += u(5, 12)
  if pre.crowded:
    _crowd(b, rng, road, s_ego, far, v_ego, duration, pre, busy, s_x)
  return s_x


CHECK_DT = 0.2  # time step of the extra agents' clearance checks, s


def _footprint(row: dict, times: np.ndarray) -> np.ndarray:
  """[T,5] ground footprint (x, y, yaw, half length, half width; m, rad) of a builder row at
  times [T] (s), as World.states places it."""
  s, _ = _arc_length(np.array([row['profile']]), times[:, None])
  path = row['path']
  idx = np.clip(s[:, 0] / DS, 0, len(path) - 1.001)
  i0 = np.floor(idx).astype(int)
  f = idx - i0
  p0, p1 = path[i0], path[i0 + 1]
  xy = p0[:, :2] * (1 - f[:, None]) + p1[:, :2] * f[:, None]
  yaw = p0[:, 2] + f * np.angle(np.exp(1j * (p1[:, 2] - p0[:, 2])))
  half = np.broadcast_to(row['size'][[1, 0]] / 2, (len(times), 2))
  return np.concatenate([xy, yaw[:, None], half], -1)


def _overlap(boxes: np.ndarray, box: np.ndarray, margin: float) -> np.ndarray:
  """[N] whether footprints boxes [N,T,5] come closer than margin (m) to box [T,5] at some time
  (separating axis test of the oriented rectangles, grown by the margin)."""
  d = boxes[..., :2] - box[:, :2]
  apart = np.zeros(d.shape[:-1], bool)
  for th in (boxes[..., 2], boxes[..., 2] + np.pi / 2, np.broadcast_to(box[:, 2], d.shape[:-1]),
             np.broadcast_to(box[:, 2] + np.pi / 2, d.shape[:-1])):
    reach = [b[..., 3] * np.abs(np.cos(b[..., 2] - th)) + b[..., 4] * np.abs(np.sin(b[..., 2] - th))
             for b in (boxes, box)]
    proj = d[..., 0] * np.cos(th) + d[..., 1] * np.sin(th)
    apart |= np.abs(proj) > reach[0] + reach[1] + margin
  return ~apart.all(-1)


class _Space:
  """The builder's agents' footprints over the scene: adds agents only where they fit."""

  def __init__(self, b: _Builder, duration: float):
    self.b = b
    self.times = np.linspace(0.0, duration, int(np.ceil(duration / CHECK_DT)) + 1)
    self.boxes = np.stack([_footprint(r, self.times) for r in b.rows])

  def add(self, name, path, margin=0.3, **kw) -> bool:
    """Adds an agent (_Builder.add's arguments) if it stays margin (m) clear of all others."""
    i = self.b.add(name, path, **kw)
    box = _footprint(self.b.rows[i], self.times)
    if _overlap(self.boxes, box, margin).any():
      self.b.rows.pop()
      return False
    self.boxes = np.concatenate([self.boxes, box[None]])
    return True

  def static(self, name, pose, **kw) -> bool:
    """A stationary agent at pose (x, y, heading), if it fits."""
    return self.add(name, _integrate(pose[0], pose[1], pose[2], np.zeros(4)), **kw)


def _stream(space: _Space, rng, line, d, lo, hi, gap, names, p, v=0.0, margin=0.3,
            across=False, skip=(), **kw):
  """Agents of classes `names` (probabilities p) one after another along polyline `line` at
  lateral offset d (m), from arc length lo to hi with free gaps of about `gap` (m).

  They all drive or walk at speed v (m/s), or with v = 0 stand still facing anywhere, or across
  the line (`across`: parked side by side, kw such as parked=True go to _Builder.add). Those that
  would come within margin (m) of another agent at some time are left out, and none starts in the
  stretches `skip` ((lo, hi) arc lengths on `line`).
  """
  s = lo + rng.uniform(0, gap)
  while s < hi:
    name = names[rng.choice(len(names), p=p)]
    half = 0.5 * CLASSES[name].size[0 if across else 1]  # along the line
    hit = [b for a, b in skip if a < s + 2 * half and s < b]
    if hit:
      s = max(hit)
      continue
    if v > 0:
      space.add(name, offset(line, d), margin, s0=s + half, v0=v, **kw)
    else:
      turn = np.pi / 2 + rng.uniform(-0.15, 0.15) if across else rng.uniform(-np.pi, np.pi)
      space.static(name, along(line, s + half, d) + np.r_[0, 0, turn], margin=margin, **kw)
    s += 2 * half + gap * rng.uniform(0.5, 1.5)


def _crowd(b: _Builder, rng, road, s_ego, s_hi, v_ego, duration, pre: Preset, busy, s_x):
  """The dense preset's extra agents along the main road from pre.park_back behind the ego's
  first position s_ego to s_hi (arc lengths, m); v_ego in m/s, duration in s.

  In this order (the earlier keep their place): cones and barriers on the centre line (every
  pre.median_gap m); bicycles and motorcycles parked across the parking strips of the sides
  pre.cycle_strip (every pre.rack_gap m); cyclists along both road edges (pre.cycle_gap);
  traffic in all four lanes (pre.traffic_gap); pedestrians on both sidewalks, standing at the
  kerb and at the shop fronts or walking in one lane each way (pre.crowd_gap). An agent that
  would come too near another at some time of the scene is left out; no cycles are parked in the
  right verge's `busy` stretches (bus stop, works, junction), nobody stands in the side road
  (at arc length s_x).
  """
  u = rng.uniform
  s_lo = s_ego - pre.park_back
  space = _Space(b, duration)
  back = road[::-1].copy()
  back[:, 2] += np.pi
  total = (len(road) - 1) * DS

  def run(line, v):  # arc lengths on `line` that cover [s_lo, s_hi] over the scene at speed v
    lo, hi = (s_lo, s_hi) if line is road else (total - s_hi, total - s_lo)
    return lo - v * duration, hi

  if np.isfinite(pre.median_gap):
    s, k = s_lo + u(0, pre.median_gap), 0
    while s < s_hi:  # barriers lie along the road, between two cones
      turn = np.pi / 2 + u(-0.05, 0.05) if k % 3 == 0 else u(-np.pi, np.pi)
      space.static('barrier' if k % 3 == 0 else 'traffic_cone',
                   along(road, s, 0.0) + np.r_[0, 0, turn], margin=0.2)
      s, k = s + pre.median_gap * u(0.8, 1.2), k + 1
  side = (s_x - ROAD_HALF - 1, s_x + ROAD_HALF + 1)
  for sign in pre.cycle_strip:
    _stream(space, rng, road, sign * PARK, s_lo, s_hi, pre.rack_gap, ('bicycle', 'motorcycle'),
            (0.7, 0.3), margin=0.15, across=True, skip=busy if sign < 0 else [(s_x - 14, s_x + 14)],
            parked=True, rider=False)
  if np.isfinite(pre.cycle_gap):
    for line in (road, back):
      v = u(3.5, 5.0)
      _stream(space, rng, line, -6.7, *run(line, v), pre.cycle_gap, ('bicycle',), (1.0,), v,
              margin=0.1)
  if np.isfinite(pre.traffic_gap):
    small, big = ('car', 'motorcycle'), ('car', 'truck', 'bus', 'motorcycle')
    # No big vehicles beside the ego and a free stretch around it in its lane (they would hide
    # the street from every camera).
    for line, d, names, p, v, skip in (
        (road, -1.5 * LANE, small, (0.7, 0.3), v_ego, [(s_ego - 15, s_ego + 35)]),
        (road, -0.5 * LANE, small, (0.7, 0.3), v_ego * u(1.0, 1.1), []),
        (back, -0.5 * LANE, small, (0.8, 0.2), u(6, 10), []),
        (back, -1.5 * LANE, big, (0.8, 0.1, 0.04, 0.06), u(5, 9), [])):
      _stream(space, rng, line, d, *run(line, v), pre.traffic_gap, names, p, v, margin=0.15,
              skip=skip)
  if np.isfinite(pre.crowd_gap):
    for sign in (-1, 1):
      # Rows clear of the parked vehicles and cycles, the poles (13 to 16 m out) and buildings.
      for d, v in ((10.4, 0.0), (11.5, u(1.0, 1.4)), (12.5, -u(1.0, 1.4)), (16.7, 0.0)):
        line, skip = (road, side) if v >= 0 else (back, (total - side[1], total - side[0]))
        _stream(space, rng, line, sign * d if v >= 0 else -sign * d, *run(line, abs(v)),
                pre.crowd_gap, ('pedestrian',), (1.0,), abs(v), margin=0.25, skip=[skip])
