"""Radar sweeps of the synthetic world, written as nuScenes' binary PCD v0.7 (18 fields).

A sweep is simulated in the radar's own frame (x forward, y left) at the sweep's timestamp:
1. Field of view of a Continental ARS 408: +-60 deg to 70 m (near scan), +-10 deg to 150 m (far).
2. Each object in view gets a Poisson number of returns whose mean grows with its visible
   outline and class reflectivity and falls with range, so big and near objects return more.
   A return lies on a visible face of the object's footprint (faces whose outward normal points
   at the sensor, chosen in proportion to length times incidence), slightly inside the body, with
   range and azimuth noise, then quantised to 0.2 m like the real sensor.
3. Returns behind a nearer object (inside its azimuth interval) are mostly lost (a few survive,
   as multipath under cars does); this and Poisson zeros make the missed returns.
4. Velocities: `vx_comp, vy_comp` are the object's absolute velocity projected on the radial
   direction (the ego motion is compensated), `vx, vy` the same for the velocity relative to
   the moving sensor (ego translation plus yaw rate times the lever arm), both in the sensor
   frame, with Doppler noise.
5. Clutter: static roadside reflectors (poles, rails) return with some probability, and ghost
   points (static, behind the roadside, mostly flagged invalid by the sensor) are added.
   The rates of steps 2, 3 and 5 are the world's preset's (synth_world.Preset: the default
   world's, or the demo world's radar that sees more with less clutter).
6. The sensor's flags follow the motion: dyn_prop 0 moving / 2 oncoming / 6 crossing moving /
   1 or 3 or 5 stationary / 7 stopped; ambig_state 3 for most; invalid_state 0 for most, else a
   real ARS 408 code; rcs in dBsm by class. The devkit's default filters (invalid_state 0,
   dyn_prop 0..6, ambig_state 3) keep most returns.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cftrack_jax.data.synth import world as sw

FIELDS = ('x', 'y', 'z', 'dyn_prop', 'id', 'rcs', 'vx', 'vy', 'vx_comp', 'vy_comp',
          'is_quality_valid',
          'ambig_state', 'x_rms', 'y_rms', 'invalid_state', 'pdh0', 'vx_rms', 'vy_rms')
_SIZES = (4, 4, 4, 1, 2, 4, 4, 4, 4, 4, 1, 1, 1, 1, 1, 1, 1, 1)
_TYPES = ('F', 'F', 'F', 'I', 'I', 'F', 'F', 'F', 'F', 'F', 'I', 'I', 'I', 'I', 'I', 'I', 'I', 'I')
_DTYPE = np.dtype([(n, {('F', 4): '<f4', ('I', 1): 'i1', ('I', 2): '<i2'}[(t, s)])
                   for n, s, t in zip(FIELDS, _SIZES, _TYPES)])

NEAR_FOV, NEAR_RANGE = np.deg2rad(60.0), 70.0
FAR_FOV, FAR_RANGE = np.deg2rad(10.0), 150.0
SIGMA_RANGE, SIGMA_AZ, SIGMA_V = 0.12, np.deg2rad(0.25), 0.08
QUANT = 0.2  # position resolution, metres

# Class reflectivity: multiplier on the expected number of returns.
_GAIN = np.array([1.0, 1.2, 1.2, 1.1, 1.1, 0.5, 0.7, 0.5, 0.35, 0.6])
_VALID_CODES = np.array([4, 8, 9, 11, 16])  # valid-but-flagged clusters (dropped by default filter)
_INVALID_CODES = np.array([1, 2, 3, 6, 7, 14])


@dataclasses.dataclass(frozen=True)
class Radar:
  channel: str
  yaw: float  # sensor -> ego rotation about z
  t: np.ndarray  # [3] sensor position in the ego frame


def default_filter(points: np.ndarray) -> np.ndarray:
  """[N] bool: the points [N,18] that the devkit's default RadarPointCloud filters keep."""
  return ((points[:, 14] == 0) & (points[:, 3] >= 0) & (points[:, 3] <= 6) & (points[:, 11] == 3))


def _rot(a):
  """[...,2,2] rotation matrices of angles a [...]."""
  c, s = np.cos(a), np.sin(a)
  return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def simulate(world: sw.World, radar: Radar, times: np.ndarray, rng: np.random.Generator):
  """Sweeps of `radar` at times [T] (seconds), simulated together.

  Returns:
    a list of T (points, owner): points float64 [N,18] in FIELDS order (N >= 1, sensor frame),
    owner int [N] the agent index of each return, -1 for clutter and ghosts.
  """
  times = np.asarray(times, float)
  n_t, n_obj = len(times), world.num_agents
  xy, yaw, vel, rate = world.states(times)  # [T,A+1,...]; row 0 is the ego
  ego_xy, ego_yaw, ego_v, ego_w = xy[:, 0], yaw[:, 0], vel[:, 0], rate[:, 0]
  r_ego = _rot(ego_yaw)  # [T,2,2]
  lever = r_ego @ radar.t[:2]  # [T,2]
  s_xy = ego_xy + lever
  to_s = np.swapaxes(_rot(ego_yaw + radar.yaw), -1, -2)  # world -> sensor, [T,2,2]
  spin = ego_w[:, None] * np.stack([-lever[:, 1], lever[:, 0]], -1)  # yaw rate x lever arm
  v_sensor = np.einsum('tij,tj->ti', to_s, ego_v + spin)

  def to_sensor(p, translate=True):  # world [T,...,2] -> sensor frame
    q = p - (s_xy.reshape((n_t,) + (1,) * (p.ndim - 2) + (2,)) if translate else 0)
    return np.einsum('tij,t...j->t...i', to_s, q)

  a_xy, a_yaw, a_vel = xy[:, 1:], yaw[:, 1:], vel[:, 1:]
  speed = np.linalg.norm(a_vel, axis=-1)  # [T,A]
  w, l = world.size[:, 0], world.size[:, 1]
  local = np.stack([np.array([0.5, -0.5, -0.5, 0.5]) * l[:, None],
                    np.array([0.5, 0.5, -0.5, -0.5]) * w[:, None]], -1)  # [A,4,2] counter-clockwise
  c, s = np.cos(a_yaw)[..., None], np.sin(a_yaw)[..., None]
  world_c = np.stack([c * local[..., 0] - s * local[..., 1],
                      s * local[..., 0] + c * local[..., 1]], -1)
  corners = to_sensor(world_c + a_xy[:, :, None])  # [T,A,4,2]
  v_obj = to_sensor(a_vel, translate=False)  # [T,A,2]
  cen = to_sensor(a_xy)
  rng_c = np.linalg.norm(cen, axis=-1)
  az_c = np.arctan2(cen[..., 1], cen[..., 0])
  in_view = (cen[..., 0] > 0) & (((np.abs(az_c) < NEAR_FOV) & (rng_c < NEAR_RANGE))
                                 | ((np.abs(az_c) < FAR_FOV) & (rng_c < FAR_RANGE)))
  # Visible edges: edge k from corner k to k+1, outward normal (counter-clockwise polygon).
  a, b = corners, np.roll(corners, -1, axis=2)
  edge = b - a
  length = np.linalg.norm(edge, axis=-1)
  normal = np.stack([edge[..., 1], -edge[..., 0]], -1) / np.maximum(length, 1e-9)[..., None]
  mid = 0.5 * (a + b)
  facing = -np.sum(normal * mid, -1) / np.maximum(np.linalg.norm(mid, axis=-1), 1e-9)  # cos(incid.)
  weight = np.where(facing > 0, length * facing, 0.0)  # [T,A,4]
  outline = weight.sum(-1)
  pre = world.preset  # the world's radar settings (synth_world.Preset)
  gain = np.maximum(_GAIN, pre.radar_min_gain) * pre.radar_gain
  lam = gain[world.cls] * (0.8 + 0.45 * outline) * np.sqrt(25.0 / np.maximum(rng_c, 12.0))
  counts = np.where(in_view, rng.poisson(lam), 0)
  flat = np.repeat(np.arange(n_t * n_obj), counts.ravel())
  ti, owner = flat // n_obj, flat % n_obj
  k = len(flat)
  cum = np.cumsum(weight[ti, owner], -1) / np.maximum(outline[ti, owner], 1e-9)[:, None]
  e = np.minimum((rng.random(k)[:, None] > cum).sum(1), 3)
  f = rng.random(k)[:, None]
  depth = np.abs(rng.normal(0.0, pre.radar_inset, k))[:, None]
  pts = a[ti, owner, e] + f * edge[ti, owner, e] - depth * normal[ti, owner, e]

  # Occlusion by nearer objects of the same sweep (azimuth intervals of their corners).
  az_corner = np.arctan2(corners[..., 1], corners[..., 0])
  lo, hi = az_corner.min(-1), az_corner.max(-1)  # [T,A]
  near = np.linalg.norm(corners, axis=-1).min(-1)
  p_r, p_az = np.linalg.norm(pts, axis=1), np.arctan2(pts[:, 1], pts[:, 0])
  blocker = (in_view[ti] & (p_az[:, None] > lo[ti]) & (p_az[:, None] < hi[ti])
             & (near[ti] < p_r[:, None] - 0.5) & (np.arange(n_obj)[None] != owner[:, None]))
  keep = ~blocker.any(1) | (rng.random(k) < pre.multipath)
  ti, owner, p_r, p_az = ti[keep], owner[keep], p_r[keep], p_az[keep]

  # Clutter: static roadside reflectors (each returns with some probability) and ghosts.
  refl = to_sensor(np.broadcast_to(world.reflectors, (n_t,) + world.reflectors.shape))  # [T,P,2]
  r_r, r_az = np.linalg.norm(refl, axis=-1), np.arctan2(refl[..., 1], refl[..., 0])
  seen = ((refl[..., 0] > 0) & (np.abs(r_az) < NEAR_FOV) & (r_r < NEAR_RANGE)
          & (rng.random(r_r.shape) < pre.reflector_p))
  r_t = np.nonzero(seen)[0]
  n_ghost = rng.poisson(pre.ghost_rate, n_t) + 1  # at least one point per sweep
  g_t = np.repeat(np.arange(n_t), n_ghost)
  g_r = rng.uniform(8.0, NEAR_RANGE, len(g_t))
  g_az = rng.uniform(-NEAR_FOV, NEAR_FOV, len(g_t))

  sweep = np.concatenate([ti, r_t, g_t])
  all_r = np.concatenate([p_r, r_r[seen], g_r])
  all_az = np.concatenate([p_az, r_az[seen], g_az])
  owners = np.concatenate([owner, -np.ones(len(r_t) + len(g_t), int)])
  ghost = np.r_[np.zeros(len(owner) + len(r_t), bool), np.ones(len(g_t), bool)]
  n = len(all_r)
  # Polar noise, then the sensor's position resolution.
  all_r = all_r + rng.normal(0.0, SIGMA_RANGE, n) * (1 + all_r / 100)
  all_az = all_az + rng.normal(0.0, SIGMA_AZ, n)
  u = np.stack([np.cos(all_az), np.sin(all_az)], -1)
  obj = owners >= 0
  o = np.maximum(owners, 0)
  v_abs = np.where(obj[:, None], v_obj[sweep, o], 0.0)
  v_rad = np.sum(v_abs * u, 1)
  vr = v_rad + rng.normal(0.0, SIGMA_V, n)
  vr_raw = np.sum((v_abs - v_sensor[sweep]) * u, 1) + rng.normal(0.0, SIGMA_V, n)

  # Sensor flags, following the motion.
  spd = np.where(obj, speed[sweep, o], 0.0)
  moving = spd > 0.5
  radial = np.abs(v_rad) / np.maximum(spd, 1e-6)
  dyn = np.where(moving, np.where(radial < 0.35, 6, np.where(v_rad < 0, 2, 0)),
                 rng.choice([1, 1, 1, 1, 1, 1, 3, 3, 5], n))
  vehicle = np.isin(world.cls[o], [0, 1, 2, 3, 4, 6, 7])
  stopped = obj & ~moving & ~world.parked[o] & vehicle
  dyn = np.where(stopped & (rng.random(n) < 0.5), 7, dyn)
  dyn = np.where(~obj & (rng.random(n) < 0.03), 4, dyn)
  ambig = np.where(rng.random(n) < 0.96, 3, np.where(moving, 1, 4))
  inval = np.where(rng.random(n) < 0.93, 0, rng.choice(_VALID_CODES, n))
  inval = np.where(ghost, np.where(rng.random(n) < 0.7, rng.choice(_INVALID_CODES, n), 0), inval)
  class_rcs = np.array([sw.CLASSES[c].rcs for c in sw.CLASS_NAMES])
  rcs_mean = np.where(obj, class_rcs[world.cls[o]], np.where(ghost, -6.0, 2.0))
  out = np.zeros((n, 18))
  out[:, 0:2] = np.round(all_r[:, None] * u / QUANT) * QUANT
  out[:, 3] = dyn
  out[:, 5] = np.round((rcs_mean + rng.normal(0, 3.0, n)) * 2) / 2
  out[:, 6:8] = np.round(vr_raw[:, None] * u / 0.25) * 0.25
  out[:, 8:10] = vr[:, None] * u
  out[:, 10] = 1
  out[:, 11] = ambig
  out[:, 12] = 19 + (all_r > 40) + rng.integers(0, 2, n)
  out[:, 13] = 19 + rng.integers(0, 2, n)
  out[:, 14] = inval
  out[:, 15] = np.where(ghost, rng.integers(3, 8, n), np.where(rng.random(n) < 0.8, 1, 3))
  out[:, 16] = rng.integers(16, 20, n)
  out[:, 17] = 3
  order = np.argsort(sweep, kind='stable')
  splits = np.cumsum(np.bincount(sweep, minlength=n_t))[:-1]
  result = []
  for p, ow in zip(np.split(out[order], splits), np.split(owners[order], splits)):
    p[:, 4] = np.arange(len(p))  # cluster id within the sweep
    result.append((p, ow))
  return result


def write_pcd(path, points: np.ndarray) -> None:
  """Writes points [N,18] (FIELDS order, N >= 1) as a binary PCD v0.7 file like nuScenes'."""
  n = len(points)
  if n < 1:
    raise ValueError(f'{path}: a nuScenes radar PCD needs at least one point (got 0)')
  rec = np.zeros(n, _DTYPE)
  for i, name in enumerate(FIELDS):
    rec[name] = points[:, i]
  header = ('# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n'
            f'FIELDS {" ".join(FIELDS)}\nSIZE {" ".join(map(str, _SIZES))}\n'
            f'TYPE {" ".join(_TYPES)}\nCOUNT {" ".join(["1"] * 18)}\n'
            f'WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n')
  # Real nuScenes scans carry zero padding after the points; the devkit's reader needs at least
  # one byte after the last field (it asserts end < len(data)).
  with open(path, 'wb') as f:
    f.write(header.encode() + rec.tobytes() + bytes(_DTYPE.itemsize))
