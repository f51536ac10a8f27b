"""How many track slots, and how long a coast, scene mode needs: num_slots x max_age.

`cftrack study capacity --root R [--root R2 ...] [--out runs/study/capacity.json]
[--config.slots=128,256,512] [--config.ages=2,4,6,10,20,50] [--config.noise.center_px=8 ...]
[--config.seeds=0]` (settings: studies/configs/capacity.py) tracks the ground truth of each
six-camera dataroot's split in scene mode (cftrack_jax/configs/paper_nuscenes.py's tracker, each row
setting num_slots and max_age), noise-free and perturbed by the association study's noise
(studies/configs/association.py), and scores every run with the devkit's TrackingEval on the
ground truth the cameras were given (studies/association.py's EvalSet). Each row also
sums what the tracker could not hold (camera_tracking.Lost: new tracks without a slot, coasting
tracks evicted).

The capacity a dataset needs comes from the data, not from the runs: `demand` counts, per
scene, the annotated objects fed to the tracker (one per instance and sample, all cameras
together), the most in one sample, and the most distinct ones within any max_age + 1
consecutive samples, which is how many tracks a perfect tracker keeps alive at once (a track
coasts max_age samples after its object was last seen). A pool of M slots holds every object
of a dataset when M covers that window count, plus the false tracks the noise opens.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
import json
import pathlib

import numpy as np

from cftrack_jax.configs import paper_nuscenes
from cftrack_jax.data import nuscenes_reader
from cftrack_jax.detections import gt as gt_detections
from cftrack_jax.evaluation import evaluate
from cftrack_jax.tracking import camera as camera_tracking
from cftrack_jax.tracking import defaults as tracker_defaults
from cftrack_jax.tracking import tracker
from studies import association
from studies import configs as study_configs

SPLIT = 'mini_val'


def demand(es: association.EvalSet, ages: Sequence[int]) -> dict:
  """What the fed ground truth of `es` asks of the track pool (module docstring).

  Returns {'scenes': {name: {'instances', 'per_sample', 'window': {max_age: count}}},
  'instances', 'per_sample', 'window': {max_age: count}} (the last three: the most over the
  scenes).
  """
  scenes = {}
  for group in es.groups:
    t = group[0].num_frames
    seen = [set() for _ in range(t)]   # instances fed at each sample, any camera
    for seq in group:
      boxes = gt_detections.evaluated(seq.boxes)
      for f in range(t):
        seen[f].update(int(i) for i in np.asarray(boxes.track_id[f])[np.asarray(boxes.mask[f])])
    window = {a: max(len(set().union(*seen[max(0, f - a):f + 1])) for f in range(t))
              for a in ages}
    scenes[group[0].scene_name] = dict(instances=len(set().union(*seen)),
                                       per_sample=max(len(s) for s in seen), window=window)
  most = lambda key: max(s[key] for s in scenes.values())
  return dict(scenes=scenes, instances=most('instances'), per_sample=most('per_sample'),
              window={a: max(s['window'][a] for s in scenes.values()) for a in ages})


def run_row(es: association.EvalSet, base: Mapping, noise: gt_detections.Noise,
            num_slots: int, max_age: int, merge_rule: str) -> dict:
  """One scene-mode run on `es`: the devkit's AMOTA, MOTA, IDS, recall and the summed Lost."""
  cfg = camera_tracking.TrackConfig.from_config(base, num_slots=num_slots, max_age=max_age)
  results, out = association.tracked(es, cfg, noise, 'scene', merge_rule)
  m, _ = evaluate.evaluate_tracking(results, es.nusc, es.eval_set, gt=es.gt)
  m = m.serialize()
  row = {k: float(m[k]) for k in ('amota', 'mota', 'ids', 'recall')}
  row.update({f'lost_{k}': int(np.sum(getattr(out.lost, k))) for k in ('births', 'evicted')})
  return row


def study(roots: Sequence[str], version: str, slots: Sequence[int], ages: Sequence[int],
          noise: Mapping[str, float], seeds: Sequence[int], out: str | None = None) -> dict:
  """The table of every dataroot x noise x num_slots x max_age (means over `seeds` with noise),
  and each dataroot's `demand`. Written to `out` (JSON) after every row, so that a killed study
  keeps its finished rows, which a rerun with the same `out` does not run again."""
  base = tracker_defaults.track_config()
  merge_rule = tracker.merge_of(base)
  path = pathlib.Path(out) if out else None
  report = json.loads(path.read_text()) if path and path.exists() else {}
  report.setdefault('rows', [])
  report.update(track={k: v for k, v in base.to_dict().items()}, slots=list(slots),
                ages=list(ages), noise=dict(noise), seeds=list(seeds), demand={})
  done = {(r['data'], r['noise'], r['num_slots'], r['max_age']) for r in report['rows']}

  def save():
    if path:
      path.parent.mkdir(parents=True, exist_ok=True)
      path.write_text(json.dumps(report, indent=1) + '\n')

  for root in roots:
    nusc = nuscenes_reader.load_nuscenes(version, root)
    cameras = tuple(paper_nuscenes.CAMERAS)
    es = association.prepare(str(root), nusc, SPLIT, cameras)
    report['demand'][str(root)] = demand(es, ages)
    save()
    for label, draws in (('none', [gt_detections.Noise.create()]),
                         ('study', [gt_detections.Noise.create(**dict(noise, seed=s))
                                    for s in seeds])):
      for m in slots:
        for age in ages:
          if (str(root), label, m, age) in done:
            continue
          rows = [run_row(es, base, nz, m, age, merge_rule) for nz in draws]
          row = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
          row.update(data=str(root), noise=label, num_slots=m, max_age=age)
          report['rows'].append(row)
          print('[capacity]', json.dumps(row), flush=True)
          save()
  return report


def markdown(report: Mapping) -> str:
  """The report's tables: per dataset and noise, AMOTA / IDS / lost tracks by num_slots x
  max_age; and each dataset's demand."""
  lines = []
  for root, d in report['demand'].items():
    lines.append(f"{root}: {len(d['scenes'])} scene(s); at most {d['instances']} annotated "
                 f"instances fed in a scene, {d['per_sample']} in one sample; distinct within "
                 'max_age + 1 samples: ' + ', '.join(f'{a}: {n}' for a, n in d['window'].items()))
  for root in report['demand']:
    for label in ('none', 'study'):
      rows = [r for r in report['rows'] if r['data'] == root and r['noise'] == label]
      if not rows:
        continue
      lines += ['', f'{root}, noise {label}: AMOTA / IDS / (births lost + evicted)', '',
                '| num_slots | ' + ' | '.join(f'max_age {a}' for a in report['ages']) + ' |',
                '|---|' + '---|' * len(report['ages'])]
      for m in report['slots']:
        cells = []
        for a in report['ages']:
          r = next((r for r in rows if r['num_slots'] == m and r['max_age'] == a), None)
          cells.append('' if r is None else f"{r['amota']:.3f} / {r['ids']:.0f} / "
                       f"{r['lost_births'] + r['lost_evicted']:.0f}")
        lines.append(f'| {m} | ' + ' | '.join(cells) + ' |')
  return '\n'.join(lines) + '\n'


def run(args: argparse.Namespace) -> int:
  c = study_configs.load(args)
  report = study(args.root, args.version, list(c.slots), list(c.ages), c.noise.to_dict(),
                 list(c.seeds), args.out)
  text = markdown(report)
  pathlib.Path(args.out).with_suffix('.md').write_text(text)
  print(text)
  return 0
