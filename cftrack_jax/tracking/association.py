"""Fixed-size association of K detections to M track slots (CFTrack's greedy matcher).

The cost of pairing detection i with track j (docs/design.md §8) is

    cost[i, j] = alpha * |p_i + D_i - p_j|^2 + beta * (d_i - d_j')^2 + delta * |v_i - v_j|^2

* p: amodal centre, full-res pixels; D_i: the predicted displacement to the previous frame
  (CenterTrack's `tracking`), so p_i + D_i is where detection i was one frame ago and p_j is where
  track j was last seen.
* d: depth (camera z) in metres. d_j' = d_j + vz_j * dt is the track's depth moved to the current
  frame by its own velocity (dt = 0 gives the raw depth).
* v: camera-frame velocity (x, y, z) in m/s.

Units and scale. The three terms are kept in their natural units, so the weights carry them:
alpha is per px^2, beta per m^2 and delta per (m/s)^2. Their ratios say how much of one error is
worth how much of another: with alpha = 1, beta = 100 makes 1 m of depth disagreement cost as much
as 10 px of displacement error, delta = 400 makes 1 m/s cost as much as 20 px. Nothing is
normalised per box, which is what makes the pixel-only case (beta = delta = 0, any alpha > 0)
rank pairs exactly as CenterTrack's squared pixel distance does.

Gates (a gated pair can never match): same class, both slots valid (detection `valid`, track
id >= 0), and either CenterTrack's area gate (squared pixel distance <= the area of BOTH boxes,
i.e. distance <= sqrt(w h) of each) or a radius gate (pixel distance <= radius). Gates look at the
pixel term only, so adding depth / velocity terms re-ranks candidates but never admits a pair that
CenterTrack would have rejected.

Matchers over the same cost and gates:
* `greedy_match`: rows in order (detections in descending score) each take their cheapest free
  track, exactly CenterTrack's `greedy_assignment`. Three exact implementations: parallel rounds
  (`_greedy_rounds`, proof there: a handful of wide steps instead of one step per row), the
  literal row-by-row loop over the matrix (`greedy_match_sequential`) and the same loop without
  the matrix (`greedy_associate`: each step computes its row's costs). The row loops run to the
  last valid row, and under vmap once for the whole batch (`_batch_native`), so padded rows and
  batching cost nothing. `associate` picks per backend: the streamed loop on CPU, the rounds on
  accelerators.
* `hungarian_match`: optimal assignment (optax.assignment.hungarian_algorithm); pairs through a
  gate are rejected afterwards, as CenterTrack's `--hungarian` does.
* `soft_match`: a differentiable relaxation (row softmin or Sinkhorn with a dustbin) whose
  gradients reach alpha, beta, delta and every detection / track input.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from cftrack_jax.core import types

GATES = ('area', 'radius')
MATCHERS = ('greedy', 'hungarian')


class Costs(NamedTuple):
  """Pairwise terms between K detections and M tracks.

  cost: [K,M] f32 the weighted cost; allowed: [K,M] bool the pairs that pass every gate;
  pixel: [K,M] f32 squared pixel distance |p_i + D_i - p_j|^2 (what the gates look at).
  """
  cost: jax.Array
  allowed: jax.Array
  pixel: jax.Array


def _is_zero(x) -> bool:
  return isinstance(x, (int, float)) and x == 0


def first_argmin(x, axis: int = -1):
  """np.argmin (first index of the minimum) as two plain reductions (XLA:CPU's variadic argmin
  reduction is several times slower). All-inf rows give 0, as np.argmin."""
  m = jnp.min(x, axis=axis, keepdims=True)
  n = x.shape[axis]
  idx = jax.lax.broadcasted_iota(jnp.float32, x.shape, axis % x.ndim)
  return jnp.min(jnp.where(x == m, idx, jnp.float32(n)), axis=axis).astype(jnp.int32) % n


def _box_area(bbox):
  return (bbox[..., 2] - bbox[..., 0]) * (bbox[..., 3] - bbox[..., 1])


class CostInputs(NamedTuple):
  """What the cost reads of one side of the match, one array per scalar component, [N] each.

  x, y: the position compared (detections: centre + displacement, i.e. where the detection was
  one frame ago; tracks: where the track was last seen), full-res px; depth (m; tracks: moved by
  their own vz * dt); vx, vy, vz (m/s); area: box area (px^2); cls: i32; valid: bool.
  Split per component because on XLA:CPU a reduction over a trailing axis of 2 or 3 costs far
  more than the arithmetic itself.
  """
  x: jax.Array
  y: jax.Array
  depth: jax.Array
  vx: jax.Array
  vy: jax.Array
  vz: jax.Array
  area: jax.Array
  cls: jax.Array
  valid: jax.Array


def detection_inputs(dets: types.Detections) -> CostInputs:
  prev = dets.center + dets.tracking
  v = dets.velocity
  return CostInputs(x=prev[..., 0], y=prev[..., 1], depth=dets.depth, vx=v[..., 0],
                    vy=v[..., 1], vz=v[..., 2], area=_box_area(dets.bbox), cls=dets.cls,
                    valid=dets.valid)


def track_inputs(tracks: types.TrackState, dt=0.0) -> CostInputs:
  v = tracks.velocity
  return CostInputs(x=tracks.center[..., 0], y=tracks.center[..., 1],
                    depth=tracks.depth + v[..., 2] * dt, vx=v[..., 0], vy=v[..., 1],
                    vz=v[..., 2], area=_box_area(tracks.bbox), cls=tracks.cls,
                    valid=tracks.id >= 0)


def pair_costs(a: CostInputs, b: CostInputs, alpha, beta, delta, gate: str = 'area',
               radius=0.0, max_cost=None) -> Costs:
  """The cost and the gates of every pair of `a` (detections) and `b` (tracks), elementwise.

  The one definition of the cost: `a` and `b` broadcast against each other ([K,1] and [1,M] for
  a matrix, [B,1] and [B,M] for one row of B frames). Terms whose weight is a literal 0 are
  skipped, so the pixel-only cost is exactly alpha times CenterTrack's squared distance.
  max_cost: None, or [] the hard matchers' dustbin: a pair that costs more is not allowed (the
  soft match's `unmatched_cost`, cfg.track.max_cost; inf allows every pair, as None does).
  """
  if gate not in GATES:
    raise ValueError(f'association gate must be one of {GATES}, got {gate!r}')
  dx, dy = a.x - b.x, a.y - b.y
  pixel = dx * dx + dy * dy
  cost = alpha * pixel
  if not _is_zero(beta):
    dd = a.depth - b.depth
    cost = cost + beta * (dd * dd)
  if not _is_zero(delta):
    dvx, dvy, dvz = a.vx - b.vx, a.vy - b.vy, a.vz - b.vz
    cost = cost + delta * (dvx * dvx + dvy * dvy + dvz * dvz)
  allowed = a.valid & b.valid & (a.cls == b.cls)
  if gate == 'area':
    allowed &= (pixel <= a.area) & (pixel <= b.area)
  else:
    allowed &= pixel <= radius * radius
  if max_cost is not None:
    allowed &= cost <= max_cost
  return Costs(cost=jnp.asarray(cost), allowed=jnp.asarray(allowed), pixel=jnp.asarray(pixel))


def pairwise_costs(dets: types.Detections, tracks: types.TrackState, alpha, beta, delta,
                   gate: str = 'area', radius: float = 0.0, dt=0.0, max_cost=None) -> Costs:
  """The cost matrix and the gate mask of one frame.

  Args:
    dets: K detection slots (any order; the matchers read rows in index order).
    tracks: M track slots.
    alpha, beta, delta: [] weights (px^-2, m^-2, (m/s)^-2); may be traced (differentiable).
    gate: 'area' (CenterTrack) or 'radius' (pixel distance <= radius, full-res px).
    radius: the radius gate's radius (full-res px).
    dt: [] seconds since the tracks were last updated (moves the track depth by vz * dt).
    max_cost: None or [] the dustbin gate (`pair_costs`).
  Returns: Costs with [K,M] arrays.
  """
  a = jax.tree.map(lambda x: x[:, None], detection_inputs(dets))
  b = jax.tree.map(lambda x: x[None, :], track_inputs(tracks, dt))
  return pair_costs(a, b, alpha, beta, delta, gate=gate, radius=radius, max_cost=max_cost)


# ----------------------------------------------------------------------------- greedy
def _greedy_rounds(cost, allowed):
  """Row-order greedy matching by parallel rounds; returns (row_to_col [K] i32, -1 = none).

  Each round, every unresolved row proposes its cheapest allowed free column (first index on
  ties, like np.argmin). A row with no such column is resolved as unmatched. A row that proposes
  column c is resolved with c if no EARLIER unresolved row has c among its allowed columns.
  Used columns leave the free set; repeat until every row is resolved.

  Why this equals the sequential loop (row i takes the cheapest allowed column not taken by
  rows < i), by induction over rounds, with the invariant "every resolved row holds its
  sequential choice":
  * A later row j > i resolved earlier took a column that is not allowed for i (i was an earlier
    unresolved row when j won), so it never shrinks i's candidates. Earlier resolved rows hold
    their sequential choices by induction. So i's current candidates are a superset of its
    sequential candidates minus the columns that still-unresolved earlier rows will take.
  * Those earlier unresolved rows can only ever take columns allowed for them, which excludes
    the proposal c. Removing other columns from a set keeps its first minimum c the first
    minimum, so c is i's sequential choice. If i has no candidate now, it has none sequentially.
  * The first unresolved row always wins, so there are at most K rounds; with gated costs (each
    detection sees a few tracks) the chains of conflicts are short and a few rounds suffice.
  (The weaker rule "no earlier row PROPOSES c" is wrong: an earlier row that loses its first
  choice may fall back to c later.)
  """
  k, m = cost.shape
  inf = jnp.asarray(jnp.inf, cost.dtype)
  c = jnp.where(allowed, cost, inf)
  rows = jnp.arange(k)
  earlier = rows[:, None] < rows[None, :]                              # [k', i]: k' < i
  cols = jnp.arange(m)

  def cond(carry):
    _, _, unresolved = carry
    return jnp.any(unresolved)

  def body(carry):
    match, free, unresolved = carry
    masked = jnp.where(free[None, :] & unresolved[:, None], c, inf)    # [K,M]
    has = jnp.min(masked, axis=1) < inf
    prop = first_argmin(masked, axis=1)                                # [K]
    # blocked[i]: some earlier unresolved row k' has prop[i] allowed and still free.
    col_allowed = jnp.take(allowed & free[None, :], prop, axis=1)      # [k', i]
    blocked = jnp.any(col_allowed & unresolved[:, None] & earlier, axis=0)
    win = unresolved & has & ~blocked
    match = jnp.where(win, prop, match)
    taken = jnp.any((prop[:, None] == cols[None, :]) & win[:, None], axis=0)
    free = free & ~taken
    unresolved = unresolved & has & ~win
    return match, free, unresolved

  init = (jnp.full((k,), -1, jnp.int32), jnp.ones((m,), bool), jnp.any(allowed, axis=1))
  match, _, _ = jax.lax.while_loop(cond, body, init)
  return match


def _batch_native(batched_fn):
  """A per-example function made from one written for a leading batch axis (for while loops).

  `jax.vmap` of a `lax.while_loop` whose trip count differs between examples batches the loop
  counter as well, so every `x[i]` in the body becomes a gather and every `.at[i].set` a
  scatter. Written for a batch, the counter stays one scalar (the loop runs to the batch's
  longest trip count) and row reads are plain dynamic slices. The returned function computes
  one example; under `vmap` (nested to any depth, inside jit and scan) it calls `batched_fn`
  once on all the examples, the vmapped axes merged into one.

  batched_fn(*args): every leaf of args and of its outputs has the leading batch axis.
  """
  def broadcast(args, in_batched, size):
    return [jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (size,) + x.shape), a, ab)
            for a, ab in zip(args, in_batched)]

  @jax.custom_batching.custom_vmap
  def merged(*args):
    return batched_fn(*args)

  @merged.def_vmap
  def _merged_rule(axis_size, in_batched, *args):
    args = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]),
                        broadcast(args, in_batched, axis_size))
    out = jax.tree.map(lambda y: y.reshape((axis_size, -1) + y.shape[1:]), merged(*args))
    return out, jax.tree.map(lambda _: True, out)

  @jax.custom_batching.custom_vmap
  def single(*args):
    return jax.tree.map(lambda y: y[0], merged(*jax.tree.map(lambda x: x[None], args)))

  @single.def_vmap
  def _single_rule(axis_size, in_batched, *args):
    out = merged(*broadcast(args, in_batched, axis_size))
    return out, jax.tree.map(lambda _: True, out)

  return single


def _greedy_loop(row_cost, num_rows, shape):
  """The literal CenterTrack loop over B frames at once: rows i < num_rows, in order, each take
  the cheapest free column (first index on ties, as np.argmin); an all-inf row takes none.

  row_cost(i) -> [B,M] the gated cost of row i of every frame (inf = not allowed).
  num_rows: [] i32 rows to visit (the last valid row of any frame + 1); shape: (B, K, M).
  Returns row_to_col [B,K] i32 (-1 = none).
  """
  b, k, m = shape
  inf = jnp.float32(jnp.inf)
  cols = jax.lax.broadcasted_iota(jnp.int32, (b, m), 1)

  def body(carry):
    i, match, free = carry
    row = jnp.where(free, row_cost(i), inf)
    j = jnp.where(jnp.min(row, axis=1) < inf, first_argmin(row, axis=1), -1)
    match = jax.lax.dynamic_update_index_in_dim(match, j, i, 0)
    return i + 1, match, free & (cols != j[:, None])

  init = (jnp.int32(0), jnp.full((k, b), -1, jnp.int32), jnp.ones((b, m), bool))
  _, match, _ = jax.lax.while_loop(lambda c: c[0] < num_rows, body, init)
  return match.T


def _num_rows(valid):
  """[] i32: the last True row of any frame of valid [B,K], plus one."""
  return jnp.max(jnp.where(valid, jnp.arange(valid.shape[1], dtype=jnp.int32) + 1, 0))


def _greedy_sequential_batched(cost, valid_rows):
  """cost [B,K,M] (inf = not allowed), valid_rows [B,K] -> row_to_col [B,K]."""
  rows = jnp.swapaxes(cost, 0, 1)                                      # [K,B,M]
  read = lambda i: jax.lax.dynamic_index_in_dim(rows, i, 0, keepdims=False)
  return _greedy_loop(read, _num_rows(valid_rows), cost.shape)


_greedy_sequential = _batch_native(_greedy_sequential_batched)


def greedy_associate(dets: types.Detections, tracks: types.TrackState, alpha, beta, delta,
                     gate: str = 'area', radius=0.0, dt=0.0, max_cost=None) -> jax.Array:
  """`greedy_match(pairwise_costs(...), 'sequential')` without the [K,M] cost matrix.

  Each step of the row loop computes the cost of its one row against the M tracks (the same
  `pair_costs`), so a frame costs (valid rows) x M instead of K x M, and nothing [K,M] is ever
  written. The fastest exact greedy on CPU (benchmarks/track.py). Returns row_to_col [K] i32.
  """
  if gate not in GATES:
    raise ValueError(f'association gate must be one of {GATES}, got {gate!r}')
  weights = (alpha, beta, delta, radius, max_cost)
  is_static = [w is None or isinstance(w, (int, float)) for w in weights]
  traced = [jnp.asarray(w, jnp.float32) for w, s in zip(weights, is_static) if not s]

  def batched(det: CostInputs, trk: CostInputs, traced):
    it = iter(traced)
    w = [v if s else next(it)[:, None] for v, s in zip(weights, is_static)]  # [B,1] if traced
    rows = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1)[..., None], det)   # [K,B,1]

    def row_cost(i):
      a = jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, i, 0, keepdims=False), rows)
      c = pair_costs(a, trk, w[0], w[1], w[2], gate=gate, radius=w[3], max_cost=w[4])
      return jnp.where(c.allowed, c.cost, jnp.inf)

    b, k = det.valid.shape
    return _greedy_loop(row_cost, _num_rows(det.valid), (b, k, trk.valid.shape[1]))

  return _batch_native(batched)(detection_inputs(dets), track_inputs(tracks, dt), traced)


def greedy_method(method: str = 'auto') -> str:
  """The greedy matcher greedy_match runs for `method`: 'auto' is 'sequential' on the CPU and
  'rounds' on accelerators; 'rounds' and 'sequential' are themselves; anything else raises."""
  if method == 'auto':
    return 'sequential' if jax.default_backend() == 'cpu' else 'rounds'
  if method not in ('rounds', 'sequential'):
    raise ValueError(f"greedy method must be 'auto', 'rounds' or 'sequential', got {method!r}")
  return method


def greedy_match(costs: Costs, method: str = 'auto') -> jax.Array:
  """CenterTrack's greedy_assignment over gated costs: row_to_col [K] i32 (-1 = unmatched).

  method: 'rounds' (`_greedy_rounds`: a few wide steps), 'sequential' (one narrow step per
  valid row) or 'auto': sequential on CPU, where XLA's per-iteration overhead is small and the
  narrow steps win (benchmarks/track.py), rounds on accelerators, where every while-loop
  iteration costs a round trip to the host. Both give the same matches.
  """
  if greedy_method(method) == 'rounds':
    return _greedy_rounds(costs.cost, costs.allowed)
  return greedy_match_sequential(costs)


def greedy_match_sequential(costs: Costs) -> jax.Array:
  """Same result as greedy_match, one row at a time (a lax.while_loop over the valid rows)."""
  return _greedy_sequential(jnp.where(costs.allowed, costs.cost, jnp.inf),
                            jnp.any(costs.allowed, axis=1))


# ----------------------------------------------------------------------------- hungarian
def hungarian_match(costs: Costs) -> jax.Array:
  """Minimum-cost assignment; pairs outside a gate are dropped afterwards. row_to_col [K] i32.

  Gated pairs get a cost larger than any sum of allowed costs, so the optimum first uses as few
  gated pairs as possible and then minimises the allowed cost; the gated pairs it still needs
  for a full min(K, M) assignment are rejected (CenterTrack: "D > 1e16 rejected").
  """
  k, m = costs.cost.shape
  finite = jnp.where(costs.allowed, costs.cost, 0.0)
  penalty = 1.0 + 2.0 * jnp.sum(jnp.abs(finite))
  c = jnp.where(costs.allowed, costs.cost, penalty)
  rows, cols = optax.assignment.hungarian_algorithm(c)
  ok = costs.allowed[rows, cols]
  return jnp.full((k,), -1, jnp.int32).at[rows].set(jnp.where(ok, cols, -1).astype(jnp.int32))


def match(costs: Costs, matcher: str = 'greedy') -> jax.Array:
  """Dispatch on the matcher name ('greedy' | 'hungarian'); returns row_to_col [K] i32."""
  if matcher == 'greedy':
    return greedy_match(costs)
  if matcher == 'hungarian':
    return hungarian_match(costs)
  raise ValueError(f'association matcher must be one of {MATCHERS}, got {matcher!r}')


def col_to_row(row_to_col: jax.Array, num_cols: int) -> jax.Array:
  """Inverse of a one-to-one row_to_col [K]: col_to_row [num_cols] i32 (-1 = unmatched)."""
  k = row_to_col.shape[0]
  target = jnp.where(row_to_col >= 0, row_to_col, num_cols)           # dump column
  out = jnp.full((num_cols + 1,), -1, jnp.int32).at[target].set(jnp.arange(k, dtype=jnp.int32))
  return out[:num_cols]


# ----------------------------------------------------------------------------- soft
def soft_match(costs: Costs, temperature, unmatched_cost, method: str = 'sinkhorn',
               num_iters: int = 50, log: bool = False) -> jax.Array:
  """Differentiable assignment probabilities over the gated costs.

  Every row and column gets a dustbin ("unmatched") with cost `unmatched_cost`; a pair outside
  the gates has probability 0 (the gate mask itself carries no gradient).
  * 'softmin': each row softmins over its allowed columns and its dustbin (rows compete, columns
    do not).
  * 'sinkhorn': log-domain Sinkhorn on the (K+1) x (M+1) matrix with the dustbins (SuperGlue's
    construction): rows and columns sum to 1 except the dustbins, which absorb the slack.
  As temperature -> 0, row argmaxes agree with the greedy matcher on well-separated costs
  (each row's cheapest column is much cheaper than its alternatives and conflict-free).

  Args:
    costs: Costs of K detections and M tracks.
    temperature: [] > 0, in cost units (px^2 when alpha = 1).
    unmatched_cost: [] the dustbin cost (a pair costlier than this prefers to stay unmatched).
    method: 'sinkhorn' or 'softmin'; num_iters: Sinkhorn iterations.
    log: return log-probabilities (exact in log space: a loss on a near-impossible true match
      keeps its gradient, where log(p + eps) would saturate).
  Returns: [K, M+1] probabilities (or their logs), column M = unmatched.
  """
  k = costs.cost.shape[0]
  if method == 'softmin':
    logits, dust = _logits(costs, temperature, unmatched_cost)
    full = jnp.concatenate([logits, jnp.broadcast_to(dust, (k, 1))], axis=1)
    return jax.nn.log_softmax(full, axis=1) if log else jax.nn.softmax(full, axis=1)
  if method != 'sinkhorn':
    raise ValueError(f"soft_match method must be 'sinkhorn' or 'softmin', got {method!r}")
  log_p = sinkhorn_log_plan(costs, temperature, unmatched_cost, num_iters)[:k]
  return log_p if log else jnp.exp(log_p)


def _logits(costs: Costs, temperature, unmatched_cost):
  """(logits [K,M] with the gated pairs at -1e30, the dustbin's logit [])."""
  neg = jnp.asarray(-1e30, costs.cost.dtype)
  return (jnp.where(costs.allowed, -costs.cost / temperature, neg),
          -unmatched_cost / temperature)


def sinkhorn_log_plan(costs: Costs, temperature, unmatched_cost,
                      num_iters: int = 50) -> jax.Array:
  """[K+1, M+1] the log of soft_match's Sinkhorn plan with both dustbins: row K is the tracks'
  dustbin (column j's mass there = the probability that track j takes no detection), column M
  the detections'. Real rows and columns have mass 1, the dustbins the other side's count."""
  k, m = costs.cost.shape
  logits, dust = _logits(costs, temperature, unmatched_cost)
  z = jnp.concatenate([
      jnp.concatenate([logits, jnp.broadcast_to(dust, (k, 1))], axis=1),
      jnp.concatenate([jnp.broadcast_to(dust, (1, m)), jnp.zeros((1, 1), logits.dtype)], 1),
  ], axis=0)                                                           # [K+1, M+1]
  # Marginals: 1 per real row / column, the dustbins take the other side's count.
  log_mu = jnp.log(jnp.concatenate([jnp.ones((k,)), jnp.asarray([float(m)])]))
  log_nu = jnp.log(jnp.concatenate([jnp.ones((m,)), jnp.asarray([float(k)])]))

  def step(uv, _):
    u, v = uv
    u = log_mu - jax.nn.logsumexp(z + v[None, :], axis=1)
    v = log_nu - jax.nn.logsumexp(z + u[:, None], axis=0)
    return (u, v), None

  (u, v), _ = jax.lax.scan(step, (jnp.zeros(k + 1), jnp.zeros(m + 1)), None, length=num_iters)
  return z + u[:, None] + v[None, :]


def associate(dets: types.Detections, tracks: types.TrackState, alpha, beta, delta,
              gate: str = 'area', radius: float = 0.0, matcher: str = 'greedy',
              dt=0.0, max_cost=None) -> tuple[jax.Array, jax.Array]:
  """Hard association of one frame: (row_to_col [K] i32, col_to_row [M] i32), -1 = unmatched."""
  kw = dict(gate=gate, radius=radius, dt=dt, max_cost=max_cost)
  if matcher == 'greedy' and greedy_method('auto') == 'sequential':
    r2c = greedy_associate(dets, tracks, alpha, beta, delta, **kw)
  else:
    costs = pairwise_costs(dets, tracks, alpha, beta, delta, **kw)
    r2c = match(costs, matcher)
  return r2c, col_to_row(r2c, tracks.id.shape[0])
