"""Association on perturbed ground truth: which cost terms buy AMOTA / fewer id switches.

The ground truth goes through the path of `cftrack track --detections gt`
(cftrack_jax/tracking/split.py): `load_split` reads each (scene, camera) sequence of the split
from the dataroot, `annotated_boxes` reads its boxes afresh without CenterFusion's occlusion
filter (a choice of training targets) and with room for every box, and `scene_batch` feeds the
boxes the devkit evaluates (gt_detections.split_extras; gt_detections.evaluated: none without a
lidar or radar point), with each object's last sighting looked up max_age + 1 frames back (a
track that coasted max_age frames is met where it was last seen). Then gt_detections (noise) ->
tracker.track_scenes (one jitted scan per sequence, vmapped) -> the command's results dict
(split.results_dicts) -> the devkit (`evaluate.evaluate_tracking`, on the results in memory).

Evaluation is restricted to what the cameras were given: the devkit's ground truth is cut to
the (sample, instance) pairs fed to the tracker before the devkit builds (and interpolates) its
tracks (`evaluate.tracking_ground_truth(restrict=...)`, built once per split by `prepare`),
because the fixtures hold fewer cameras than the 360 degree annotations cover (the real fixture
has CAM_FRONT only).

`cftrack study gt-ablation --root R [--root R2]` runs the five association variants of
cftrack_jax/evaluation/ablation.py on perturbed ground truth of each dataroot, at the study config's
gt_ablation weights (studies/configs/association.py).

`cftrack study association` (issue 4, docs/association_study.md) chooses the default weights
instead: a search over beta, delta, max_age and propagate on synthetic mini_train only (AMOTA,
ties by IDS), then the variant table and a centre-noise sweep on held-out synthetic mini_val and
the real fixture, every setting from studies/configs/association.py (or --config FILE), which
`--config.key=value` overrides (e.g. `--config.grid.mode=full`, `--config.seeds=0,1,2`):

  cftrack study association --synth runs/synth --real ../shared/fixtures/nuscenes_real \\
      --out runs/study/study.json
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import contextlib
import dataclasses
import io
import json
import os
import shlex
import sys
import time

import jax
import ml_collections
import numpy as np

from cftrack_jax.configs import synthetic_small
from cftrack_jax.core import config_util
from cftrack_jax.data import nuscenes_reader
from cftrack_jax.detections import gt as gt_detections
from cftrack_jax.evaluation import ablation
from cftrack_jax.evaluation import evaluate
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import split as split_lib
from cftrack_jax.tracking import tracker
from studies import configs as study_configs
from studies import learn_association

REPORTED = ('amota', 'mota', 'ids', 'recall')   # the study's columns, means over seeds
GRID_MODES = ('coordinate', 'full')   # grid.mode: beta, then delta; or the full product


@dataclasses.dataclass
class EvalSet:
  """One split of one dataset, loaded once.

  cfg: the experiment config the sequences were read with (split.load_split's inputs);
  sequences: pipeline.SequenceData with the `annotated_boxes`; groups: them per scene
  (split.group_scenes); restrict: the (sample, instance) pairs fed to the tracker; gt: the
  devkit's ground-truth tracks restricted to them, built once so that each tracker run costs
  only its own predictions' conversion and accumulation.
  """
  name: str
  nusc: object
  eval_set: str
  cfg: object
  sequences: list
  groups: list
  restrict: set
  gt: evaluate.TrackingGroundTruth
  scenes: dict = dataclasses.field(default_factory=dict)   # (lookback, mode) -> gt_scenes

  @property
  def cameras(self) -> tuple:
    return tuple(self.cfg.data.cameras)


def data_config(nusc, cameras: Sequence[str]):
  """`cftrack track`'s default config (cftrack_jax/configs/synthetic_small.py) on nusc's dataroot,
  cameras."""
  cfg = synthetic_small.get_config()
  cfg.dataroot, cfg.version = str(nusc.dataroot), str(nusc.version)
  cfg.data.cameras = tuple(cameras)
  return cfg


def fed_pairs(sequences, instance_of) -> set[tuple[str, str]]:
  """(sample_token, instance_token) of every box given to the tracker (the `evaluated` boxes
  of pipeline.SequenceData); instance_of(scene_name): {track_id: instance_token}."""
  pairs = set()
  for seq in sequences:
    inv = instance_of(seq.scene_name)
    boxes = gt_detections.evaluated(seq.boxes)
    for f, token in enumerate(seq.sample_tokens):
      pairs.update((token, inv[int(t)]) for t in boxes.track_id[f][boxes.mask[f]])
  return pairs


def prepare(name: str, nusc, eval_set: str, cameras: Sequence[str] | None = None,
            cfg=None) -> EvalSet:
  """Loads the sequences of `eval_set` present in nusc as `cftrack track --detections gt` does
  (split.load_split from the dataroot, then split.annotated_boxes) and the restricted
  devkit ground truth. cameras: default every camera channel of nusc; cfg: default
  `data_config(nusc, cameras)`."""
  from nuscenes.utils.splits import create_splits_scenes  # pylint: disable=g-import-not-at-top
  if cameras is None:
    cameras = sorted({sd['channel'] for sd in nusc.sample_data if sd['channel'].startswith('CAM')})
  split = set(create_splits_scenes()[eval_set])
  if not split & {s['name'] for s in nusc.scene}:
    raise ValueError(f'{nusc.dataroot}: scene.name: no scene of split {eval_set!r} in the dataset')
  cfg = data_config(nusc, cameras) if cfg is None else cfg
  with contextlib.redirect_stdout(io.StringIO()):
    seqs = split_lib.load_split(cfg, eval_set, source=cfg.dataroot)
  seqs = split_lib.annotated_boxes(cfg, seqs, nusc)
  reader = nuscenes_reader.Reader(nusc)
  restrict = fed_pairs(seqs, lambda s: {v: k for k, v in reader.track_ids(s).items()})
  gt = evaluate.tracking_ground_truth(nusc, eval_set, restrict)
  groups = split_lib.group_scenes(seqs, tuple(cfg.data.cameras))
  return EvalSet(name, nusc, eval_set, cfg, seqs, groups, restrict, gt)


def gt_scenes(es: EvalSet, lookback: int, mode: str = 'camera') -> camera_tracking.Scene:
  """All of `es` as one scene batch of ground-truth inputs [S,C,T,...] (split.scene_batch with
  gt_detections.split_extras: each object's last sighting looked up `lookback` frames back;
  scene mode: by any camera)."""
  key = (lookback, mode)
  if key not in es.scenes:
    es.scenes[key] = split_lib.scene_batch(
        es.groups, len(es.groups),
        extras=gt_detections.split_extras(lookback, scene_mode=mode == 'scene'))
  return es.scenes[key]


def tracked(es: EvalSet, cfg_track: camera_tracking.TrackConfig, noise: gt_detections.Noise,
            mode: str = 'camera', merge_rule: str = tracker.MERGE) -> tuple[dict, object]:
  """(the nuScenes tracking results dict, the tracker's outputs) of `es` tracked on perturbed
  ground truth.

  split.track_split's steps with all scenes in one batch: scene_batch (the gt inputs, look-back
  max_age + 1), the jitted scan (tracker.track_scenes_jit in `mode`; compiled once per static
  config, not once per call), then the command's export (split.results_dicts), in memory.
  outputs: tracker.track_scenes' (FrameOutput [S,C,T,M] or WorldOutput [S,T,M]), on the host.
  """
  scenes = gt_scenes(es, int(cfg_track.max_age) + 1, mode)
  _, (out, dets) = tracker.track_scenes_jit(gt_detections.detect, noise, scenes, cfg_track,
                                            mode, merge_rule, return_detections=True)
  out, dets = jax.device_get((out, dets))
  results = split_lib.results_dicts([(es.groups, out, dets)], es.sequences,
                                    kinds=('tracking',))['tracking']
  return results, out


def track_results(es: EvalSet, cfg_track: camera_tracking.TrackConfig,
                  noise: gt_detections.Noise, mode: str = 'camera',
                  merge_rule: str = tracker.MERGE) -> dict:
  """The nuScenes tracking results dict of `es` tracked on perturbed ground truth (`tracked`)."""
  return tracked(es, cfg_track, noise, mode, merge_rule)[0]


def scores(es: EvalSet, cfg_track: camera_tracking.TrackConfig, noise: gt_detections.Noise,
           mode: str = 'camera', merge_rule: str = tracker.MERGE) -> dict:
  """The devkit's tracking metrics (serialised TrackingMetrics) of one run on `es`."""
  results = track_results(es, cfg_track, noise, mode, merge_rule)
  metrics, _ = evaluate.evaluate_tracking(results, es.nusc, es.eval_set, gt=es.gt)
  return metrics.serialize()


def gt_ablation(nusc, eval_set: str, noise: Mapping[str, float], base: Mapping,
                variants: Sequence[str] = ablation.VARIANTS) -> dict:
  """AMOTA / IDS / MOTA per association variant (ablation.variant_overrides on the cfg.track
  `base`) on ground truth of one dataset perturbed by `noise` (gt_detections.Noise keys)."""
  es = prepare(eval_set, nusc, eval_set)
  nz = gt_detections.Noise.create(**noise)
  report = {}
  for name in variants:
    m = scores(es, ablation.variant_track_config(name, base), nz)
    report[name] = {k: m[k] for k in ('amota', 'amotp', 'mota', 'ids', 'frag', 'recall')}
  return report


# ------------------------------------------------------------------------------------ study
# The study of issue 4: the default weights are chosen on synthetic mini_train only, then
# reported on held-out synthetic mini_val and on the real fixture (docs/association_study.md).


@dataclasses.dataclass
class RunCache:
  """The study's evaluated rows: key -> `score_over_seeds`'s result, so that no row runs twice.

  The study's tables share rows (e.g. the chosen config appears in the search, the variant
  table and the noise sweep), and each devkit evaluation costs seconds. With a path (JSON) every
  new row is written there, and a study given the same path evaluates only new rows (delete it
  after changing the tracker).
  """
  path: str = ''
  rows: dict = dataclasses.field(default_factory=dict)

  @classmethod
  def load(cls, path: str) -> RunCache:
    """The rows kept at `path` (none if it does not exist yet)."""
    rows = {}
    if path and os.path.exists(path):
      with open(path) as f:
        rows = json.load(f)
    return cls(path, rows)

  def get(self, key: str) -> dict | None:
    row = self.rows.get(key)
    return None if row is None else dict(row)

  def put(self, key: str, row: dict) -> None:
    self.rows[key] = dict(row)
    if self.path:
      os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
      with open(self.path, 'w') as f:
        json.dump(self.rows, f)


def score_over_seeds(es: EvalSet, base: Mapping, seeds: Sequence[int],
                     noise: Mapping[str, float], cache: RunCache | None = None,
                     **overrides) -> dict:
  """Mean over noise seeds of AMOTA / IDS / MOTA / recall of one tracker config on `es`.

  base: the cfg.track the study holds fixed; overrides: this row's settings on top of it;
  noise: gt_detections.Noise keys (the seed is each of `seeds`). Rows already in `cache` are
  not run again.
  """
  kw = dict(overrides)
  if int(kw.get('max_age', base['max_age'])) == 0:
    kw['propagate'] = False   # nothing coasts: propagate changes nothing
  key = json.dumps((es.name, sorted(noise.items()), list(seeds), sorted(dict(base).items()),
                    sorted(kw.items())))
  cache = RunCache() if cache is None else cache
  if (row := cache.get(key)) is not None:
    return row
  cfg = camera_tracking.TrackConfig.from_config(base, **kw)
  rows = []
  for seed in seeds:
    m = scores(es, cfg, gt_detections.Noise.create(**dict(noise, seed=seed)))
    rows.append({k: float(m[k]) for k in REPORTED})
  mean = {k: float(np.mean([r[k] for r in rows])) for k in REPORTED}
  mean['amota_std'] = float(np.std([r['amota'] for r in rows]))
  mean['per_seed'] = [r['amota'] for r in rows]
  cache.put(key, mean)
  return dict(mean)


def _best(rows: Sequence[dict], keys: Sequence[str], tie: float) -> dict:
  """The row with the best mean AMOTA; ties (within `tie`) go to fewer IDS, then to the first
  in grid order (the smallest weights, the shorter max_age)."""
  top = max(r['amota'] for r in rows)
  tied = [r for r in rows if r['amota'] >= top - tie]
  best = min(tied, key=lambda r: r['ids'])
  return {k: best[k] for k in keys}


def grid_search(es: EvalSet, scfg: ml_collections.ConfigDict, cache: RunCache | None = None,
                log=print) -> dict:
  """The search on `es` (the training split) of the study config `scfg` (its grid, track,
  search_seeds, noise, amota_tie), at (grid.base_age, grid.base_propagate):

  grid.mode 'full': every (beta, delta) of betas x deltas; 'coordinate': beta over betas at
  delta = deltas[0], then delta over deltas at the best beta (len(betas) + len(deltas) - 1
  runs instead of their product). Then ages x propagates at the chosen weights.
  Returns the evaluated grid points, the coasting grid and the choice.
  """
  g = scfg.grid
  if g.mode not in ('full', 'coordinate'):
    raise ValueError(f"grid_search mode must be 'full' or 'coordinate', got {g.mode!r}")
  base, seeds, noise = scfg.track.to_dict(), tuple(scfg.search_seeds), scfg.noise.to_dict()
  run = lambda **kw: score_over_seeds(es, base, seeds, noise, cache, **kw)
  weights = []

  def point(beta, delta):
    r = run(beta=beta, delta=delta, max_age=g.base_age, propagate=g.base_propagate)
    weights.append(dict(beta=beta, delta=delta, **r))
    log(f'  beta={beta:g} delta={delta:g}: AMOTA {r["amota"]:.4f} IDS {r["ids"]:.1f}')

  if g.mode == 'full':
    for beta in g.betas:
      for delta in g.deltas:
        point(beta, delta)
  else:
    for beta in g.betas:
      point(beta, g.deltas[0])
    best_beta = _best(weights, ('beta',), scfg.amota_tie)['beta']
    for delta in g.deltas[1:]:
      point(best_beta, delta)
  chosen = _best(weights, ('beta', 'delta'), scfg.amota_tie)
  coasting = []
  for age in g.ages:
    for prop in g.propagates if age > 0 else (False,):
      r = run(max_age=age, propagate=prop, **chosen)
      coasting.append(dict(max_age=age, propagate=prop, **r))
      log(f'  max_age={age} propagate={prop}: AMOTA {r["amota"]:.4f} IDS {r["ids"]:.1f}')
  chosen.update(_best(coasting, ('max_age', 'propagate'), scfg.amota_tie))
  return dict(mode=g.mode, weights=weights, coasting=coasting,
              chosen=dict(alpha=float(base['alpha']), **chosen))


def matched_weights(noise: Mapping[str, float]) -> dict:
  """beta, delta that weigh each term by the inverse variance of its residual, alpha = 1.

  Per axis the pixel residual p_i + D_i - p_j holds three independent center_px errors (centre,
  displacement, the track's earlier centre), the depth residual two depth_m errors, the
  velocity residual two velocity_mps errors (docs/association_study.md):
  learn_association.inverse_variance_weights relative to the pixel term.
  """
  c = noise['center_px']
  variances = learn_association.residual_variances(learn_association.PairNoise(
      center_px=c, disp_px=c, depth_m=noise['depth_m'], vel_mps=noise['velocity_mps']))
  w = learn_association.inverse_variance_weights(variances, scale=variances[0])
  return dict(beta=w['beta'], delta=w['delta'])


def _variant_row(variant: str, **track) -> dict:
  """A study row: its cfg.track settings `track` made association `variant` (ablation.py)."""
  return dict(track, **ablation.variant_overrides(variant, track))


def variants_of(chosen: Mapping, noise: Mapping[str, float]) -> dict:
  """The reported rows: name -> tracker overrides, from the chosen defaults.

  The five association variants (ablation.variant_overrides) on the chosen weights and
  coasting; '+ depth' / '+ velocity' use the chosen weight of their term, or, where the search
  chose 0 for it, the noise-matched weight (`matched_weights`), so that the row still shows the
  term; then the full cost at the matched weights and the study's coasting rows.
  """
  b, d = chosen['beta'], chosen['delta']
  at = dict(beta=b, delta=d, max_age=chosen['max_age'], propagate=chosen['propagate'])
  m = matched_weights(noise)
  b1 = b if b > 0 else round(m['beta'], 1)
  d1 = d if d > 0 else round(m['delta'], 1)
  coast = max(at['max_age'], 1)   # frozen vs propagated differ only for tracks allowed to coast
  return {
      'pixel (CenterTrack)': _variant_row('pixel', **at),
      f'+ depth (beta {b1:g})': _variant_row('pixel_depth', **dict(at, beta=b1)),
      f'+ velocity (delta {d1:g})': _variant_row('pixel_velocity', **dict(at, delta=d1)),
      f'full, chosen (beta {b:g}, delta {d:g})': _variant_row('full', **at),
      f'full, matched (beta {m["beta"]:.0f}, delta {m["delta"]:.0f})': _variant_row(
          'full', **dict(at, **m)),
      'full, chosen, hungarian': _variant_row('hungarian', **at),
      f'full, chosen, max_age {coast}, frozen': _variant_row(
          'full', **dict(at, max_age=coast, propagate=False)),
      f'full, chosen, max_age {coast}, propagated': _variant_row(
          'full', **dict(at, max_age=coast, propagate=True)),
  }


def study(train: EvalSet, heldout: Sequence[EvalSet], scfg: ml_collections.ConfigDict,
          cache: RunCache | None = None, log=print) -> dict:
  """The search on `train` (noise seeds scfg.search_seeds), then the variant table and the
  centre-noise sweep on each of `heldout` (noise seeds scfg.seeds). Returns the JSON-able report.

  scfg: the study config (studies/configs/association.py). The sweep varies center_px over
  scfg.center_px at the other noise fixed: pixel only, the chosen full cost, and the full cost
  with the weights matched to that noise level (`matched_weights`).
  """
  t0 = time.time()
  cache = RunCache() if cache is None else cache
  base, seeds, noise = scfg.track.to_dict(), tuple(scfg.seeds), scfg.noise.to_dict()
  log(f'grid search on {train.name} ({len(train.sequences)} sequences)')
  search = grid_search(train, scfg, cache, log=log)
  chosen = search['chosen']
  log(f'chosen: {chosen}')
  at = dict(beta=chosen['beta'], delta=chosen['delta'], max_age=chosen['max_age'],
            propagate=chosen['propagate'])
  tables, sweeps = {}, {}
  for es in heldout:
    log(f'variants on {es.name}')
    tables[es.name] = {}
    for name, kw in variants_of(chosen, noise).items():
      tables[es.name][name] = r = score_over_seeds(es, base, seeds, noise, cache, **kw)
      log(f'  {name}: AMOTA {r["amota"]:.4f} IDS {r["ids"]:.1f}')
    sweeps[es.name] = {}
    for c in scfg.center_px:
      nz = dict(noise, center_px=c)
      run = lambda variant, nz=nz, **kw: score_over_seeds(es, base, seeds, nz, cache,
                                                          **_variant_row(variant, **kw))
      matched = matched_weights(nz)
      sweeps[es.name][str(c)] = row = {
          'pixel': run('pixel', **at), 'full': run('full', **at),
          'matched': dict(run('full', **dict(at, **matched)), **matched)}
      log(f'  center_px {c:g}: pixel {row["pixel"]["amota"]:.4f} full {row["full"]["amota"]:.4f}'
          f' matched {row["matched"]["amota"]:.4f}')
  return dict(noise=noise, seeds=list(seeds), search_seeds=list(scfg.search_seeds),
              train=train.name, grid=scfg.grid.to_dict(), search=search, chosen=chosen,
              tables=tables, center_px_sweep=sweeps, seconds=time.time() - t0)


def markdown(report: Mapping) -> str:
  """The report's tables as markdown."""
  out = []
  ch = report['chosen']
  out.append(f"Noise {report['noise']}; search seeds {report['search_seeds']}, report seeds "
             f"{report['seeds']}; chosen on {report['train']}: "
             f"alpha {ch['alpha']:g}, beta {ch['beta']:g}, delta {ch['delta']:g}, "
             f"max_age {ch['max_age']}, propagate {ch['propagate']}.\n")
  s = report['search']
  betas = sorted({r['beta'] for r in s['weights']})
  deltas = sorted({r['delta'] for r in s['weights']})
  cell = {(r['beta'], r['delta']): r for r in s['weights']}
  out.append(f"Search ({s['mode']}) on {report['train']}: AMOTA (IDS), mean over seeds; rows "
             "beta [m^-2], columns delta [(m/s)^-2]; - = not evaluated\n")
  out.append('| beta \\ delta | ' + ' | '.join(f'{d:g}' for d in deltas) + ' |')
  out.append('|---' * (len(deltas) + 1) + '|')
  for b in betas:
    out.append(f'| {b:g} | ' + ' | '.join(
        f"{cell[b, d]['amota']:.4f} ({cell[b, d]['ids']:.1f})" if (b, d) in cell else '-'
        for d in deltas) + ' |')
  out.append(f"\nCoasting on {report['train']} (chosen weights)\n")
  out.append('| max_age | propagate | AMOTA | IDS |\n|---|---|---|---|')
  for r in s['coasting']:
    out.append(f"| {r['max_age']} | {r['propagate']} | {r['amota']:.4f} | {r['ids']:.1f} |")
  for name, rows in report['tables'].items():
    out.append(f'\nVariants on {name}\n')
    out.append('| variant | AMOTA | AMOTA std | IDS | MOTA | recall |\n|---|---|---|---|---|---|')
    for v, r in rows.items():
      out.append(f"| {v} | {r['amota']:.4f} | {r['amota_std']:.4f} | {r['ids']:.1f} | "
                 f"{r['mota']:.4f} | {r['recall']:.4f} |")
  for name, rows in report['center_px_sweep'].items():
    out.append(f'\nCentre noise sweep on {name} (other noise fixed, chosen coasting): '
               'AMOTA (IDS)\n')
    out.append('| center_px | pixel | full, chosen | full, matched (beta, delta) | '
               'matched - pixel |\n|---|---|---|---|---|')
    for c, r in rows.items():
      p, f, m = r['pixel'], r['full'], r['matched']
      out.append(f"| {float(c):g} | {p['amota']:.4f} ({p['ids']:.1f}) | "
                 f"{f['amota']:.4f} ({f['ids']:.1f}) | {m['amota']:.4f} ({m['ids']:.1f}; "
                 f"{m['beta']:.0f}, {m['delta']:.0f}) | {m['amota'] - p['amota']:+.4f} |")
  return '\n'.join(out) + '\n'


# ------------------------------------------------------------------------------------ commands
def run(args) -> int:
  """`cftrack study association ...` / `cftrack study gt-ablation ...` (flags in
  cftrack_jax/cli/study.py, settings: args.config with args.overrides, `study_config_of`)."""
  return _run_gt_ablation(args) if args.study == 'gt-ablation' else _run_study(args)


def study_config_of(args) -> ml_collections.ConfigDict:
  """The study config of a run: args.config (default studies/configs/association.py) with its
  --config.key=value overrides (args.overrides). The searched weights and the centre-noise sweep
  are floats whatever an override wrote (`--config.grid.betas=0,4` parses as ints); grid.mode
  is one of GRID_MODES (a ConfigError before any data is read)."""
  scfg = study_configs.load(args)
  g = scfg.grid
  if g.mode not in GRID_MODES:
    raise config_util.ConfigError(f'config key grid.mode = {g.mode!r}: expected one of '
                                  f'{", ".join(GRID_MODES)}')
  g.betas, g.deltas = tuple(map(float, g.betas)), tuple(map(float, g.deltas))
  scfg.center_px = tuple(map(float, scfg.center_px))
  return scfg


def command_line(args, scfg: ml_collections.ConfigDict) -> str:
  """The `cftrack study association` command of this run (args, its study config `scfg`), every
  setting of the study spelled out as an override."""
  num = lambda x: f'{x:g}' if float(f'{x:g}') == x else repr(x)
  csv = lambda xs: ','.join(num(x) for x in xs)
  flags = {'synth': args.synth, 'real': args.real, 'version': args.version, 'out': args.out,
           'cache': args.cache, 'config': os.path.relpath(args.config)}
  settings = {**{f'noise.{k}': num(v) for k, v in scfg.noise.items()},
              'seeds': csv(scfg.seeds), 'search_seeds': csv(scfg.search_seeds),
              'grid.mode': scfg.grid.mode, 'grid.betas': csv(scfg.grid.betas),
              'grid.deltas': csv(scfg.grid.deltas), 'grid.ages': csv(scfg.grid.ages),
              'center_px': csv(scfg.center_px)}
  return 'cftrack study association ' + ' '.join(
      [f'--{k} {shlex.quote(str(v))}' for k, v in flags.items()]
      + [shlex.quote(f'--config.{k}={v}') for k, v in settings.items()])


def _run_study(args) -> int:
  """Writes args.out (JSON) and args.out with .md, prints the tables."""
  scfg = study_config_of(args)
  log = lambda s: print(s, file=sys.stderr, flush=True)
  cache = RunCache.load(args.cache)
  synth = nuscenes_reader.load_nuscenes(args.version, args.synth)
  train = prepare('synthetic mini_train', synth, 'mini_train')
  heldout = [prepare('synthetic mini_val', synth, 'mini_val')]
  if args.real:
    heldout.append(prepare('real scene-0916 (CAM_FRONT)',
                           nuscenes_reader.load_nuscenes(args.version, args.real), 'mini_val'))
  report = study(train, heldout, scfg, cache, log=log)
  report['command'] = command_line(args, scfg)
  write_report(args.out, report, markdown(report))
  log(f'study took {report["seconds"]:.0f} s')
  return 0


def write_report(path: str, report: dict, text: str) -> None:
  """Prints the tables `text`; with a path, writes the report there (JSON) and the tables
  beside it (the same name, .md)."""
  print(text)
  if path:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, 'w') as f:
      json.dump(report, f, indent=1)
    with open(os.path.splitext(path)[0] + '.md', 'w') as f:
      f.write(text + '\n')


def _run_gt_ablation(args) -> int:
  """The variants on perturbed ground truth of each --root: JSON printed (and to --json)."""
  scfg = study_config_of(args)
  a = scfg.gt_ablation
  noise = a.noise.to_dict()
  base = dict(scfg.track.to_dict(), **a.track.to_dict())
  reports = {root: gt_ablation(nuscenes_reader.load_nuscenes(args.version, root), a.split,
                               noise, base)
             for root in args.root}
  text = json.dumps(reports, indent=1)
  print(text)
  if args.json:
    with open(args.json, 'w') as f:
      f.write(text)
  return 0
