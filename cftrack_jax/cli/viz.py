"""`cftrack viz`: one scene's tracks drawn into PNG frames and a video (cftrack_jax/viz)."""

from __future__ import annotations

import argparse
import pathlib
import sys

from cftrack_jax.cli import common

HELP = "draw one scene's tracks: camera + BEV frames and a video"


def add_flags(p: argparse.ArgumentParser) -> None:
  p.add_argument('--results', required=True, help='results folder or tracking_results.json')
  p.add_argument('--dataroot', required=True)
  p.add_argument('--version', default='v1.0-mini')
  p.add_argument('--scene', required=True, help='scene name, e.g. scene-0916')
  p.add_argument('--out', required=True)
  p.add_argument('--cameras', type=common.csv, default=('CAM_FRONT',))
  p.add_argument('--max-frames', type=int, default=None)
  p.add_argument('--fmt', choices=('mp4', 'gif'), default='mp4')
  p.add_argument('--no-gt', dest='with_gt', action='store_false',
                 help='do not draw the ground truth')


def run(args) -> int:
  """`cftrack viz --results R --dataroot D --version V --scene NAME --out DIR [--cameras ...]`.

  Reads args.results (a results folder or its tracking_results.json), args.dataroot,
  args.version, args.scene, args.out, args.cameras (a tuple or 'CAM_A,CAM_B'; default
  CAM_FRONT) and, when present, args.max_frames, args.with_gt, args.fmt. Bad input prints one
  line naming it and returns 2.
  """
  # pylint: disable=g-import-not-at-top (OpenCV and the devkit: only to run)
  from cftrack_jax.data import nuscenes_reader
  from cftrack_jax.viz import render
  from cftrack_jax.viz import scene

  # pylint: enable=g-import-not-at-top
  cameras = getattr(args, 'cameras', None) or ('CAM_FRONT',)
  if isinstance(cameras, str):
    cameras = common.csv(cameras)
  version = getattr(args, 'version', None) or 'v1.0-mini'
  try:
    results = scene.load_results(args.results)  # before the slow dataset load
    tables = pathlib.Path(args.dataroot) / version
    if not (tables / 'scene.json').is_file():
      raise scene.VizError(f'no nuScenes tables at {tables} (check --dataroot and --version)')
    nusc = nuscenes_reader.load_nuscenes(version, args.dataroot)
    written = render.render_scene(nusc, results, args.scene, args.out, cameras=cameras,
                                  max_frames=getattr(args, 'max_frames', None),
                                  with_gt=getattr(args, 'with_gt', True),
                                  fmt=getattr(args, 'fmt', 'mp4'))
  except scene.VizError as e:
    print(f'cftrack viz: error: {e}', file=sys.stderr)
    return 2
  print(f'wrote {len(written["frames"])} frames to {pathlib.Path(args.out) / "frames"}'
        + (f' and {written["video"]}' if written['video'] else ''))
  return 0
