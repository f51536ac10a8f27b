"""`cftrack viz`: one scene's tracks drawn into PNG frames and a video."""

from __future__ import annotations

import pathlib
import sys

from cftrack_jax.data import nuscenes_reader
from cftrack_jax.viz import render
from cftrack_jax.viz import scene
from cftrack_jax.viz.scene import VizError


def run(args) -> int:
  """`cftrack viz --results R --dataroot D --version V --scene NAME --out DIR [--cameras ...]`.

  Reads args.results (a results folder or its tracking_results.json), args.dataroot,
  args.version, args.scene, args.out, args.cameras (a tuple or 'CAM_A,CAM_B'; default
  CAM_FRONT) and, when present, args.max_frames, args.with_gt, args.fmt. Bad input prints one
  line naming it and returns 2.
  """
  cameras = getattr(args, 'cameras', None) or ('CAM_FRONT',)
  if isinstance(cameras, str):
    cameras = tuple(c for c in cameras.split(',') if c)
  version = getattr(args, 'version', None) or 'v1.0-mini'
  try:
    results = scene.load_results(args.results)  # before the slow dataset load
    tables = pathlib.Path(args.dataroot) / version
    if not (tables / 'scene.json').is_file():
      raise VizError(f'no nuScenes tables at {tables} (check --dataroot and --version)')
    nusc = nuscenes_reader.load_nuscenes(version, args.dataroot)
    written = render.render_scene(nusc, results, args.scene, args.out, cameras=cameras,
                                  max_frames=getattr(args, 'max_frames', None),
                                  with_gt=getattr(args, 'with_gt', True),
                                  fmt=getattr(args, 'fmt', 'mp4'))
  except VizError as e:
    print(f'cftrack viz: error: {e}', file=sys.stderr)
    return 2
  print(f'wrote {len(written["frames"])} frames to {pathlib.Path(args.out) / "frames"}'
        + (f' and {written["video"]}' if written['video'] else ''))
  return 0
