"""Pictures -> files: one PNG per frame and a video of them (MP4 via OpenCV, GIF via Pillow)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
import concurrent.futures
import os
import pathlib

import cv2
import numpy as np

from cftrack_jax.viz.scene import VizError

FORMATS = ('mp4', 'gif', None)  # None: PNG frames only


def check_format(fmt: str | None) -> None:
  """Raises VizError unless `fmt` is one of FORMATS."""
  if fmt not in FORMATS:
    raise VizError(f"video format must be 'mp4', 'gif' or None, got {fmt!r}")


def write(pictures: Iterable[np.ndarray], out_dir: str | os.PathLike, name: str,
          fmt: str | None = 'mp4', fps: float = 2.0) -> dict:
  """Writes out_dir/frames/<name>_<index>.png for each picture and out_dir/<name>.<fmt>.

  Args: pictures: [H,W,3] uint8 BGR, consumed as they come (PNG encoding overlaps with drawing
  the next ones; MP4 frames are streamed); fmt: 'mp4' (OpenCV mp4v), 'gif' (Pillow, imageio's
  GIF backend) or None (PNGs only); fps: the video's frame rate.
  Returns: {'frames': [PNG paths], 'video': path or None (also when there is no picture)}.
  """
  check_format(fmt)
  out_dir = pathlib.Path(out_dir)
  (out_dir / 'frames').mkdir(parents=True, exist_ok=True)
  video = None if fmt is None else out_dir / f'{name}.{fmt}'
  frames, writes, gif, mp4 = [], [], [], None
  try:
    # OpenCV releases the GIL while encoding a PNG.
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
      for i, picture in enumerate(pictures):
        path = str(out_dir / 'frames' / f'{name}_{i:03d}.png')
        writes.append(pool.submit(cv2.imwrite, path, picture, [cv2.IMWRITE_PNG_COMPRESSION, 1]))
        frames.append(path)
        if fmt == 'gif':
          gif.append(picture[..., ::-1])
        elif fmt == 'mp4':
          mp4 = mp4 or _mp4_writer(video, picture.shape, fps)
          mp4.write(picture)
      for path, done in zip(frames, writes):
        if not done.result():
          raise VizError(f'OpenCV could not write {path}')
  finally:
    if mp4 is not None:
      mp4.release()
  if gif:
    write_gif(video, gif, fps)
  return {'frames': frames, 'video': str(video) if frames and video else None}


def _mp4_writer(path, shape: tuple[int, ...], fps: float) -> cv2.VideoWriter:
  """An OpenCV mp4v writer of [H,W,3] frames."""
  h, w = shape[:2]
  writer = cv2.VideoWriter(os.fspath(path), cv2.VideoWriter_fourcc(*'mp4v'), fps, (w, h))
  if not writer.isOpened():
    raise VizError(f'OpenCV cannot open an mp4v video writer for {path}')
  return writer


def write_gif(path, frames: Sequence[np.ndarray], fps: float) -> None:
  """[H,W,3] RGB frames -> a looping GIF.

  Pillow (imageio's GIF backend) with a per-frame fast-octree palette: 7x faster than the
  median-cut default that `imageio.v3.imwrite` applies, and smaller files.
  """
  from PIL import Image  # pylint: disable=g-import-not-at-top
  ims = [Image.fromarray(f).quantize(255, method=Image.Quantize.FASTOCTREE) for f in frames]
  ims[0].save(path, save_all=True, append_images=ims[1:], duration=1000.0 / fps, loop=0)
