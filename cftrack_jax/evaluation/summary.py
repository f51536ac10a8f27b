"""Readable tables of the metrics.json that `evaluation.evaluate` writes.

Laid out as the CFTrack paper's tables (Nabati et al., IV 2021): one overall tracking row
(AMOTA AMOTP MOTA MOTP MOTAR Recall IDS FRAG) and one per-class AMOTA row in the devkit's class
order (bicycle bus car motorcycle pedestrian trailer truck); then the detection row (mAP, NDS
and the five true-positive errors, as CenterFusion reports them) and the per-class AP. A class
without ground truth in the split has no score (null in metrics.json) and shows as "-".
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

# (metrics.json key, column title); arrows say which way is better.
TRACKING_COLUMNS = (
    ('amota', 'AMOTA↑'), ('amotp', 'AMOTP↓'), ('mota', 'MOTA↑'), ('motp', 'MOTP↓'),
    ('motar', 'MOTAR↑'), ('recall', 'Recall↑'), ('ids', 'IDS↓'), ('frag', 'FRAG↓'))
DETECTION_COLUMNS = (
    ('map', 'mAP↑'), ('nds', 'NDS↑'), ('mate', 'mATE↓'), ('mase', 'mASE↓'), ('maoe', 'mAOE↓'),
    ('mave', 'mAVE↓'), ('maae', 'mAAE↓'))
COUNTS = frozenset({'ids', 'frag'})


def cell(value: Any, key: str = '') -> str:
  if value is None or value != value:  # null in the JSON, or NaN
    return '-'
  return f'{int(value)}' if key in COUNTS else f'{value:.3f}'


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
  """A GitHub markdown table with right-aligned columns."""
  lines = ['| ' + ' | '.join(header) + ' |', '|' + '---:|' * len(header)]
  lines += ['| ' + ' | '.join(row) + ' |' for row in rows]
  return '\n'.join(lines)


def tracking_tables(tracking: Mapping[str, Any]) -> str:
  """The overall row and the per-class AMOTA row of metrics.json's "tracking" section."""
  overall = markdown_table([t for _, t in TRACKING_COLUMNS],
                           [[cell(tracking[k], k) for k, _ in TRACKING_COLUMNS]])
  per_class = tracking['per_class_amota']
  classes = sorted(per_class)
  per_class_table = markdown_table(classes, [[cell(per_class[c]) for c in classes]])
  return f'{overall}\n\nPer-class AMOTA:\n\n{per_class_table}'


def detection_tables(detection: Mapping[str, Any]) -> str:
  """The overall row and the per-class AP row of metrics.json's "detection" section."""
  overall = markdown_table([t for _, t in DETECTION_COLUMNS],
                           [[cell(detection[k]) for k, _ in DETECTION_COLUMNS]])
  per_class = detection['per_class_ap']  # the devkit's order: car, truck, bus, ...
  per_class_table = markdown_table(list(per_class), [[cell(v) for v in per_class.values()]])
  return f'{overall}\n\nPer-class AP:\n\n{per_class_table}'


def summary(metrics: Mapping[str, Any], title: str = 'nuScenes evaluation') -> str:
  """The whole summary.md: a section per task present in `metrics` (metrics.json's layout)."""
  parts = [f'# {title}']
  if 'tracking' in metrics:
    parts.append('## Tracking (devkit TrackingEval, tracking_nips_2019)\n\n'
                 + tracking_tables(metrics['tracking']))
  if 'detection' in metrics:
    parts.append('## Detection (devkit DetectionEval, detection_cvpr_2019)\n\n'
                 + detection_tables(metrics['detection']))
  return '\n\n'.join(parts) + '\n'
