"""Association against CenterTrack's Tracker.step gating + greedy_assignment
(docs/reference.md §7.2).

The NumPy reference (benchmarks/reference.py) is written from the reference text, not from
CenterTrack's code: squared distance between (ct + tracking) and the track ct, gated by both box
areas and the class, then rows in order take their argmin while it is < 1e16, and the column is
set to 1e18.
Inputs are quantised to multiples of 0.5 px so float32 and float64 give the same distances and
ties (which both np.argmin and jnp.argmin break towards the first index) are exercised.
"""

from __future__ import annotations

from hypothesis import given
from hypothesis import settings
from hypothesis import strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.reference import centertrack_greedy
from cftrack_jax.core import types
from cftrack_jax.tracking import association

K, M, B = 24, 32, 64     # detection slots, track slots, random cases per batch


def random_case(rng, n_det, n_trk, spread):
  """Quantised random detections/tracks in a small window (so gates bind and ties occur)."""
  q = lambda x: np.round(x * 2) / 2
  ct = q(rng.uniform(0, spread, (n_det, 2)))
  tracking = q(rng.normal(0, 3, (n_det, 2)))
  dwh = q(rng.uniform(1, 30, (n_det, 2)))
  det_bbox = np.concatenate([ct - dwh / 2, ct + dwh / 2], 1)
  tr_ct = q(rng.uniform(0, spread, (n_trk, 2)))
  twh = q(rng.uniform(1, 30, (n_trk, 2)))
  tr_bbox = np.concatenate([tr_ct - twh / 2, tr_ct + twh / 2], 1)
  ncls = rng.integers(1, 4)
  det_cls = rng.integers(0, ncls, n_det)
  tr_cls = rng.integers(0, ncls, n_trk)
  return ct, tracking, det_bbox, det_cls, tr_ct, tr_bbox, tr_cls


def pad_case(case, k=K, m=M, rng=None):
  """One random case as (Detections [k], TrackState-like [m]) NumPy pytrees."""
  ct, tracking, det_bbox, det_cls, tr_ct, tr_bbox, tr_cls = case
  n, t = len(ct), len(tr_ct)
  def pad(x, size, fill=0):
    out = np.full((size,) + x.shape[1:], fill, x.dtype)
    out[:len(x)] = x
    return out
  dets = types.Detections(
      score=pad(np.linspace(1, 0.5, n).astype(np.float32), k),
      cls=pad(det_cls.astype(np.int32), k, -1),
      center=pad(ct.astype(np.float32), k), bbox=pad(det_bbox.astype(np.float32), k),
      tracking=pad(tracking.astype(np.float32), k), depth=np.zeros(k, np.float32),
      dim=np.zeros((k, 3), np.float32), rot_y=np.zeros(k, np.float32),
      velocity=np.zeros((k, 3), np.float32), attribute=np.full(k, -1, np.int32),
      location=np.zeros((k, 3), np.float32), valid=pad(np.ones(n, bool), k, False))
  # Live tracks sit in random slots (the state has holes, as after deaths), in list order: exact
  # ties break towards the lower slot, as CenterTrack's towards the earlier track.
  slots = np.sort(rng.permutation(m)[:t]) if rng is not None else np.arange(t)
  def scat(x, fill=0):
    out = np.full((m,) + x.shape[1:], fill, x.dtype)
    out[slots] = x
    return out
  tracks = types.TrackState(
      id=scat(np.arange(t, dtype=np.int32), -1), cls=scat(tr_cls.astype(np.int32), -1),
      center=scat(tr_ct.astype(np.float32)), bbox=scat(tr_bbox.astype(np.float32)),
      depth=np.zeros(m, np.float32), velocity=np.zeros((m, 3), np.float32),
      score=np.zeros(m, np.float32), age=np.ones(m, np.int32), active=np.ones(m, np.int32),
      location=np.zeros((m, 3), np.float32), dim=np.zeros((m, 3), np.float32),
      rot_y=np.zeros(m, np.float32), attribute=np.full(m, -1, np.int32),
      next_id=np.int32(t), pre_image=np.zeros((1, 1, 3), np.uint8), time=np.float32(0))
  return dets, tracks, slots


def stack(items):
  return jax.tree.map(lambda *xs: np.stack(xs), *items)


@jax.jit
def _batched(dets, tracks):
  def one(d, t):
    c = association.pairwise_costs(d, t, 1.0, 0.0, 0.0, gate='area')
    return (association.greedy_match(c, 'rounds'), association.greedy_match(c, 'sequential'),
            association.greedy_associate(d, t, 1.0, 0.0, 0.0, gate='area'))
  return jax.vmap(one)(dets, tracks)


def _run_batch(seed):
  rng = np.random.default_rng(seed)
  cases, padded = [], []
  for _ in range(B):
    case = random_case(rng, rng.integers(0, K + 1), rng.integers(0, M + 1),
                       rng.choice([20.0, 60.0, 200.0]))
    d, t, slots = pad_case(case, rng=rng)
    cases.append((case, slots))
    padded.append((d, t))
  dets = stack([p[0] for p in padded])
  tracks = stack([p[1] for p in padded])
  rounds, seq, streamed = jax.device_get(_batched(dets, tracks))
  return cases, rounds, seq, streamed


@settings(max_examples=30, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1))
def test_greedy_equals_centertrack(seed):
  cases, rounds, seq, streamed = _run_batch(seed)
  for b, (case, slots) in enumerate(cases):
    want = centertrack_greedy(*case)
    got = [(i, int(np.where(slots == j)[0][0])) for i, j in enumerate(rounds[b]) if j >= 0]
    assert got == want, (b, got, want)
    np.testing.assert_array_equal(rounds[b], seq[b])
    np.testing.assert_array_equal(rounds[b], streamed[b])


def _costs_batch(seed, beta, delta, gate='area'):
  rng = np.random.default_rng(seed)
  ds, ts = [], []
  for _ in range(16):
    case = random_case(rng, K, M, 60.0)
    d, t, _ = pad_case(case, rng=rng)
    d = d.replace(depth=rng.uniform(5, 40, K).astype(np.float32),
                  velocity=rng.normal(0, 3, (K, 3)).astype(np.float32))
    t = t.replace(depth=rng.uniform(5, 40, M).astype(np.float32),
                  velocity=rng.normal(0, 3, (M, 3)).astype(np.float32))
    ds.append(d)
    ts.append(t)
  return stack(ds), stack(ts)


@jax.jit
def _one_to_one(dets, tracks, beta, delta):
  def one(d, t):
    c = association.pairwise_costs(d, t, 1.0, beta, delta, gate='radius', radius=25.0)
    g = association.greedy_match(c, 'rounds')
    streamed = association.greedy_associate(d, t, 1.0, beta, delta, gate='radius', radius=25.0)
    return (g, association.greedy_match(c, 'sequential'), streamed,
            association.hungarian_match(c), c.allowed)
  return jax.vmap(one)(dets, tracks)


@settings(max_examples=15, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), beta=st.sampled_from([0.0, 1.0, 50.0]),
       delta=st.sampled_from([0.0, 10.0]))
def test_matches_are_one_to_one_and_gated(seed, beta, delta):
  dets, tracks = _costs_batch(seed, beta, delta)
  g, s, streamed, h, allowed = jax.device_get(
      _one_to_one(dets, tracks, np.float32(beta), np.float32(delta)))
  np.testing.assert_array_equal(g, s)      # rounds == sequential with depth/velocity terms too
  np.testing.assert_array_equal(g, streamed)
  for r2c, ok in zip(list(g) + list(h), list(allowed) * 2):
    j = r2c[r2c >= 0]
    assert len(np.unique(j)) == len(j)
    assert ok[np.nonzero(r2c >= 0)[0], j].all()


def test_radius_gate_and_weights_hand_case():
  # Two detections, two tracks; pixel cost alone prefers (0,0), depth flips it.
  d, t, _ = pad_case((np.array([[100.0, 100.0], [300.0, 300.0]]), np.zeros((2, 2)),
                      np.array([[80.0, 80, 120, 120], [280, 280, 320, 320]]), np.zeros(2, int),
                      np.array([[101.0, 100.0], [104.0, 100.0]]),
                      np.array([[80.0, 80, 120, 120], [80, 80, 120, 120]]), np.zeros(2, int)),
                     k=2, m=2)
  d = d.replace(depth=np.array([10.0, 20.0], np.float32))
  t = t.replace(depth=np.array([30.0, 10.0], np.float32))
  c = association.pairwise_costs(d, t, 1.0, 0.0, 0.0, gate='radius', radius=5.0)
  np.testing.assert_array_equal(association.greedy_match(c), [0, -1])
  np.testing.assert_allclose(c.pixel[0], [1.0, 16.0])
  c = association.pairwise_costs(d, t, 1.0, 1.0, 0.0, gate='radius', radius=5.0)
  np.testing.assert_allclose(c.cost[0], [1.0 + 400.0, 16.0 + 0.0])
  np.testing.assert_array_equal(association.greedy_match(c), [1, -1])
  with pytest.raises(ValueError, match='gate'):
    association.pairwise_costs(d, t, 1.0, 0.0, 0.0, gate='iou')


def test_naive_proposal_rule_would_be_wrong():
  # The counter-example in _greedy_rounds' docstring: row 1 loses column 0 to row 0 and falls
  # back to column 1, which row 2 proposed first; row 2 must end with column 2.
  cost = jnp.asarray([[0.0, 5.0, 9.0], [1.0, 2.0, 9.0], [9.0, 0.0, 1.0]])
  allowed = jnp.ones((3, 3), bool)
  np.testing.assert_array_equal(association._greedy_rounds(cost, allowed), [0, 1, 2])


def _soft_loss(params, det_inputs, dets, tracks, target):
  alpha, beta, delta = params
  center, tracking, depth, velocity = det_inputs
  dets = dets.replace(center=center, tracking=tracking, depth=depth, velocity=velocity)
  c = association.pairwise_costs(dets, tracks, alpha, beta, delta, gate='area')
  p = association.soft_match(c, 1000.0, 2000.0, method='sinkhorn', num_iters=30)
  return -jnp.sum(target * jnp.log(p + 1e-9))


def test_soft_match_gradients_and_low_temperature():
  rng = np.random.default_rng(0)
  n = 6
  ct = np.stack([np.arange(n) * 100.0 + 50, np.full(n, 200.0)], 1)
  tr_ct = ct + rng.normal(0, 2, ct.shape)
  wh = np.full((n, 2), 150.0)   # neighbours 100 px apart pass the area gate
  box = lambda c: np.concatenate([c - wh / 2, c + wh / 2], 1)
  d, t, _ = pad_case((ct, np.zeros((n, 2)), box(ct), np.zeros(n, int), tr_ct[::-1],
                      box(tr_ct[::-1]), np.zeros(n, int)), k=8, m=8)
  d = d.replace(depth=rng.uniform(5, 40, 8).astype(np.float32),
                velocity=rng.normal(0, 1, (8, 3)).astype(np.float32))
  t = t.replace(depth=rng.uniform(5, 40, 8).astype(np.float32),
                velocity=rng.normal(0, 1, (8, 3)).astype(np.float32))
  d, t = jax.tree.map(jnp.asarray, (d, t))
  @jax.jit
  def hard_decisions(d, t):
    c = association.pairwise_costs(d, t, 1.0, 0.01, 0.01, gate='area')
    out = [association.greedy_match(c)]
    for method in ('sinkhorn', 'softmin'):
      p = association.soft_match(c, 1e-2, 1e4, method=method)
      hard = jnp.argmax(p, axis=1)
      out.append(jnp.where(d.valid & (hard < p.shape[1] - 1), hard, -1))
    return out
  greedy, sinkhorn, softmin = hard_decisions(d, t)
  assert int(jnp.sum(greedy >= 0)) == n
  np.testing.assert_array_equal(sinkhorn, greedy)
  np.testing.assert_array_equal(softmin, greedy)
  target = jax.nn.one_hot(jnp.where(greedy >= 0, greedy, 8), 9)
  params = (jnp.float32(1.0), jnp.float32(0.01), jnp.float32(0.01))
  inputs = (d.center, d.tracking, d.depth, d.velocity)
  g_params, g_dets = jax.jit(jax.grad(_soft_loss, argnums=(0, 1)))(params, inputs, d, t, target)
  for g in g_params:
    assert np.isfinite(g) and g != 0
  for name, g in zip(('center', 'tracking', 'depth', 'velocity'), g_dets):
    g = np.asarray(g)
    assert np.all(np.isfinite(g)) and np.any(g != 0), name


def test_streamed_greedy_under_nested_vmap_and_alone():
  # The batch-native row loop merges nested vmaps into one batch and also runs on one frame.
  rng = np.random.default_rng(3)
  frames = [pad_case(random_case(rng, K, M, 60.0), rng=rng)[:2] for _ in range(6)]
  dets, tracks = stack([f[0] for f in frames]), stack([f[1] for f in frames])
  flat = jax.jit(jax.vmap(lambda d, t: association.greedy_match(
      association.pairwise_costs(d, t, 1.0, 0.0, 0.0), 'rounds')))(dets, tracks)
  grid = lambda x: x.reshape((2, 3) + x.shape[1:])
  nested = jax.jit(jax.vmap(jax.vmap(
      lambda d, t: association.greedy_associate(d, t, 1.0, 0.0, 0.0))))(
          jax.tree.map(grid, dets), jax.tree.map(grid, tracks))
  np.testing.assert_array_equal(np.asarray(nested).reshape(flat.shape), flat)
  alone = association.greedy_associate(*jax.tree.map(lambda x: x[4], (dets, tracks)),
                                       1.0, 0.0, 0.0)
  np.testing.assert_array_equal(alone, flat[4])


@pytest.mark.parametrize('method', ['sinkhorn', 'softmin'])
def test_soft_match_log_is_the_log_of_the_probabilities(method):
  rng = np.random.default_rng(5)
  d, t, _ = pad_case(random_case(rng, 6, 7, 60.0), k=8, m=8, rng=rng)
  c = association.pairwise_costs(d, t, 1.0, 0.0, 0.0, gate='radius', radius=40.0)
  p = association.soft_match(c, 50.0, 400.0, method=method)
  log_p = association.soft_match(c, 50.0, 400.0, method=method, log=True)
  np.testing.assert_allclose(np.exp(log_p), p, rtol=1e-5, atol=1e-7)
  # Far below float32's smallest probability the log stays finite (a loss keeps its gradient).
  far = association.soft_match(c, 1e-3, 400.0, method=method, log=True)
  assert np.all(np.isfinite(np.asarray(far)[np.asarray(d.valid)]))


def test_greedy_method_names_what_auto_runs():
  """'auto' is the narrow sequential loop on the CPU (rounds on accelerators); the bench device
  command records it beside the measured methods."""
  assert association.greedy_method() == 'sequential'   # the suite runs on the CPU
  assert association.greedy_method('rounds') == 'rounds'
  with pytest.raises(ValueError, match="greedy method must be 'auto', 'rounds' or 'sequential', "
                     "got 'fast'"):
    association.greedy_method('fast')
