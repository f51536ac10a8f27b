"""What a run reports: a progress bar, metrics.jsonl, TensorBoard events, a loss-curve PNG.

Every file lives in the workdir W and only process 0 writes:
  W/metrics.jsonl   one JSON object per line: {"kind": "train"|"val", "step": N, <scalars>}
                    (appended, so a resumed run continues the same file; readers keep the last
                    line of each (kind, step))
  W/tb/             TensorBoard event files (tensorboardX): train/<name> and val/<name>
  W/loss_curve.png  training loss and validation loss against step (matplotlib, Agg)
"""

from __future__ import annotations

from collections.abc import Mapping
import json
import math
import os
import pathlib
import sys

import jax
import numpy as np
import tqdm


def read_jsonl(path: str | os.PathLike) -> dict[str, dict[int, dict]]:
  """{kind: {step: record}} from a metrics.jsonl (the last record of a repeated step wins)."""
  out: dict[str, dict[int, dict]] = {}
  path = pathlib.Path(path)
  if not path.exists():
    return out
  for line in path.read_text().splitlines():
    if line.strip():
      rec = json.loads(line)
      out.setdefault(rec['kind'], {})[int(rec['step'])] = rec
  return out


def plot_loss_curve(jsonl: str | os.PathLike, png: str | os.PathLike,
                    key: str = 'loss') -> pathlib.Path:
  """Plots `key` of the train and val records of `jsonl` against step into `png`."""
  import matplotlib  # pylint: disable=g-import-not-at-top
  matplotlib.use('Agg')
  from matplotlib import pyplot as plt  # pylint: disable=g-import-not-at-top
  records = read_jsonl(jsonl)
  fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
  for kind, style in (('train', '-'), ('val', 'o-')):
    rows = sorted((s, r[key]) for s, r in records.get(kind, {}).items()
                  if isinstance(r.get(key), (int, float)) and math.isfinite(r[key]))
    if rows:
      ax.plot(*zip(*rows), style, label=f'{kind} {key}', markersize=3)
  ax.set_xlabel('step')
  ax.set_ylabel(key)
  ax.set_yscale('log' if all(
      r.get(key, 1) > 0 for k in records.values() for r in k.values()) else 'linear')
  ax.grid(True, alpha=0.3)
  ax.legend()
  fig.tight_layout()
  png = pathlib.Path(png)
  fig.savefig(png)
  plt.close(fig)
  return png


def _scalars(metrics: Mapping[str, float]) -> dict[str, float | int]:
  out = {}
  for k, v in metrics.items():
    v = np.asarray(v)
    out[k] = int(v) if v.dtype.kind in 'biu' else float(v)
  return out


class Reporter:
  """Progress bar + JSONL + TensorBoard + PNG for one run (writes on process 0 only)."""

  def __init__(self, workdir: str | os.PathLike, total_steps: int, initial_step: int):
    self.workdir = pathlib.Path(workdir)
    self.enabled = jax.process_index() == 0
    self.jsonl = self.workdir / 'metrics.jsonl'
    self.png = self.workdir / 'loss_curve.png'
    self._tb = None
    self._dirty = False  # records written since the last plot
    self._bar = tqdm.tqdm(total=total_steps, initial=initial_step, disable=not self.enabled,
                          dynamic_ncols=True, file=sys.stderr, desc='train', unit='step')
    if self.enabled:
      from tensorboardX import SummaryWriter  # pylint: disable=g-import-not-at-top
      self.workdir.mkdir(parents=True, exist_ok=True)
      self._tb = SummaryWriter(str(self.workdir / 'tb'))

  def advance(self, n: int = 1) -> None:
    self._bar.update(n)

  def write(self, kind: str, step: int, metrics: Mapping[str, float]) -> None:
    """One JSONL line and TensorBoard scalars; train metrics also go on the bar."""
    if not self.enabled:
      return
    scalars = _scalars(metrics)
    with self.jsonl.open('a') as f:
      f.write(json.dumps({'kind': kind, 'step': int(step), **scalars}) + '\n')
    for k, v in scalars.items():
      self._tb.add_scalar(f'{kind}/{k}', v, int(step))
    self._tb.flush()
    self._dirty = True
    if kind == 'train':
      shown = {k: f'{v:.4g}' for k, v in scalars.items() if k not in ('lr', 'grad_norm')}
      self._bar.set_postfix(shown, refresh=False)

  def message(self, text: str) -> None:
    if self.enabled:
      self._bar.write(text, file=sys.stderr)

  def plot(self) -> None:
    """Redraws W/loss_curve.png if anything was written since the last time."""
    if self.enabled and self._dirty:
      try:
        plot_loss_curve(self.jsonl, self.png)
      except Exception as e:  # pylint: disable=broad-except
        # A picture is not worth a run: matplotlib has raised from deep inside its text layout
        # (a RecursionError in mathtext's font fallback, once, 2000 steps into a run).
        self.message(f'[train] warning: {self.png.name} not redrawn ({type(e).__name__}: '
                     f'{str(e)[:200]}); training goes on, metrics.jsonl has every record')
      self._dirty = False

  def close(self) -> None:
    self._bar.close()
    if self._tb is not None:
      self._tb.close()


def train_minutes(metrics_jsonl: pathlib.Path, batch_size: int) -> dict[int, float]:
  """{step: minutes of training up to it}: each logged interval's steps x batch / its
  examples_per_s (the steps' own time, without validation, checkpoints or a restart)."""
  out, total, last = {}, 0.0, 0
  for line in metrics_jsonl.read_text().splitlines():
    rec = json.loads(line)
    if rec.get('kind') == 'train' and rec.get('examples_per_s'):
      total += (rec['step'] - last) * batch_size / rec['examples_per_s'] / 60.0
      last = rec['step']
      out[last] = total
  return out
