"""Learning alpha, beta, delta by gradient descent through the soft association.

The association cost is a negative log-likelihood in disguise. If the errors between a detection
i and its own track j are Gaussian, with per-axis variances s_p^2 for the pixel term
(p_i + D_i - p_j), s_d^2 for depth and s_v^2 for velocity, then

    -log p(i matches j) = alpha |dp|^2 + beta dd^2 + delta |dv|^2 + const,
    alpha = 1 / (2 s_p^2),  beta = 1 / (2 s_d^2),  delta = 1 / (2 s_v^2)

and the row softmin of `association.soft_match` (temperature 1, a dustbin for the unmatched) is
exactly the posterior over a detection's candidates. So minimising the cross-entropy of the
softmin against the true matches over (log alpha, log beta, log delta, unmatched cost) must find
those weights: a check that the relaxation, its gradients and the cost's units fit together,
and the starting point for learning them end to end.

`learn_weights` fits them on pairs of frames (the previous frame's objects as tracks, this
frame's as detections, some objects born or gone) drawn with known noise; `analytic_weights` is
the formula above (`inverse_variance_weights`, which the association study's noise-matched
weights share). Run it (settings: studies/configs/association.py, learn_association):

    cftrack study learn-association [--config.learn_association.noise.center_px=4]
        [--config.learn_association.noise.disp_px=2] [--config.learn_association.pairs=256] ...
"""

from __future__ import annotations

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cftrack_jax.core import types
from cftrack_jax.tracking import association
from cftrack_jax.tracking import association_loss
from cftrack_jax.tracking import camera
from studies import configs as study_configs
from studies.configs import association as study_config


@dataclasses.dataclass(frozen=True)
class PairNoise:
  """Per-axis standard deviations: detection and track centres (px), the detection's
  displacement (px), depths (m) and velocities (m/s) of both sides."""
  center_px: float
  disp_px: float
  depth_m: float
  vel_mps: float

  @classmethod
  def default(cls) -> 'PairNoise':
    """The study config's (studies/configs/association.py, learn_association.noise)."""
    return cls(**study_config.get_config().learn_association.noise.to_dict())


def residual_variances(noise: PairNoise) -> tuple[float, float, float]:
  """Per-axis variances of the three residuals between a detection and its own track.

  Pixel (p_i + D_i - p_j: the detection's and the track's centre, the displacement), px^2;
  depth (both sides), m^2; velocity (both sides), (m/s)^2.
  """
  return (2 * noise.center_px ** 2 + noise.disp_px ** 2, 2 * noise.depth_m ** 2,
          2 * noise.vel_mps ** 2)


def inverse_variance_weights(variances: tuple[float, float, float],
                             scale: float) -> dict[str, float]:
  """alpha, beta, delta = scale / the variance of each residual (px^2, m^2, (m/s)^2).

  scale 1/2: the Gaussian negative log-likelihood's weights (`analytic_weights`); scale = the
  pixel variance: the same weights relative to alpha = 1 (the association study's
  noise-matched weights).
  """
  var_p, var_d, var_v = variances
  return {'alpha': scale / var_p, 'beta': scale / var_d, 'delta': scale / var_v}


def analytic_weights(noise: PairNoise) -> dict[str, float]:
  """The Gaussian negative log-likelihood's weights (px^-2, m^-2, (m/s)^-2)."""
  return inverse_variance_weights(residual_variances(noise), 0.5)


def make_pairs(seed: int, pairs: int, noise: PairNoise, objects: int = 16, slots: int = 24,
               born: float = 0.2, window=(80.0, 50.0)):
  """Random frame pairs: (Detections [N,K], TrackState [N,M], target [N,K] i32).

  `objects` objects per pair in a window of `window` px (crowded: neighbours are a few sigma
  apart), depths 5-50 m, velocities N(0, 3 m/s); a fraction `born` of the detections has no
  track (target M, the dustbin) and as many tracks have no detection. Slots beyond the objects
  are padding. target[n, i] is detection i's true track slot.
  """
  rng = np.random.default_rng(seed)
  k = m = slots
  n_trk = objects
  n_new = int(round(born * objects))
  shape = (pairs, objects)
  prev = rng.uniform(0, 1, shape + (2,)) * np.asarray(window)
  motion = rng.normal(0, 10, shape + (2,))
  depth = rng.uniform(5, 50, shape)
  vel = rng.normal(0, 3, shape + (3,))
  # Detections: objects n_new.. continue their tracks; the first n_new are new objects.
  now = prev + motion
  det_center = now + rng.normal(0, noise.center_px, now.shape)
  det_disp = -motion + rng.normal(0, noise.disp_px, now.shape)
  det_depth = depth + rng.normal(0, noise.depth_m, shape)
  det_vel = vel + rng.normal(0, noise.vel_mps, vel.shape)
  # The tracks of the new objects' slots belong to other, undetected objects.
  gone = (np.arange(objects) < n_new)[None, :]
  prev = np.where(gone[..., None], rng.uniform(0, 1, shape + (2,)) * np.asarray(window), prev)
  depth = np.where(gone, rng.uniform(5, 50, shape), depth)
  vel = np.where(gone[..., None], rng.normal(0, 3, shape + (3,)), vel)
  trk_center = prev + rng.normal(0, noise.center_px, prev.shape)
  trk_depth = depth + rng.normal(0, noise.depth_m, shape)
  trk_vel = vel + rng.normal(0, noise.vel_mps, vel.shape)
  order = np.argsort(rng.uniform(size=shape), axis=1)      # track slot of each object
  target = np.where(np.arange(objects) < n_new, m, order).astype(np.int32)

  def pad(x, size, fill=0.0):
    out = np.full((pairs, size) + x.shape[2:], fill, np.float32)
    out[:, :x.shape[1]] = x
    return out

  def scatter(x):  # object a -> track slot order[a]
    out = np.zeros((pairs, m) + x.shape[2:], np.float32)
    np.put_along_axis(out, order.reshape(order.shape + (1,) * (x.ndim - 2)), x, axis=1)
    return out

  box = lambda c: np.concatenate([c - 20, c + 20], -1)
  dets = types.Detections(
      score=pad(np.ones(shape), k), cls=pad(np.zeros(shape), k, -1).astype(np.int32),
      center=pad(det_center, k), bbox=pad(box(det_center), k), tracking=pad(det_disp, k),
      depth=pad(det_depth, k), dim=np.ones((pairs, k, 3), np.float32),
      rot_y=np.zeros((pairs, k), np.float32), velocity=pad(det_vel, k),
      attribute=np.full((pairs, k), -1, np.int32), location=np.zeros((pairs, k, 3), np.float32),
      valid=np.arange(k)[None].repeat(pairs, 0) < objects)
  state = jax.device_get(camera.init_state(m, (1, 1)))
  ids = np.where(np.arange(m) < n_trk, np.arange(m), -1)[None].repeat(pairs, 0)
  tracks = jax.tree.map(lambda x: np.broadcast_to(x, (pairs,) + np.shape(x)).copy(), state)
  tracks = tracks.replace(id=ids.astype(np.int32), cls=np.where(ids >= 0, 0, -1).astype(np.int32),
                          center=scatter(trk_center), bbox=scatter(box(trk_center)),
                          depth=scatter(trk_depth), velocity=scatter(trk_vel))
  return dets, tracks, pad(target, k, m).astype(np.int32)


def pair_loss(log_w, dets, tracks, target):
  """Mean cross-entropy of the row softmin (temperature 1) against the true matches.

  log_w: [4] log alpha, log beta, log delta, and the dustbin cost u (not logged).
  """
  alpha, beta, delta = jnp.exp(log_w[0]), jnp.exp(log_w[1]), jnp.exp(log_w[2])

  def one(d, t, y):
    costs = association.pairwise_costs(d, t, alpha, beta, delta, gate='radius', radius=1e4)
    return association_loss.match_log_likelihood(costs, y, log_w[3], d.valid)

  ll, n = jax.vmap(one)(dets, tracks, target)
  return -jnp.sum(ll) / jnp.sum(n)


@functools.partial(jax.jit, static_argnames=('steps', 'lr'))
def _fit(log_w, dets, tracks, target, steps: int = 1000, lr: float = 0.05):
  opt = optax.adam(lr)

  def step(carry, _):
    w, s = carry
    loss, g = jax.value_and_grad(pair_loss)(w, dets, tracks, target)
    upd, s = opt.update(g, s)
    return (optax.apply_updates(w, upd), s), loss

  (w, _), losses = jax.lax.scan(step, (log_w, opt.init(log_w)), None, length=steps)
  return w, losses


def learn_weights(noise: PairNoise, pairs: int, seed: int,
                  init=(1e-2, 1e-2, 1e-2, 5.0)) -> dict:
  """Fits (alpha, beta, delta, unmatched cost) on `pairs` frame pairs drawn with `noise`."""
  data = jax.device_put(make_pairs(seed, pairs, noise))
  w0 = jnp.asarray([np.log(init[0]), np.log(init[1]), np.log(init[2]), init[3]], jnp.float32)
  w, losses = _fit(w0, *data)
  w = np.asarray(w)
  losses = np.asarray(losses)
  return {'alpha': float(np.exp(w[0])), 'beta': float(np.exp(w[1])),
          'delta': float(np.exp(w[2])), 'unmatched_cost': float(w[3]),
          'loss_first': float(losses[0]), 'loss_last': float(losses[-1])}


def run(args) -> int:
  """`cftrack study learn-association` (its --config's learn_association, with the overrides):
  prints the learned and the analytic weights as JSON."""
  la = study_configs.load(args).learn_association
  noise = PairNoise(**la.noise.to_dict())
  got = learn_weights(noise, la.pairs, la.seed)
  want = analytic_weights(noise)
  out = {'noise': dataclasses.asdict(noise), 'learned': got, 'analytic': want,
         'ratio': {k: got[k] / want[k] for k in want}}
  print(json.dumps(out, indent=1))
  return 0
