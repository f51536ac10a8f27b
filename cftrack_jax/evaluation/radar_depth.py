"""Does the radar fix the depth? The primary depth head against the radar secondary head.

`cftrack study radar-depth --checkpoint W [--config.split=mini_val]` runs a trained network on every
frame of a split (no augmentation, the previous frame and its ground-truth heatmap as inputs,
the inference-time fusion from the primary heads' own peaks) and reads both depth heads at each
ground-truth object's centre:

    dep      the primary head, image features only (CenterNet / CenterTrack)
    dep_sec  the secondary head, image features + the radar heatmap pc_hm (CenterFusion)

Objects are split by whether radar can tell their depth at all: "with radar" when a radar pillar
falls in the object's frustum, i.e. the ground-truth-driven fusion (training's) paints its
centre; "radar used" when the inference-time fusion, driven by the network's own detections,
painted it. The table gives the mean and median absolute depth error (m) of each head per group
and per distance band, the numbers behind the README's "radar helps" table; the demo prints it.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from cftrack_jax.core import config_util
from cftrack_jax.data import cache
from cftrack_jax.data import pipeline
from cftrack_jax.data import targets as targets_lib
from cftrack_jax.model import fusion
from cftrack_jax.model import network
from cftrack_jax.model.losses import output_depth

BANDS = ((0.0, 20.0), (20.0, 35.0), (35.0, 50.0), (50.0, np.inf))   # metres of GT depth


def _centre_values(cfg, variables, batch) -> dict:
  """Per object slot [B,O]: both heads' depth at the GT centre, the GT depth and radar flags."""
  pre_hm, targets = targets_lib.make_train_inputs(batch, jax.random.key(0), cfg)
  f = batch.frame
  out = network.CFTrackNet(cfg).apply(variables, f.image, f.pre_image, pre_hm, f.pc_dep, f.calib,
                                      f.trans_output)
  gt_pc_hm = fusion.fusion_pc_hm(f.pc_dep, f.calib, f.trans_output, cfg, boxes=batch.boxes)

  def at_centre(x):  # [B,Ho,Wo,C] -> [B,O] first channel at each object's centre pixel
    flat = x.reshape(x.shape[0], -1, x.shape[-1])[..., 0]
    return jnp.take_along_axis(flat, targets.ind, axis=1)

  scale = cfg.data.max_pc_dist if cfg.fusion.get('normalize_depth', True) else 1.0

  return dict(primary=output_depth(at_centre(out['dep'])),
              secondary=output_depth(at_centre(out['dep_sec'])),
              radar_depth=at_centre(gt_pc_hm) * scale,
              gt=targets.dep[..., 0] / batch.aug_scale[:, None],
              radar=at_centre(gt_pc_hm) > 0, radar_used=at_centre(out['pc_hm']) > 0,
              mask=targets.mask > 0)


def depth_errors(cfg, variables: dict, split: str) -> dict[str, np.ndarray]:
  """Every ground-truth object of `split` (each frame of each sequence once): [N] arrays
  primary, secondary, radar_depth (the frustum's radar depth, 0 without), gt (m) and radar,
  radar_used (bool)."""
  cfg = cfg.copy_and_resolve_references()
  a = cfg.data.aug
  a.hm_disturb = a.lost_disturb = a.fp_disturb = 0.0   # the previous frame's heatmap as it was
  it = pipeline.make_train_iterator(cfg, cache.ensure_cache(cfg, progress=False), split=split,
                                    train=False, num_epochs=1, shard_index=0, shard_count=1,
                                    batch_size=1)
  step = jax.jit(lambda v, b: _centre_values(cfg, v, b))
  parts = []
  for batch in it:
    r = jax.device_get(step(variables, batch))
    m = r.pop('mask')
    parts.append({k: v[m] for k, v in r.items()})
  if not parts:
    raise ValueError(f'split {split!r} has no frames')
  return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _row(group: str, e: dict, sel: np.ndarray) -> dict:
  with_radar = sel & e['radar']
  err = {h: np.abs(e[h][sel] - e['gt'][sel]) for h in ('primary', 'secondary')}
  err['radar_depth'] = np.abs(e['radar_depth'][with_radar] - e['gt'][with_radar])
  stat = lambda f, h: float(f(err[h])) if err[h].size else float('nan')
  return dict(group=group, objects=int(sel.sum()), with_radar=int(with_radar.sum()),
              primary_mean=stat(np.mean, 'primary'), primary_median=stat(np.median, 'primary'),
              secondary_mean=stat(np.mean, 'secondary'),
              secondary_median=stat(np.median, 'secondary'),
              radar_mean=stat(np.mean, 'radar_depth'),
              radar_median=stat(np.median, 'radar_depth'))


def table(e: dict[str, np.ndarray]) -> list[dict]:
  """Rows: all objects, with / without radar, radar used at inference, and per distance band."""
  radar = e['radar']
  rows = [_row('all objects', e, np.ones_like(radar)),
          _row('with radar in the frustum', e, radar),
          _row('without radar', e, ~radar),
          _row('radar used at inference', e, e['radar_used'])]
  for lo, hi in BANDS:
    band = (e['gt'] >= lo) & (e['gt'] < hi)
    name = f'{lo:g}-{hi:g} m' if np.isfinite(hi) else f'>= {lo:g} m'
    rows += [_row(f'{name}, with radar', e, band & radar),
             _row(f'{name}, without radar', e, band & ~radar)]
  return rows


def format_table(rows: list[dict]) -> str:
  """Markdown: per group, the mean (median) absolute depth error of each head, and of the radar
  depth itself where there is one."""
  lines = ['| objects | n | primary `dep` (m) | secondary `dep_sec` (m) | the radar\'s depth (m) |',
           '|---|---|---|---|---|']
  for r in rows:
    if r['objects']:
      radar = (f"{r['radar_mean']:.2f} ({r['radar_median']:.2f})" if r['with_radar'] else '-')
      lines.append(f"| {r['group']} | {r['objects']} | {r['primary_mean']:.2f} "
                   f"({r['primary_median']:.2f}) | {r['secondary_mean']:.2f} "
                   f"({r['secondary_median']:.2f}) | {radar} |")
  return '\n'.join(lines + ['', "mean (median) absolute depth error at the objects' centres; the "
                             "radar's: the depth the frustum association paints, as it is"])


def radar_depth(workdir, split: str, dataroot: str | None = None,
                version: str | None = None) -> list[dict]:
  """The table of a training run's latest checkpoint on `split` (default: its own dataset)."""
  from cftrack_jax.evaluation import track as track_lib  # pylint: disable=g-import-not-at-top
  raw = config_util.read_run_config(pathlib.Path(workdir) / 'config.json')   # ConfigError
  cfg = track_lib.run_config(str(workdir), None, (), dataroot or raw.dataroot,
                             version or raw.version)
  _, variables = track_lib.use_learned_weights(cfg, track_lib.load_variables(str(workdir)))
  return table(depth_errors(cfg, variables, split))


def run(args: argparse.Namespace) -> int:
  """`cftrack study radar-depth`: the table of args.checkpoint on its --config's split
  (studies/configs/radar_depth.py, with the overrides)."""
  cfg = config_util.apply_overrides(config_util.load_config(args.config),
                                    getattr(args, 'overrides', ()))
  rows = radar_depth(args.checkpoint, cfg.split, args.dataroot, args.version)
  print(format_table(rows))
  if args.out:
    pathlib.Path(args.out).write_text(json.dumps(rows, indent=1) + '\n')
  return 0
