"""Camera images of the synthetic world, drawn with OpenCV.

The ground is a top-down texture of the scene (grass, sidewalks, asphalt, lane markings, a
crosswalk), drawn once per scene and warped into each image through the ground-plane homography;
above the horizon a sky gradient, and distance fog blends both towards the horizon colour.
Objects are shaded boxes: back faces culled, each visible face filled with its class colour
times a Lambert term of the scene's sun (sides darker than tops), with class-dependent decals
(windows, wheels, lights, heads, cone stripes, barrier blocks). Boxes are drawn far to near
(painter's algorithm on the distance to each box's nearest point) and every face is clipped
against a near plane in front of the camera before projection, so geometry behind the camera
never wraps around. The same pass draws object ids into a quarter-resolution label buffer that
gives each object's visible fraction. Sensor noise, per-frame exposure flicker and JPEG
compression finish the image.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from cftrack_jax.data.synth import world as sw

Z_NEAR = 0.3  # near clipping plane, metres in front of the camera
TEX_RES = 0.2  # ground texture, metres per texel
LABEL_SCALE = 4  # the label buffer is 1/4 of the image in each direction


@dataclasses.dataclass(frozen=True)
class Camera:
  """A pinhole camera on the ego: intrinsics K [3,3], sensor->ego rotation R [3,3], offset t [3]."""
  channel: str
  K: np.ndarray
  R: np.ndarray
  t: np.ndarray
  width: int = 1600
  height: int = 900


# Faces of a box with corners indexed by (x: +l/2 -> bit 0 clear, y: +w/2 -> bit 1 clear,
# z: top -> bit 2 clear); each face is (c0 bottom-left, c1 bottom-right, c2 top-right, c3 top-left)
# seen from outside, plus its name (the left face runs front -> back, the right back -> front).
_CORNER_SIGNS = np.array([[sx, sy, sz] for sz in (0, 1) for sy in (1, -1) for sx in (1, -1)], float)
_FACES = (
    ('front', (6, 4, 0, 2)), ('back', (5, 7, 3, 1)), ('left', (4, 5, 1, 0)),
    ('right', (7, 6, 2, 3)), ('top', (2, 0, 1, 3)),
)
_NORMALS = {'front': (1, 0, 0), 'back': (-1, 0, 0), 'left': (0, 1, 0), 'right': (0, -1, 0),
            'top': (0, 0, 1)}

_DARK, _GLASS, _TYRE = (40, 40, 40), (70, 55, 45), (25, 25, 25)
_LAMP, _TAIL, _SKIN = (170, 230, 250), (30, 30, 200), (120, 160, 215)
# Per class and face: decals (a0, a1, b0, b1, BGR colour) in face coordinates (a across, b up).
_SIDES = ('left', 'right')
_DECALS = {
    'car': {'left': [(0.22, 0.78, 0.58, 0.92, _GLASS), (0.12, 0.27, 0, 0.3, _TYRE),
                     (0.73, 0.88, 0, 0.3, _TYRE)],
            'front': [(0.1, 0.9, 0.6, 0.9, _GLASS), (0.05, 0.22, 0.32, 0.45, _LAMP),
                      (0.78, 0.95, 0.32, 0.45, _LAMP)],
            'back': [(0.12, 0.88, 0.62, 0.9, _GLASS), (0.04, 0.2, 0.35, 0.5, _TAIL),
                     (0.8, 0.96, 0.35, 0.5, _TAIL)],
            'top': [(0.25, 0.7, 0.15, 0.85, _GLASS)]},
    'truck': {'left': [(0.05, 0.22, 0.6, 0.85, _GLASS), (0.08, 0.2, 0, 0.2, _TYRE),
                       (0.8, 0.92, 0, 0.2, _TYRE), (0.25, 0.98, 0.3, 0.35, _DARK)],
              'front': [(0.08, 0.92, 0.6, 0.85, _GLASS), (0.05, 0.2, 0.2, 0.3, _LAMP),
                        (0.8, 0.95, 0.2, 0.3, _LAMP)],
              'back': [(0.48, 0.52, 0.1, 0.95, _DARK), (0.05, 0.15, 0.1, 0.18, _TAIL),
                       (0.85, 0.95, 0.1, 0.18, _TAIL)]},
    'bus': {'left': [(0.04 + 0.12 * k, 0.14 + 0.12 * k, 0.5, 0.85, _GLASS) for k in range(8)]
                    + [(0.1, 0.18, 0, 0.15, _TYRE), (0.75, 0.83, 0, 0.15, _TYRE)],
            'front': [(0.05, 0.95, 0.45, 0.9, _GLASS), (0.05, 0.2, 0.12, 0.2, _LAMP),
                      (0.8, 0.95, 0.12, 0.2, _LAMP)],
            'back': [(0.15, 0.85, 0.6, 0.85, _GLASS), (0.05, 0.15, 0.15, 0.25, _TAIL),
                     (0.85, 0.95, 0.15, 0.25, _TAIL)]},
    'trailer': {'left': [(0.05, 0.95, 0.14, 0.18, (40, 40, 190)), (0.78, 0.86, 0, 0.15, _TYRE),
                         (0.88, 0.96, 0, 0.15, _TYRE)],
                'back': [(0.49, 0.51, 0.1, 0.97, _DARK), (0.05, 0.95, 0.08, 0.12, (40, 40, 190))]},
    'construction_vehicle': {'left': [(0.1, 0.4, 0.55, 0.9, _GLASS), (0.0, 1.0, 0.0, 0.3, _DARK),
                                      (0.5, 0.95, 0.55, 0.65, (30, 30, 30))],
                             'front': [(0.1, 0.9, 0.55, 0.9, _GLASS), (0.0, 1.0, 0.0, 0.3, _DARK)],
                             'back': [(0.0, 1.0, 0.0, 0.3, _DARK)]},
    'pedestrian': {f: [(0, 1, 0.86, 1, _SKIN), (0, 1, 0, 0.46, _DARK), (0.3, 0.7, 0.0, 0.46,
                                                                         (90, 70, 60))]
                   for f in ('left', 'right', 'front', 'back')}
                  | {'top': [(0, 1, 0, 1, (30, 35, 45))]},
    'motorcycle': {'left': [(0.0, 0.3, 0, 0.42, _TYRE), (0.7, 1.0, 0, 0.42, _TYRE),
                            (0.35, 0.65, 0.6, 1.0, (60, 50, 45))],
                   'front': [(0.35, 0.65, 0.45, 0.6, _LAMP)],
                   'back': [(0.35, 0.65, 0.45, 0.55, _TAIL)]},
    'bicycle': {'left': [(0.0, 0.35, 0, 0.5, _TYRE), (0.65, 1.0, 0, 0.5, _TYRE),
                         (0.3, 0.7, 0.62, 1.0, (90, 120, 150))]},
    'traffic_cone': {f: [(0, 1, 0.45, 0.58, (245, 245, 245)), (0, 1, 0.7, 0.8, (245, 245, 245)),
                         (0, 1, 0, 0.08, _DARK)] for f in ('left', 'right', 'front', 'back')},
    'barrier': {f: [(0.25 * k, 0.25 * k + 0.125, 0.1, 0.9, (240, 240, 240)) for k in range(4)]
                for f in ('left', 'right')},
}
_BUILDING = {f: [((c + 0.2) / 6, (c + 0.8) / 6, (r + 0.35) / 5, (r + 0.8) / 5, (95, 80, 70))
                 for r in range(5) for c in range(6)] + [(0.4, 0.6, 0.0, 0.12, (50, 50, 55))]
             for f in ('left', 'right', 'front', 'back')}
for _d in _DECALS.values():  # the right side mirrors the left
  if 'left' in _d and 'right' not in _d:
    _d['right'] = [(1 - a1, 1 - a0, b0, b1, c) for a0, a1, b0, b1, c in _d['left']]


def camera_from_record(channel: str, cs: dict) -> Camera:
  """A Camera from a calibrated_sensor record (translation, rotation wxyz, camera_intrinsic)."""
  from pyquaternion import Quaternion  # pylint: disable=g-import-not-at-top
  return Camera(channel, np.array(cs['camera_intrinsic'], float),
                Quaternion(cs['rotation']).rotation_matrix, np.array(cs['translation'], float))


def _ego_matrix(xy, yaw):
  c, s = np.cos(yaw), np.sin(yaw)
  m = np.eye(4)
  m[:2, :2] = [[c, -s], [s, c]]
  m[:2, 3] = xy
  return m


def world_to_camera(cam: Camera, ego_xy, ego_yaw) -> np.ndarray:
  """[4,4] world -> camera frame for the ego at (xy, yaw) on flat ground."""
  ego = _ego_matrix(ego_xy, ego_yaw)
  sensor = np.eye(4)
  sensor[:3, :3], sensor[:3, 3] = cam.R, cam.t
  return np.linalg.inv(ego @ sensor)


class SceneTexture:
  """The ground of one scene as a top-down BGR texture plus the maps from it to images."""

  def __init__(self, world: sw.World, rng: np.random.Generator):
    road, light = world.road, world.light
    pts = np.concatenate([road[:, :2], world.side])
    lo, hi = pts.min(0) - 60, pts.max(0) + 60
    self.origin = lo
    w, h = np.ceil((hi - lo) / TEX_RES).astype(int)
    small = rng.uniform(0.6, 1.4, (h // 40 + 2, w // 40 + 2, 1)).astype(np.float32)
    blobs = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)[..., None]
    grass = np.array([45, 115, 95], np.float32) * light['grass_tone']
    cv2.setRNGSeed(int(rng.integers(2 ** 31)))
    grain = np.empty((h, w), np.float32)
    cv2.randn(grain, 0.0, 10.0)
    tex = np.clip(blobs * grass + grain[..., None], 0, 255).astype(np.uint8)

    def px(xy):  # world -> texel coordinates with 2 fractional bits, as int32 polyline
      return np.round((np.asarray(xy) - lo) / TEX_RES * 4).astype(np.int32).reshape(-1, 1, 2)

    def band(line, d0, d1, color):
      """Strip between lateral offsets d0 < d1 of a polyline."""
      left, right = sw.offset(line, d1)[:, :2], sw.offset(line, d0)[:, :2]
      step = 40
      for i in range(0, len(line) - 1, step):
        j = min(i + step + 1, len(line))
        poly = np.concatenate([left[i:j], right[i:j][::-1]])
        cv2.fillPoly(tex, [px(poly)], color, lineType=cv2.LINE_AA, shift=2)

    tone = light['road_tone']
    side_line = np.stack([np.linspace(world.side[0, 0], world.side[1, 0], 480),
                          np.linspace(world.side[0, 1], world.side[1, 1], 480)], -1)
    ang = np.arctan2(*(world.side[1] - world.side[0])[::-1])
    side_line = np.concatenate([side_line, np.full((480, 1), ang)], -1)
    band(road, -13.5, 13.5, (150, 150, 148))  # sidewalks
    band(side_line, -13.5, 13.5, (150, 150, 148))
    band(road, -10.3, 10.3, (tone * 0.85,) * 3)  # parking strips
    band(road, -7.0, 7.0, (tone,) * 3)
    band(side_line, -7.0, 7.0, (tone,) * 3)
    white, yellow = (215, 215, 215), (40, 180, 215)
    for d in (-0.15, 0.15):
      band(road, d - 0.06, d + 0.06, yellow)
    for d in (-6.85, 6.85):
      band(road, d - 0.08, d + 0.08, white)
    dash = int(3.0 / sw.DS)
    for d in (-sw.LANE, sw.LANE):
      for i in range(0, len(road) - dash, 4 * dash):
        band(road[i:i + dash + 1], d - 0.07, d + 0.07, white)
    s_cw = world.junction + 11.0  # zebra crossing where the pedestrians cross
    for k in range(-6, 7):
      p = sw.along(road, s_cw, 1.0 * k)
      t = np.array([np.cos(p[2]), np.sin(p[2])])
      n = np.array([-t[1], t[0]])
      poly = [p[:2] + a * t + b * n
              for a, b in ((-1.5, -0.25), (1.5, -0.25), (1.5, 0.25), (-1.5, 0.25))]
      cv2.fillConvexPoly(tex, px(poly), white, lineType=cv2.LINE_AA, shift=2)
    cv2.randn(grain, 0.0, 5.0)  # asphalt grain and wear
    self.tex = np.clip(tex + grain[..., None], 0, 255).astype(np.uint8)

  def texel_to_world(self) -> np.ndarray:
    """[3,3] texel (u, v, 1) -> world ground (x, y, 1)."""
    return np.array([[TEX_RES, 0, self.origin[0]], [0, TEX_RES, self.origin[1]], [0, 0, 1]])


def _background(cam: Camera, light: dict):
  """Per-camera constants: ground weight g [H,W,1], sky/fog term [H,W,3] (float32), horizon row.

  The fields are smooth, so they are computed at 1/4 resolution and resized.
  """
  q = LABEL_SCALE
  u, v = np.meshgrid(np.arange(cam.width // q) * q + q / 2, np.arange(cam.height // q) * q + q / 2)
  rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T @ cam.R.T  # ego frame
  dz = rays[..., 2]
  ground = dz < -1e-4
  dist = np.where(ground, cam.t[2] / np.maximum(-dz, 1e-4) * np.linalg.norm(rays[..., :2], axis=-1),
                  1e4)
  g = ground * np.exp(-dist / light['fog'])
  elev = np.clip(dz / np.maximum(np.linalg.norm(rays, axis=-1), 1e-6), 0, 1)[..., None]
  sky = light['sky_low'] + (light['sky_top'] - light['sky_low']) * np.sqrt(elev / 0.4).clip(0, 1)
  fog = np.where(ground[..., None], light['sky_low'], sky) * (1 - g[..., None])
  size = (cam.width, cam.height)
  g = cv2.resize(g.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)[..., None]
  fog = cv2.resize(fog.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
  rows = np.flatnonzero(ground.any(1))
  horizon = max(int(rows[0]) * q - q, 0) if len(rows) else cam.height
  return g, fog, horizon


def _clip_near(poly: np.ndarray) -> np.ndarray:
  """Clips a convex polygon [P,3] (camera frame) to z >= Z_NEAR (Sutherland-Hodgman)."""
  out = []
  n = len(poly)
  for i in range(n):
    a, b = poly[i], poly[(i + 1) % n]
    ina, inb = a[2] >= Z_NEAR, b[2] >= Z_NEAR
    if ina:
      out.append(a)
    if ina != inb:
      f = (Z_NEAR - a[2]) / (b[2] - a[2])
      out.append(a + f * (b - a))
  return np.array(out).reshape(-1, 3)


def _raster_area(polys, shape) -> int:
  """Pixels of an image of `shape` that the polygons (4 fractional bits) cover together."""
  if not polys:
    return 0
  pts = np.concatenate(polys) >> 4
  x0, y0 = np.maximum(pts.min(0) - 1, 0)
  x1, y1 = np.minimum(pts.max(0) + 2, (shape[1], shape[0]))
  if x1 <= x0 or y1 <= y0:
    return 0
  scratch = np.zeros((y1 - y0, x1 - x0), np.uint8)
  for p in polys:
    cv2.fillConvexPoly(scratch, p - (np.array([x0, y0]) << 4), 1, shift=4)
  return int(np.count_nonzero(scratch))


def box_corners(centre, size, yaw) -> np.ndarray:
  """[8,3] world corners of a box (centre [3], size (w, l, h), yaw), indexed as _CORNER_SIGNS."""
  w, l, h = size
  local = np.stack([_CORNER_SIGNS[:, 0] * l / 2, _CORNER_SIGNS[:, 1] * w / 2,
                    (0.5 - _CORNER_SIGNS[:, 2]) * h], -1)
  c, s = np.cos(yaw), np.sin(yaw)
  rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
  return local @ rot.T + np.asarray(centre)


class Renderer:
  """Draws one scene's frames for a set of cameras."""

  def __init__(self, world: sw.World, cameras: list[Camera], seed: int, scene_index: int):
    self.world, self.cameras = world, cameras
    rng = np.random.default_rng([seed, scene_index, 11])
    self.ground = SceneTexture(world, rng)
    self.bg = {c.channel: _background(c, world.light) for c in cameras}
    h = max(c.height for c in cameras) + 64
    w = max(c.width for c in cameras) + 64
    self.noise = np.empty((h, w, 3), np.int16)
    cv2.setRNGSeed(int(rng.integers(2 ** 31)))
    cv2.randn(self.noise, 0.0, world.light['noise'])
    self.seed, self.scene_index = seed, scene_index

  def render(self, cam: Camera, t: float, frame: int, objects: bool = True):
    """Renders camera `cam` at time t (frame index `frame` seeds the noise); objects=False leaves
    the agents out (ground and scenery only).

    Returns:
      image: uint8 [H,W,3] BGR (before JPEG compression).
      visible: [A] visible pixels of each agent (occlusion and image borders applied).
      full: [A] pixels each agent would cover alone (clipped to the image).
    """
    world, light = self.world, self.world.light
    rng = np.random.default_rng([self.seed, self.scene_index, frame, sum(map(ord, cam.channel))])
    ego_xy, ego_yaw, _, _ = world.ego_at(t)
    w2c = world_to_camera(cam, ego_xy, ego_yaw)
    p = cam.K @ w2c[:3]  # [3,4] world -> image
    g, fog, top = self.bg[cam.channel]
    shift = np.array([[1, 0, 0], [0, 1, -top], [0, 0, 1]], float)  # warp only below the horizon
    hom = shift @ p[:, [0, 1, 3]] @ self.ground.texel_to_world()
    img = fog.copy()
    if top < cam.height:
      ground = cv2.warpPerspective(self.ground.tex, hom, (cam.width, cam.height - top),
                                   flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
      img[top:] += ground.astype(np.float32) * g[top:]
    exposure = light['exposure'] * rng.uniform(0.97, 1.03)
    img = np.clip(img * exposure, 0, 255).astype(np.uint8)
    n = world.num_agents
    label = np.zeros((cam.height // LABEL_SCALE, cam.width // LABEL_SCALE), np.uint16)
    full = np.zeros(n)
    self._draw_objects(img, label, full, cam, w2c, t, exposure, agents=objects)
    counts = np.bincount(label.ravel(), minlength=n + 1)[1:] * LABEL_SCALE ** 2
    dy, dx = rng.integers(0, 64, 2)  # sensor noise: a random window of the scene's noise field
    noise = self.noise[dy:dy + cam.height, dx:dx + cam.width]
    img = np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)
    return img, counts.astype(float), full

  def _draw_objects(self, img, label, full, cam, w2c, t, exposure, agents=True):
    """Paints agents (label i + 1, unless not `agents`) and scenery (label 0) far to near."""
    world, light = self.world, self.world.light
    centre, yaw, _, _ = world.agents_at(t)
    scen = world.scenery
    n = world.num_agents
    centres = np.concatenate([centre, np.c_[scen[:, :2], scen[:, 5] / 2]])
    yaws = np.concatenate([yaw, scen[:, 2]])
    sizes = np.concatenate([world.size, scen[:, 3:6]])
    colors = np.concatenate([world.color, scen[:, 6:9]])
    cam_pos = np.linalg.inv(w2c)[:3, 3]
    cam_fwd = np.linalg.inv(w2c)[:3, 2]
    rel = centres[:, :2] - cam_pos[:2]
    reach = np.hypot(sizes[:, 0], sizes[:, 1])
    near = np.maximum(np.linalg.norm(rel, axis=1) - reach / 2, 0.0)
    ahead = rel @ cam_fwd[:2] > -reach
    order = [i for i in np.argsort(-near, kind='stable')
             if ahead[i] and near[i] < 150.0 and (agents or i >= n)]
    sun = light['sun']
    for i in order:
      if i < n:
        name = sw.CLASS_NAMES[world.cls[i]]
        decals = _DECALS.get(name, {})
        if name in ('bicycle', 'motorcycle') and not world.rider[i]:
          decals = {f: d[:2] for f, d in decals.items()}
      else:
        decals = _BUILDING if scen[i - n, 9] == 1 else {}
      corners = box_corners(centres[i], sizes[i], yaws[i])
      cc = corners @ w2c[:3, :3].T + w2c[:3, 3]
      if (cc[:, 2] < Z_NEAR).all():
        continue
      c, s = np.cos(yaws[i]), np.sin(yaws[i])
      rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
      fog = np.exp(-near[i] / light['fog'])
      body = colors[i]
      faces = []
      for face, idx in _FACES:
        normal = rot @ np.array(_NORMALS[face], float)
        fc = corners[list(idx)].mean(0)
        if np.dot(normal, cam_pos - fc) <= 0:
          continue
        shade = light['ambient'] + (1 - light['ambient']) * max(0.0, float(normal @ sun))
        shade *= 1.0 if face == 'top' else 0.85
        quads = np.array([(0, 1, 0, 1, *body)] + [(a0, a1, b0, b1, *col) for a0, a1, b0, b1, col
                                                   in decals.get(face, ())], float)
        q = cc[list(idx)]
        a = quads[:, [0, 1, 1, 0]][..., None]  # [Q,4,1] corner coefficients
        bb = quads[:, [2, 2, 3, 3]][..., None]
        pts = q[0] + a * (q[1] - q[0]) + bb * (q[3] - q[0])  # [Q,4,3] camera frame
        colours = np.clip((quads[:, 4:] * shade * fog + light['sky_low'] * (1 - fog)) * exposure,
                          0, 255)
        if (q[:, 2] >= Z_NEAR).all():
          uv = pts @ cam.K.T
          polys = list(uv[..., :2] / uv[..., 2:])
        else:
          polys = []
          for quad in pts:
            poly = _clip_near(quad) @ cam.K.T
            polys.append(poly[:, :2] / poly[:, 2:] if len(poly) >= 3 else None)
        for j, (uv, colour) in enumerate(zip(polys, colours)):
          if uv is None:
            continue
          cv2.fillConvexPoly(img, np.round(uv * 16).astype(np.int32), colour.tolist(),
                             lineType=cv2.LINE_AA, shift=4)
          if j == 0:  # the face itself, into the label buffer
            faces.append(np.round(uv * 16 / LABEL_SCALE).astype(np.int32))
            cv2.fillConvexPoly(label, faces[-1], int(i + 1) if i < n else 0, shift=4)
      if i < n:
        full[i] = _raster_area(faces, label.shape) * LABEL_SCALE ** 2
