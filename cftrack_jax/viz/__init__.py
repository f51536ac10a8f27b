"""Pictures of tracking results: camera frames with projected 3D boxes, a bird's-eye view, a video.

Input is a nuScenes tracking submission (`results[sample_token]` = list of global boxes with a
`tracking_id`) and the dataset it was made on. For every key frame of one scene we draw, with
OpenCV on the full-resolution image (anti-aliased, sub-pixel), then downscale once:

* each requested camera: the tracked boxes projected through the devkit's `Box` and `view_points`
  (global -> ego -> camera with the camera's own ego pose and calibration), coloured by track id,
  an id label, the image displacement of each track since the previous frame (the quantity
  CenterTrack regresses), the radar points of every radar that sees into the image coloured by
  depth or radial velocity, and the ground truth in thin grey;
* a bird's-eye view centred on the ego vehicle (x forward = up, y left = left): the tracks'
  trajectories so far, the boxes as oriented rectangles with a velocity arrow, the ego vehicle,
  the cameras' fields of view and all radar points.

The panels are placed side by side (cameras in rows of three, the BEV to their right), written
as PNG frames and as an MP4 (OpenCV `mp4v`) or a GIF (Pillow) of the scene: `render_scene`.

Modules: scene.py (results and nuScenes reading, poses), draw.py (panels, colours, text),
video.py (pictures -> PNGs and a video), render.py (`iter_frames`, `render_scene`); the command,
`cftrack viz`, is cftrack_jax/cli/viz.py.
"""

from cftrack_jax.viz.draw import PALETTE
from cftrack_jax.viz.draw import RadarColors
from cftrack_jax.viz.draw import track_color
from cftrack_jax.viz.render import iter_frames
from cftrack_jax.viz.render import render_scene
from cftrack_jax.viz.scene import load_results
from cftrack_jax.viz.scene import VizError

__all__ = ['PALETTE', 'RadarColors', 'VizError', 'iter_frames', 'load_results', 'render_scene',
           'track_color']
