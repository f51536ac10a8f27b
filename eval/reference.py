"""NumPy reference procedures of the original code, written from the digest
(../shared/reference/centerfusion_centertrack.md): the oracles of the tests and the baselines that
the benchmarks race. Nothing here imports the library.
"""

from __future__ import annotations

import numpy as np


def centertrack_greedy(ct, tracking, det_bbox, det_cls, tr_ct, tr_bbox, tr_cls):
  """CenterTrack's Tracker.step distance, gates and greedy_assignment (digest §7.2), float64.

  Squared distance between (ct + tracking) and the track ct, gated by both box areas and the
  class; rows in order take their argmin while it is < 1e16, and the column is set to 1e18.
  Returns the list of (detection, track) matches.
  """
  n, m = len(ct), len(tr_ct)
  if n == 0 or m == 0:
    return []
  dets = (ct + tracking).astype(np.float64)
  item_size = ((det_bbox[:, 2] - det_bbox[:, 0]) * (det_bbox[:, 3] - det_bbox[:, 1]))
  track_size = ((tr_bbox[:, 2] - tr_bbox[:, 0]) * (tr_bbox[:, 3] - tr_bbox[:, 1]))
  dist = (((tr_ct.reshape(1, -1, 2) - dets.reshape(-1, 1, 2)) ** 2).sum(axis=2))
  invalid = ((dist > track_size.reshape(1, m)) + (dist > item_size.reshape(n, 1))
             + (det_cls.reshape(n, 1) != tr_cls.reshape(1, m))) > 0
  dist = dist + invalid * 1e18
  matched = []
  for i in range(dist.shape[0]):
    j = dist[i].argmin()
    if dist[i][j] < 1e16:
      dist[:, j] = 1e18
      matched.append((i, j))
  return matched
