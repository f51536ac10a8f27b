"""The CFTrack network, targets and losses as a `training.trainer.Task`.

One training step is, inside one jit:
  Batch (host: augmented images, radar pillar map, GT boxes of this and the previous frame)
    -> targets.make_train_inputs: pre_hm (with CenterTrack's disturbance) and the Targets
    -> CFTrackNet.apply (GT-driven frustum fusion, BatchNorm in training mode)
    -> losses.total_loss (+ the association loss, cfg.loss.association > 0) -> gradients -> optax.

With cfg.loss.clip_frames = T >= 2 a batch holds B clips of T consecutive frames (pipeline
clips, leaves [B,T,...]): the network and its losses run on the B*T frames, and the association
term is the clip loss through the soft tracker over each clip (association_loss.clip_loss)
instead of the frame-pair loss. cfg.loss.remat = True runs the network in training one frame
of the clips at a time, each under jax.checkpoint (`per_frame`): the backward pass holds one
frame's activations (B images) instead of all B*T frames', for one more forward pass.

What the data's fixed sizes cut is counted on the host, per batch (`lost_notes`, Task.counts):
'lost_radar_points' beyond cfg.data.max_pc and 'lost_boxes' beyond cfg.data.max_objs, logged in
metrics.jsonl per log interval and warned about when not 0 (cftrack_jax/training/trainer.py,
'Counts').
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cftrack_jax.data import cache
from cftrack_jax.data import pipeline
from cftrack_jax.data import targets as targets_lib
from cftrack_jax.model import losses
from cftrack_jax.model import network
from cftrack_jax.tracking import association_loss
from cftrack_jax.tracking import camera
from cftrack_jax.training import trainer

VAL_BATCHES = 4   # validation batches (deterministic, no augmentation) per evaluation


def _assoc_weight(config) -> float:
  return float(config.loss.get('association', 0.0))


def forward(config, variables, batch, rng, train: bool):
  """(total loss, terms, new batch_stats) of a batch. batch: types.Batch with leading B (or
  [B,T] clips, module docstring)."""
  params = dict(variables['params'])
  learned = params.pop(association_loss.PARAMS_KEY, None)
  variables = {**variables, 'params': params}
  clips = batch
  if batch.aug_scale.ndim == 2:                                  # [B,T] clips -> B*T frames
    batch = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), batch)
  pre_hm, targets = targets_lib.make_train_inputs(batch, rng, config)
  f = batch.frame
  net = network.CFTrackNet(config)
  kwargs = dict(fusion_boxes=batch.boxes, train=train)
  args = (f.image, f.pre_image, pre_hm, f.pc_dep, f.calib, f.trans_output)
  if train and clips is not batch and config.loss.get('remat', False):
    outputs, new_stats = per_frame(net, variables, args, batch.boxes,
                                   clips.aug_scale.shape[1])
  elif train:
    outputs, updates = net.apply(variables, *args, mutable=['batch_stats'], **kwargs)
    new_stats = updates['batch_stats']
  else:
    outputs = net.apply(variables, *args, **kwargs)
    new_stats = variables.get('batch_stats', {})
  total, terms = losses.total_loss(outputs, targets, config.loss)
  if learned is not None:
    missing = {'tracking', 'velocity'} - set(outputs)
    if missing:
      raise ValueError(f'config.loss.association={_assoc_weight(config)} needs the heads '
                       f'{sorted(missing)}, which this model does not output')
    d = config.data
    if clips is not batch:
      terms['association'] = association_loss.clip_loss(
          learned['log_weights'], outputs, targets, clips, (d.input_h, d.input_w),
          d.down_ratio, camera.TrackConfig.from_config(config.track))
    else:
      terms['association'] = association_loss.association_loss(
          learned['log_weights'], outputs, targets, batch, (d.input_h, d.input_w),
          d.down_ratio)
    total = total + _assoc_weight(config) * terms['association']
  return total, terms, new_stats


def per_frame(net, variables, args, boxes, num_frames: int):
  """The network in training mode on B clips of T frames, one frame at a time.

  args: CFTrackNet's inputs and boxes its fusion_boxes, leaves [B*T,...] (clip-major). Each
  frame's B images are one BatchNorm batch (as each device's images are in CenterTrack's
  multi-GPU training) and one `jax.checkpoint`-ed step of a lax.map, so the backward pass
  recomputes a frame's activations instead of storing all T frames'. The new batch_stats are
  the mean of the T frames' (one running-average update with their mean statistics). Returns
  (outputs with leaves [B*T,...], new batch_stats).
  """
  per_t = lambda x: jnp.swapaxes(x.reshape((-1, num_frames) + x.shape[1:]), 0, 1)  # [T,B,...]
  back = lambda x: jnp.swapaxes(x, 0, 1).reshape((-1,) + x.shape[2:])             # [B*T,...]

  @jax.checkpoint
  def one(xs):
    frame_args, frame_boxes = xs
    out, upd = net.apply(variables, *frame_args, fusion_boxes=frame_boxes, train=True,
                         mutable=['batch_stats'])
    return out, upd['batch_stats']

  outputs, stats = jax.lax.map(one, jax.tree.map(per_t, (tuple(args), boxes)))
  return jax.tree.map(back, outputs), jax.tree.map(lambda x: jnp.mean(x, 0), stats)


def with_association_params(config, params: dict) -> dict:
  """params plus the learned association weights at their init when config.loss.association
  > 0 (the parameters the task trains beside the network's)."""
  if not _assoc_weight(config):
    return params
  return {**params, association_loss.PARAMS_KEY: {
      'log_weights': association_loss.init_params(config.track)}}


# What each lost count of the pipeline (pipeline.LOST) means for training.
_LOST_WHAT = {
    'radar_points': 'radar points beyond cfg.data.{key}={value} per frame (the farthest), not '
                    'in the pillar map',
    'boxes': 'ground-truth boxes beyond cfg.data.{key}={value} per image, not trained on'}


def lost_notes(data_cfg) -> dict[str, str]:
  """Task.counts of the CFTrack pipeline: {'lost_radar_points' | 'lost_boxes': what it counts
  and the cfg.data key to raise} (pipeline.TrainIterator.counts)."""
  out = {}
  for name, (_, key) in pipeline.LOST.items():
    what = _LOST_WHAT[name].format(key=key, value=data_cfg[key])
    out[pipeline.COUNT_PREFIX + name] = f'{what}: raise cfg.data.{key}'
  return out


def make_task(config) -> trainer.Task:
  """The Task that `cftrack train` runs for a CFTrack config."""

  def init(rng, example):
    variables = network.init_variables(config, rng, batch=1)
    del example
    return with_association_params(config, variables['params']), variables.get('batch_stats', {})

  def loss_fn(params, batch_stats, batch, rng, train=True):
    total, terms, new_stats = forward(
        config, {'params': params, 'batch_stats': batch_stats}, batch, rng, train)
    return total, (terms, new_stats)

  def eval_fn(params, batch_stats, batch):
    total, terms, _ = forward(config, {'params': params, 'batch_stats': batch_stats}, batch,
                              jax.random.PRNGKey(0), train=False)
    return {'loss': total, **{k: jnp.asarray(v) for k, v in terms.items()}}

  def make_train_iter(cfg, shard_index, shard_count, seed):
    return pipeline.make_train_iterator(cfg, cache.ensure_cache(cfg), seed=seed,
                                        shard_index=shard_index, shard_count=shard_count)

  def make_val_batches(cfg):
    it = pipeline.make_train_iterator(cfg, cache.ensure_cache(cfg, progress=False),
                                      split=cfg.data.val_split, train=False, num_epochs=1,
                                      shard_index=jax.process_index(),
                                      shard_count=jax.process_count())
    batches = []
    for b in it:
      batches.append(b)
      if len(batches) == VAL_BATCHES:
        break
    return batches

  steps_per_epoch = None
  if not config.total_steps:  # an epoch-based schedule (the paper's 60 epochs)
    seqs = pipeline.cached_sequences(cache.ensure_cache(config), config.data.train_split,
                                     config.data.cameras, config.data)
    steps_per_epoch = sum(len(s['frames']) for s in seqs) // config.batch_size
  return trainer.Task(init=init, loss_fn=loss_fn, eval_fn=eval_fn,
                      make_train_iter=make_train_iter, make_val_batches=make_val_batches,
                      steps_per_epoch=steps_per_epoch, counts=lost_notes(config.data))


def main(argv, debug: bool = False) -> int:
  """`cftrack train`: argv, the arguments after the subcommand or the flags cli parsed (see
  trainer.main); debug: raise errors instead of printing."""
  return trainer.main(argv, make_task, debug)
