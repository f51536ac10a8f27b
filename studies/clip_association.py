"""The association parameters fitted through the soft tracker, on clips against frame pairs.

`cftrack study clip-association` fits (alpha, beta, delta, the dustbin cost u and, in scene
mode, the smoothing gains of the track state) by Adam on the clip loss of
cftrack_jax/tracking/soft.py. The data are perturbed ground truth of synthetic mini_train
(gt_detections.detect_labelled, the study's noise, training noise seeds distinct from the
evaluation's). The loss is the same for two horizons:

* clip-trained: clips of `clip_frames` frames (default 8). The soft tracker carries its own
  tracks through them, coasting, ageing, opened on false boxes, after its own mistakes.
* pair-trained: clips of 2 frames. The tracks of the second frame are the first frame's
  detections, so nothing the tracker did before counts: the pair loss's view.

Each fitted set is then the hard tracker's (alpha, beta, delta, u as cfg.track.max_cost, and
the gains as cfg.track.smooth_location / smooth_velocity). The gains act only on a track matched
before, so on pairs the assignment terms give them no gradient, the state terms
(`state_weight`) see only the location gain's first step, and the velocity gain none at all.
It is scored by the devkit on held-out synthetic mini_val and the real six-camera fixture, in
camera and in scene mode, over the evaluation noise seeds. Beside them run pixel-only (beta =
delta = 0) and the noise-matched analytic weights (association.matched_weights). The
differences are paired over seeds.

    cftrack study clip-association --synth runs/i15/synth \\
        --real ../shared/fixtures/nuscenes_real_6cam --out runs/i15/clip.json

Its settings are studies/configs/association.py's clip_association (and noise), which
`--config.key=value` overrides (e.g. `--config.clip_association.modes=scene`).
"""

from __future__ import annotations

import functools
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cftrack_jax.data import nuscenes_reader
from cftrack_jax.detections import gt as gt_detections
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import soft as soft_tracking
from cftrack_jax.tracking import tracker
from studies import association
from studies import configs as study_configs

CAMERAS6 = ('CAM_FRONT', 'CAM_FRONT_RIGHT', 'CAM_BACK_RIGHT', 'CAM_BACK', 'CAM_BACK_LEFT',
            'CAM_FRONT_LEFT')
METRICS = ('amota', 'mota', 'ids', 'frag', 'fp', 'recall')
# alpha, beta, delta, u, smooth_location, smooth_velocity at the start of every fit
INIT = (1e-2, 1e-2, 1e-2, 5.0, 0.05, 0.05)
WEIGHTS = ('alpha', 'beta', 'delta', 'max_cost')
GAINS = ('smooth_location', 'smooth_velocity')   # scene mode only


def soft_weights(theta, temperature=1.0, straight_through=False) -> soft_tracking.SoftWeights:
  """theta [6] = (log alpha, log beta, log delta, log u, logit smooth_location, logit
  smooth_velocity) -> SoftWeights."""
  w, g = jnp.exp(theta[:4]), jax.nn.sigmoid(theta[4:])
  return soft_tracking.SoftWeights(alpha=w[0], beta=w[1], delta=w[2], unmatched_cost=w[3],
                                   temperature=jnp.float32(temperature), smooth_location=g[0],
                                   smooth_velocity=g[1], straight_through=straight_through)


def theta_of(values) -> jax.Array:
  """[6] soft_weights' parameters of (alpha, beta, delta, u, smooth_location,
  smooth_velocity)."""
  v = jnp.asarray(values, jnp.float32)
  return jnp.concatenate([jnp.log(v[:4]), jnp.log(v[4:]) - jnp.log1p(-v[4:])])


def labelled(es: association.EvalSet, noise: dict, seeds, mode: str, lookback: int):
  """(frames, Detections, instances, true centres) of every sequence of `es` once per noise
  seed (gt_detections.detect_labelled).

  Camera mode: leaves [S*seeds, C, T, ...]; scene mode [S*seeds, T, C, ...] (the soft scan's
  layout). Perturbed ground truth is what `cftrack track --detections gt --noise` feeds.
  """
  scenes = association.gt_scenes(es, lookback, mode)
  detect = lambda nz, f, e: gt_detections.detect_labelled(nz, f, None, None, e)
  over = jax.jit(jax.vmap(jax.vmap(jax.vmap(detect, (None, 0, 0)), (None, 0, 0)), (None, 0, 0)))
  parts = [over(gt_detections.Noise.create(**dict(noise, seed=s)), scenes.frames, scenes.extra)
           for s in seeds]
  dets = jax.tree.map(lambda *x: jnp.concatenate(x), *[p[0] for p in parts])
  inst = jnp.concatenate([p[1] for p in parts])
  truth = jnp.concatenate([p[2] for p in parts])
  frames = jax.tree.map(lambda x: jnp.concatenate([x] * len(seeds)), scenes.frames)
  data = (frames, dets, inst, truth)
  return jax.tree.map(lambda x: jnp.swapaxes(x, 1, 2), data) if mode == 'scene' else data


def loss(theta, frames, dets, inst, truth, cfg: camera_tracking.TrackConfig, mode: str,
         clip_frames: int, merge_rule: str = tracker.MERGE, max_detections: int | None = None,
         temperature=1.0, straight_through: bool = False, state_weight: float = 0.0):
  """[] the clip loss of `labelled`'s data, clips of clip_frames frames; state_weight > 0
  (scene mode) adds the state terms on the true centres `truth`."""
  sw = soft_weights(theta, temperature, straight_through)
  t = inst.shape[2] if mode == 'camera' else inst.shape[1]
  reset = soft_tracking.clip_resets(t, clip_frames)
  use_truth = mode == 'scene' and state_weight > 0
  run = lambda f, d, i, tr: soft_tracking.track_clips(
      sw, f, d, i, reset, cfg, mode=mode, merge_rule=merge_rule,
      max_detections=max_detections, det_truth=tr if use_truth else None)[1]
  if mode == 'camera':
    run = jax.vmap(run)
  return soft_tracking.clip_loss(jax.vmap(run)(frames, dets, inst, truth),
                                 state_weight if use_truth else 0.0)


@functools.partial(jax.jit, static_argnames=('mode', 'clip_frames', 'merge_rule',
                                              'max_detections', 'steps', 'lr',
                                              'straight_through', 'state_weight'))
def _fit(theta, frames, dets, inst, truth, cfg, mode, clip_frames, merge_rule, max_detections,
         steps, lr, straight_through, state_weight):
  opt = optax.adam(lr)
  value_and_grad = jax.value_and_grad(loss)

  def step(carry, _):
    th, s = carry
    value, g = value_and_grad(th, frames, dets, inst, truth, cfg, mode, clip_frames,
                              merge_rule, max_detections, 1.0, straight_through, state_weight)
    upd, s = opt.update(g, s)
    return (optax.apply_updates(th, upd), s), value

  (theta, _), values = jax.lax.scan(step, (theta, opt.init(theta)), None, length=steps)
  return theta, values


def fit(data, cfg: camera_tracking.TrackConfig, mode: str, clip_frames: int, steps: int = 150,
        lr: float = 0.05, merge_rule: str = tracker.MERGE, max_detections: int | None = None,
        straight_through: bool = False, state_weight: float = 0.0) -> dict:
  """Adam on the clip loss from INIT: the fitted WEIGHTS (the dustbin u as 'max_cost'), in
  scene mode also the GAINS, and the loss at the first and the last step.

  Camera mode has no smoothing gains (its state keeps no ego motion). In scene mode the gains
  act only on a track matched before: on pairs (clip_frames = 2) the velocity gain keeps INIT's
  value, and the location gain is fitted by the state terms alone (module docstring)."""
  t0 = time.perf_counter()
  theta, values = _fit(theta_of(INIT), *data, cfg, mode, clip_frames, merge_rule,
                       max_detections, steps, lr, straight_through, float(state_weight))
  sw, values = soft_weights(theta), np.asarray(values)
  names = WEIGHTS + (GAINS if mode == 'scene' else ())
  fitted = {k: float(getattr(sw, 'unmatched_cost' if k == 'max_cost' else k)) for k in names}
  return dict(fitted, loss_first=float(values[0]), loss_last=float(values[-1]),
              seconds=time.perf_counter() - t0)


def paired(rows: dict, base: str) -> dict:
  """Per row: each metric's mean over seeds and its paired difference to row `base`
  (mean, standard error over seeds)."""
  out = {}
  for name, per_seed in rows.items():
    r = {}
    for k in METRICS:
      v = np.asarray([s[k] for s in per_seed], np.float64)
      d = v - np.asarray([s[k] for s in rows[base]], np.float64)
      r[k] = float(v.mean())
      r[k + '_diff'] = float(d.mean())
      r[k + '_se'] = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0
    out[name] = r
  return out


def evaluate_rows(es: association.EvalSet, mode: str, base: dict, rows: dict, seeds,
                  noise: dict, merge_rule: str = tracker.MERGE, log=print) -> dict:
  """{row: [metrics per seed]} of the hard tracker at base + each row's overrides on `es`."""
  out = {}
  for name, over in rows.items():
    cfg = camera_tracking.TrackConfig.from_config(base, **over)
    out[name] = []
    for s in seeds:
      m = association.scores(es, cfg, gt_detections.Noise.create(**dict(noise, seed=s)), mode,
                             merge_rule)
      out[name].append({k: float(m[k]) for k in METRICS})
    log(f'  {es.name} {mode} {name}: AMOTA '
        f'{np.mean([r["amota"] for r in out[name]]):.3f} IDS '
        f'{np.mean([r["ids"] for r in out[name]]):.1f}')
  return out


# Which errors make the id switches: the study's noise with one kind of error removed at a time.
NOISE_SOURCES = {
    'none': {}, 'misses': dict(drop=0.0), 'centre': dict(center_px=0.0),
    'depth': dict(depth_m=0.0), 'centre and depth': dict(center_px=0.0, depth_m=0.0),
    'all': dict(center_px=0.0, depth_m=0.0, velocity_mps=0.0, drop=0.0, fp=0.0)}


def noise_sources(es: association.EvalSet, mode: str, base: dict, noise: dict, seed: int,
                  merge_rule: str = tracker.MERGE) -> dict:
  """{removed: {'amota', 'ids'}}: pixel-only on `es` under `noise` with each NOISE_SOURCES
  entry's errors set to 0 (one noise seed)."""
  cfg = camera_tracking.TrackConfig.from_config(base, alpha=1.0, beta=0.0, delta=0.0)
  out = {}
  for name, removed in NOISE_SOURCES.items():
    nz = gt_detections.Noise.create(**dict(noise, **removed, seed=seed))
    m = association.scores(es, cfg, nz, mode, merge_rule)
    out[name] = {'amota': float(m['amota']), 'ids': float(m['ids'])}
  return out


def study(train: association.EvalSet, heldout, modes, scfg, log=print) -> dict:
  """Fits (pair, clip) per mode on `train`, scores every row on each of `heldout`."""
  c = scfg.clip_association
  noise = dict(scfg.noise)
  report = {'noise': noise, 'train_seeds': list(c.train_seeds), 'seeds': list(c.seeds),
            'clip_frames': c.clip_frames, 'straight_through': c.straight_through,
            'state_weight': c.state_weight, 'fits': {}, 'tables': {}}
  t_start = time.perf_counter()
  for mode in modes:
    base = dict(c.track.to_dict(), num_slots=c.num_slots[mode])
    cfg = camera_tracking.TrackConfig.from_config(base)
    data = labelled(train, noise, c.train_seeds, mode, int(cfg.max_age) + 1)
    fits = {}
    for name, frames_per_clip in (('pair-trained', 2), ('clip-trained', c.clip_frames)):
      fits[name] = fit(data, cfg, mode, frames_per_clip, c.steps, c.lr, c.merge,
                       c.max_detections if mode == 'scene' else None, c.straight_through,
                       c.state_weight)
      log(f'{mode} {name}: {json.dumps(fits[name])}')
    report['fits'][mode] = fits
    matched = association.matched_weights(noise)
    rows = {'pixel only': dict(alpha=1.0, beta=0.0, delta=0.0),
            'noise-matched': dict(alpha=1.0, **matched)}
    for name, f in fits.items():
      gains = {k: f[k] for k in GAINS if k in f}
      rows[name] = {k: f[k] for k in WEIGHTS} | gains
      rows[name + ', no dustbin gate'] = {k: f[k] for k in WEIGHTS[:3]} | gains
    if mode == 'scene':   # the clip fit's gains alone, on pixel-only's weights
      rows['pixel only, clip-trained gains'] = dict(
          rows['pixel only'], **{k: fits['clip-trained'][k] for k in GAINS})
      age = f', max_age {c.longer_max_age}'   # the hard tracker's max_age, not fitted
      for name in ('pixel only', 'clip-trained, no dustbin gate'):
        rows[name + age] = dict(rows[name], max_age=c.longer_max_age)
    for es in heldout:
      per_seed = evaluate_rows(es, mode, base, rows, c.seeds, noise, c.merge, log)
      report['tables'][f'{es.name}, {mode} mode'] = {'rows': rows,
                                                     'scores': paired(per_seed, 'pixel only')}
      report.setdefault('noise_sources', {})[f'{es.name}, {mode} mode'] = noise_sources(
          es, mode, base, noise, c.seeds[0], c.merge)
  report['seconds'] = time.perf_counter() - t_start
  return report


def markdown(report: dict) -> str:
  """The report's tables: mean over seeds, and the paired difference to pixel only."""
  lines = []
  for title, table in report['tables'].items():
    lines += ['', f'{title} (mean over noise seeds {report["seeds"]}; IDS and AMOTA '
              'differences to pixel only, paired, ± standard error)', '',
              '| tracker | alpha | beta | delta | max_cost | smooth loc, vel | AMOTA | vs pixel | '
              'MOTA | IDS | vs pixel | FRAG | FP | recall |', '|' + '---|' * 14]
    for name, s in table['scores'].items():
      w = table['rows'][name]
      num = lambda k, w=w: f'{w[k]:.3g}' if k in w else 'inf' if k == 'max_cost' else '-'
      gains = (f'{w["smooth_location"]:.2f}, {w["smooth_velocity"]:.2f}'
               if 'smooth_location' in w else '0, 0')
      lines.append(
          f'| {name} | {num("alpha")} | {num("beta")} | {num("delta")} | {num("max_cost")} | '
          f'{gains} | '
          f'{s["amota"]:.3f} | {s["amota_diff"]:+.3f} ± {s["amota_se"]:.3f} | {s["mota"]:.3f} | '
          f'{s["ids"]:.1f} | {s["ids_diff"]:+.1f} ± {s["ids_se"]:.1f} | {s["frag"]:.1f} | '
          f'{s["fp"]:.0f} | {s["recall"]:.3f} |')
  for title, table in report.get('noise_sources', {}).items():
    lines += ['', f'{title}: pixel only with one kind of error removed (noise seed '
              f'{report["seeds"][0]})', '', '| removed | ' + ' | '.join(table) + ' |',
              '|---|' + '---:|' * len(table)]
    for k in ('ids', 'amota'):
      lines.append(f'| {k.upper()} | ' + ' | '.join(
          f'{r[k]:.0f}' if k == 'ids' else f'{r[k]:.3f}' for r in table.values()) + ' |')
  return '\n'.join(lines)


def run(args) -> int:
  """`cftrack study clip-association` (flags in cftrack_jax/cli/study.py, settings: its --config
  with the overrides): writes args.out (JSON) and the same name .md, prints the tables."""
  scfg = study_configs.load(args)
  log = lambda s: print(s, file=sys.stderr, flush=True)
  synth = nuscenes_reader.load_nuscenes(args.version, args.synth)
  train = association.prepare('synthetic mini_train', synth, 'mini_train', CAMERAS6)
  heldout = [association.prepare('synthetic mini_val', synth, 'mini_val', CAMERAS6)]
  if args.real:
    heldout.append(association.prepare(
        'real scene-0916', nuscenes_reader.load_nuscenes(args.version, args.real), 'mini_val',
        CAMERAS6))
  report = study(train, heldout, tuple(scfg.clip_association.modes), scfg, log)
  association.write_report(args.out, report, markdown(report))
  log(f'study took {report["seconds"]:.0f} s')
  return 0
