"""One scene's pictures: each key frame's camera panels and bird's-eye view, then the files.

`iter_frames` checks the whole request (scene, results of its samples, cameras) before drawing
anything, then for each key frame reads the cameras and radars (scene.py), draws the panels
(draw.py) and places them side by side: cameras in rows of three, the square BEV to their right.
`render_scene` writes the pictures as PNGs and a video (video.py).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
import dataclasses
import os

import cv2
import numpy as np

from cftrack_jax.viz import draw
from cftrack_jax.viz import scene
from cftrack_jax.viz import video
from cftrack_jax.viz.scene import VizError


@dataclasses.dataclass
class _SceneState:
  """What one frame passes to the next: projected centres per camera, global trails per id."""
  centers: dict = dataclasses.field(default_factory=dict)
  trails: dict = dataclasses.field(default_factory=dict)


def iter_frames(nusc, results: Mapping[str, Sequence[Mapping]], scene_name: str,
                cameras: Sequence[str] = ('CAM_FRONT',), max_frames: int | None = None,
                with_gt: bool = True, scale: float = 0.5, min_score: float = 0.0,
                radar_colors: draw.RadarColors = draw.RadarColors(), bev_extent: float = 50.0
                ) -> Iterator[tuple[str, np.ndarray]]:
  """Yields (sample_token, [H,W,3] uint8 BGR picture) for each key frame of a scene.

  The picture is the camera grid (full resolution) with the square BEV to its right, scaled by
  `scale` (INTER_AREA). Boxes with tracking_score < min_score are left out.
  """
  tokens = scene.scene_sample_tokens(nusc, scene_name)
  if max_frames is not None:
    tokens = tokens[:max(0, int(max_frames))]
  scene.check_results(results, tokens, scene_name)
  cameras = tuple(cameras)
  if not cameras:
    raise VizError('no camera requested')
  for channel in cameras:  # fail before drawing anything
    scene.camera(nusc, nusc.get('sample', tokens[0]), channel, scene_name)
  state = _SceneState()
  for frame, token in enumerate(tokens):
    sample = nusc.get('sample', token)
    boxes = [b for b in scene.result_boxes(results[token]) if not b.score < min_score]
    gt = [nusc.get_box(a) for a in sample['anns']] if with_gt else None
    radar = scene.radar_points(nusc, sample)
    for b in boxes:
      state.trails.setdefault(b.token, []).append(b.center.copy())
    present = {b.token for b in boxes}
    trails = {t: v for t, v in state.trails.items() if t in present}

    cams = [scene.camera(nusc, sample, ch, scene_name) for ch in cameras]
    panels = []
    for cam in cams:
      image = _read_image(cam)
      state.centers[cam.channel] = draw.draw_camera(
          image, cam, boxes, gt, radar, state.centers.get(cam.channel, {}), radar_colors)
      panels.append(image)
    grid = draw.grid(panels)
    bev = draw.draw_bev(draw.BevGeometry(grid.shape[0], bev_extent), cams[0].ego_pose, cams,
                        boxes, gt, radar, trails, radar_colors)
    picture = np.concatenate([grid, bev], 1)
    draw.title(picture, f'{scene_name}  frame {frame + 1}/{len(tokens)}  {len(boxes)} tracks')
    if scale != 1.0:
      size = (int(round(picture.shape[1] * scale)), int(round(picture.shape[0] * scale)))
      picture = cv2.resize(picture, size, interpolation=cv2.INTER_AREA)
    yield token, picture


def _read_image(cam: scene.Camera) -> np.ndarray:
  """[H,W,3] uint8 BGR image of a camera; VizError if it is unreadable or not its stated size."""
  image = cv2.imread(cam.path, cv2.IMREAD_COLOR)
  if image is None:
    raise VizError(f'cannot decode image {cam.path}')
  if (image.shape[1], image.shape[0]) != cam.size:
    raise VizError(f'{cam.path} is {image.shape[1]}x{image.shape[0]}, its sample_data '
                   f'says {cam.size[0]}x{cam.size[1]}')
  return image


def render_scene(nusc, results, scene_name: str, out_dir, cameras: Sequence[str] = ('CAM_FRONT',),
                 max_frames: int | None = None, with_gt: bool = True, fmt: str | None = 'mp4',
                 scale: float = 0.5, fps: float = 2.0, **kwargs) -> dict:
  """Writes out_dir/frames/<scene>_<index>.png and out_dir/<scene>.<fmt>.

  Args:
    nusc: devkit NuScenes; results: `results` of a tracking submission, the whole submission,
      or a path (json file or folder with tracking_results.json);
    fmt: 'mp4' (OpenCV mp4v), 'gif' (Pillow, imageio's GIF backend) or None (PNGs only);
    scale: picture size relative to full resolution; fps: video frame rate (key frames are
      2 Hz); kwargs: min_score, radar_colors, bev_extent of `iter_frames`.
  Returns: {'frames': [PNG paths], 'video': path or None}.
  """
  video.check_format(fmt)
  if isinstance(results, (str, os.PathLike)):
    results = scene.load_results(results)
  elif isinstance(results.get('results'), Mapping):
    results = results['results']
  pictures = iter_frames(nusc, results, scene_name, cameras, max_frames, with_gt, scale,
                         **kwargs)
  return video.write((picture for _, picture in pictures), out_dir, scene_name, fmt, fps)
