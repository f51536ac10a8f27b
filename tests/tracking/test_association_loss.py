"""The training-time association loss (cftrack_jax/tracking/association_loss.py) on a real batch of
the synthetic world: oracle heads make the true matches near certain, wrong displacements do not,
gradients reach the weights and the heads, and `cftrack track` picks the learned weights up."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cftrack_jax.data import pipeline
from cftrack_jax.data import targets as targets_lib
from cftrack_jax.evaluation import track as track_lib
from cftrack_jax.tracking import association_loss
from cftrack_jax.training import cftrack_task


@pytest.fixture(scope='module')
def cfg_batch(small_cfg_factory):
  cfg = small_cfg_factory()
  cfg.batch_size = 4
  cfg.loss.association = 1.0
  it = pipeline.make_train_iterator(cfg, cfg.cache_dir, split='all', train=False, num_epochs=1,
                                    shard_index=0, shard_count=1)
  batch = jax.tree.map(jnp.asarray, next(iter(it)))
  _, targets = targets_lib.make_train_inputs(batch, jax.random.PRNGKey(0), cfg)
  # Objects whose integer peaks coincide share one value of a dense head: only the first of
  # each peak is kept, so that oracle heads can hold every kept object's own values.
  ind, mask = np.asarray(targets.ind), np.array(targets.mask)
  for b in range(ind.shape[0]):
    seen = set()
    for i in np.nonzero(mask[b])[0]:
      mask[b, i] = ind[b, i] not in seen
      seen.add(ind[b, i])
  return cfg, batch, targets.replace(mask=jnp.asarray(mask))


def _oracle_outputs(cfg, targets, batch):
  """Dense head maps that hold the targets at every object's peak (zeros elsewhere)."""
  b, o = targets.ind.shape
  ho, wo = cfg.data.input_h // cfg.data.down_ratio, cfg.data.input_w // cfg.data.down_ratio

  def dense(values):  # [B,O,C] at ind -> [B,Ho,Wo,C]; objects outside the mask write nowhere
    c = values.shape[-1]
    where = jnp.where(targets.mask > 0, targets.ind, ho * wo)
    flat = jnp.zeros((b, ho * wo + 1, c)).at[jnp.arange(b)[:, None], where].set(values)
    return flat[:, :-1].reshape(b, ho, wo, c)

  depth = jnp.maximum(targets.dep, 1e-3)                  # metres times aug_scale
  velocity = jnp.nan_to_num(batch.boxes.velocity)         # also where the target is masked
  return {'tracking': dense(targets.tracking), 'dep_sec': dense(-jnp.log(depth)),
          'velocity': dense(velocity)}


LOSS = jax.jit(association_loss.association_loss, static_argnums=(4, 5))


def _loss(cfg, log_w, outputs, targets, batch):
  return LOSS(log_w, outputs, targets, batch, (cfg.data.input_h, cfg.data.input_w),
              cfg.data.down_ratio)


def test_oracle_heads_make_the_true_matches_certain(cfg_batch):
  cfg, batch, targets = cfg_batch
  tracked = float(targets.tracking_mask.sum())
  assert tracked >= 4, 'the batch must hold objects seen in the previous frame'
  # alpha 1 px^-2, beta and delta 0.01: between the two frames (up to 1.5 s apart) objects
  # accelerate, and the ego's own motion shifts every camera-frame depth.
  sharp = jnp.asarray([0.0, np.log(0.01), np.log(0.01), 5.0]) / association_loss.LOG_SCALE
  oracle = _oracle_outputs(cfg, targets, batch)
  good = float(_loss(cfg, sharp, oracle, targets, batch))
  assert good < 0.05, good
  wrong = {**oracle, 'tracking': jnp.zeros_like(oracle['tracking'])}
  bad = float(_loss(cfg, sharp, wrong, targets, batch))
  assert bad > 10 * good + 0.5, (good, bad)


def test_gradients_reach_the_weights_and_the_heads(cfg_batch):
  cfg, batch, targets = cfg_batch
  oracle = _oracle_outputs(cfg, targets, batch)
  noisy = {k: v + 0.5 * jax.random.normal(jax.random.PRNGKey(i), v.shape) * (v != 0)
           for i, (k, v) in enumerate(oracle.items())}
  log_w = association_loss.init_params(cfg.track)
  g_w, g_out = jax.jit(jax.grad(
      lambda w, out: association_loss.association_loss(
          w, out, targets, batch, (cfg.data.input_h, cfg.data.input_w), cfg.data.down_ratio),
      argnums=(0, 1)))(log_w, noisy)
  assert np.all(np.isfinite(g_w)) and np.all(np.asarray(g_w) != 0), g_w
  for name in ('tracking', 'dep_sec', 'velocity'):
    g = np.asarray(g_out[name])
    assert np.all(np.isfinite(g)) and np.any(g != 0), name


def test_train_forward_adds_the_term_and_track_uses_the_learned_weights(cfg_batch):
  cfg, batch, _ = cfg_batch
  task = cftrack_task.make_task(cfg)
  params, stats = task.init(jax.random.PRNGKey(0), None)
  assert association_loss.PARAMS_KEY in params
  terms = jax.jit(lambda p, s, b: task.eval_fn(p, s, b))(params, stats, batch)
  assert np.isfinite(float(terms['association'])) and float(terms['association']) > 0
  # `cftrack track` takes the weights from params['association'] and gives the network the rest.
  log_w = np.asarray(np.log([2.0, 30.0, 7.0]).tolist() + [4.0]) / association_loss.LOG_SCALE
  variables = {'params': {**params, association_loss.PARAMS_KEY: {
      'log_weights': log_w.astype(np.float32)}}, 'batch_stats': stats}
  tcfg, net_vars = track_lib.use_learned_weights(cfg, variables)
  assert (tcfg.track.alpha, tcfg.track.beta, tcfg.track.delta) == pytest.approx((2, 30, 7),
                                                                                rel=1e-5)
  assert association_loss.PARAMS_KEY not in net_vars['params']
  assert cfg.track.alpha == 1.0                            # the caller's config is untouched
  cfg_off = cfg.copy_and_resolve_references()
  cfg_off.track.learned_weights = False
  assert track_lib.use_learned_weights(cfg_off, variables)[0].track.alpha == 1.0


def test_clip_batches_train_through_the_soft_tracker(small_cfg_factory):
  """cfg.loss.clip_frames = 3: the pipeline makes clips of consecutive frames with one
  augmentation each, and the train step's association term is the clip loss, whose gradients
  reach the learned weights and the displacement head."""
  cfg = small_cfg_factory()
  cfg.batch_size = 2
  cfg.loss.association = 1.0
  cfg.loss.clip_frames = 3
  cfg.loss.remat = True               # the network frame by frame (test_per_frame_...)
  it = pipeline.make_train_iterator(cfg, cfg.cache_dir, split='all', shard_index=0,
                                    shard_count=1, seed=0)
  batch = jax.tree.map(jnp.asarray, next(iter(it)))
  assert batch.aug_scale.shape == (2, 3) and batch.frame.image.shape[:2] == (2, 3)
  dt = np.diff(np.asarray(batch.frame.timestamp), axis=1)
  assert ((dt > 0.3) & (dt < 0.7)).all()                          # consecutive key frames
  np.testing.assert_allclose(np.asarray(batch.pre_dt)[:, 1:], dt, atol=1e-5)
  trans = np.asarray(batch.frame.trans_input)
  np.testing.assert_array_equal(trans, np.repeat(trans[:, :1], 3, axis=1))   # one affine
  # Frame t's previous boxes are frame t - 1's boxes.
  np.testing.assert_array_equal(np.asarray(batch.pre_boxes.track_id)[:, 1:],
                                np.asarray(batch.boxes.track_id)[:, :-1])
  task = cftrack_task.make_task(cfg)
  params, stats = task.init(jax.random.PRNGKey(0), None)
  # One compilation for the terms and the gradients (the train step's own value_and_grad).
  loss_and_grad = jax.jit(jax.value_and_grad(
      lambda p: task.loss_fn(p, stats, batch, jax.random.PRNGKey(1)), has_aux=True))
  (_, (terms, _)), grads = loss_and_grad(params)
  assert np.isfinite(float(terms['association'])) and float(terms['association']) > 0
  g = np.asarray(grads[association_loss.PARAMS_KEY]['log_weights'])
  assert np.isfinite(g).all() and np.abs(g[:2]).max() > 0
  head = [np.abs(np.asarray(x)).max() for path, x in
          jax.tree_util.tree_leaves_with_path(grads) if 'tracking' in jax.tree_util.keystr(path)]
  assert head and max(head) > 0


class _TinyNet(nn.Module):
  """A conv, BatchNorm and a head: CFTrackNet's calling convention in miniature."""

  @nn.compact
  def __call__(self, image, scale, fusion_boxes=None, train=False):
    x = nn.Conv(4, (3, 3))(image)
    x = nn.BatchNorm(use_running_average=not train, momentum=0.9)(x)
    return {'hm': nn.Dense(2)(jax.nn.relu(x)) * scale[:, None, None, None] + fusion_boxes}


def _tiny_case(b: int, t: int):
  """(_TinyNet, its variables, (image, scale, boxes)) of B clips of T random frames [B*T,...]."""
  rng = np.random.default_rng(0)
  image = jnp.asarray(rng.normal(size=(b * t, 6, 6, 3)), jnp.float32)
  scale = jnp.asarray(rng.uniform(0.5, 2.0, size=(b * t,)), jnp.float32)
  boxes = jnp.asarray(rng.normal(size=(b * t, 1, 1, 2)), jnp.float32)
  net = _TinyNet()
  return net, net.init(jax.random.PRNGKey(0), image, scale, boxes), (image, scale, boxes)


def test_per_frame_network_is_each_frames_own_pass():
  """cftrack_task.per_frame (cfg.loss.remat): outputs, BatchNorm statistics and gradients are
  those of the network applied to each frame's B images alone, reassembled clip-major."""
  b, t = 2, 3
  net, variables, (image, scale, boxes) = _tiny_case(b, t)

  def reference(params):
    outs, stats = [], []
    for f in range(t):
      frame = np.arange(b) * t + f                                     # clip-major
      out, upd = net.apply({**variables, 'params': params}, image[frame], scale[frame],
                           fusion_boxes=boxes[frame], train=True, mutable=['batch_stats'])
      outs.append(out['hm'])
      stats.append(upd['batch_stats'])
    hm = jnp.stack(outs, 1).reshape((b * t,) + outs[0].shape[1:])
    return hm, jax.tree.map(lambda *x: sum(x) / t, *stats)

  def ours(params):
    out, stats = cftrack_task.per_frame(net, {**variables, 'params': params}, (image, scale),
                                        boxes, t)
    return out['hm'], stats

  (hm, stats), (want_hm, want_stats) = jax.jit(ours)(variables['params']), reference(
      variables['params'])
  np.testing.assert_allclose(np.asarray(hm), np.asarray(want_hm), rtol=1e-5, atol=1e-6)
  jax.tree.map(lambda a, w: np.testing.assert_allclose(np.asarray(a), np.asarray(w), rtol=1e-5,
                                                       atol=1e-7), stats, want_stats)
  loss = lambda f: lambda p: jnp.sum(jnp.sin(f(p)[0]))
  g, want_g = jax.jit(jax.grad(loss(ours)))(variables['params']), jax.grad(loss(reference))(
      variables['params'])
  # (atol: the conv bias, which BatchNorm cancels, has a true gradient of 0, here ~1e-6 of
  # rounding)
  jax.tree.map(lambda a, w: np.testing.assert_allclose(np.asarray(a), np.asarray(w), rtol=1e-4,
                                                       atol=1e-4), g, want_g)
  assert max(float(np.abs(np.asarray(x)).max()) for x in jax.tree.leaves(g)) > 1e-2


def _per_frame_sharded_equals_unsharded():
  """Run by the next test in a process with 2 host devices: per_frame's value and gradient on
  inputs sharded over a 1-D 'data' mesh (cftrack_jax/training/sharding.py's layout: the B*T leading
  axis) equal the unsharded ones, and the outputs stay sharded over the batch."""
  from jax.sharding import Mesh  # pylint: disable=g-import-not-at-top
  from jax.sharding import NamedSharding
  from jax.sharding import PartitionSpec
  assert jax.device_count() == 2
  b, t = 4, 3
  net, variables, (image, scale, boxes) = _tiny_case(b, t)

  def loss(params, image, scale, boxes):
    out, _ = cftrack_task.per_frame(net, {**variables, 'params': params}, (image, scale), boxes,
                                    t)
    return jnp.sum(jnp.sin(out['hm'])), out['hm']

  step = jax.jit(jax.value_and_grad(loss, has_aux=True))
  (_, hm), g = step(variables['params'], image, scale, boxes)
  mesh = Mesh(np.asarray(jax.devices()), ('data',))
  shard = lambda x: jax.device_put(x, NamedSharding(mesh, PartitionSpec('data')))
  (_, hm_s), g_s = step(variables['params'], shard(image), shard(scale), shard(boxes))
  assert hm_s.sharding.spec == PartitionSpec('data'), hm_s.sharding
  np.testing.assert_allclose(np.asarray(hm_s), np.asarray(hm), rtol=1e-5, atol=1e-6)
  jax.tree.map(lambda a, w: np.testing.assert_allclose(np.asarray(a), np.asarray(w), rtol=1e-4,
                                                       atol=1e-4), g_s, g)


def test_per_frame_network_shards_over_the_batch():
  root = str(pathlib.Path(__file__).resolve().parents[2])
  env = {**os.environ, 'XLA_FLAGS': '--xla_force_host_platform_device_count=2',
         'PYTHONPATH': root}
  code = ('from tests.tracking.test_association_loss import '
          '_per_frame_sharded_equals_unsharded as f; '
          'f(); print("ok")')
  done = subprocess.run([sys.executable, '-c', code], cwd=root, env=env, capture_output=True,
                        text=True, timeout=300, check=False)
  assert done.returncode == 0 and done.stdout.strip().endswith('ok'), done.stderr[-3000:]
