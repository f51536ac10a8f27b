"""`cftrack bench clip`: the cost of the clip loss through the soft tracker, against the hard scan.

Figures (flat, docs/design.md §12), for each clip length T in `lengths`, on `clips` clips of
perturbed ground truth of benchmarks/track.py's synthetic scene (48 objects, K = 56 detection
slots, M = 128 track slots; the association study's noise):

* clip_T{T}_grad_ms: one value-and-gradient of soft_tracking's clip loss over the clips (the
  step of `cftrack study clip-association`, with respect to alpha, beta, delta, u);
* clip_T{T}_hard_ms: the hard tracker's scan (camera.track_scene, vmapped) over the same
  frames: the reference the soft tracker's cost is read against; clip_T{T}_speedup = hard /
  soft (below 1: what the gradient costs);
* clip_T{T}_temp_mb: XLA's temporary memory of the compiled gradient (memory_analysis; -1
  where the backend does not report it), which grows with T: the scan keeps every frame's
  residuals for the backward pass.
Times are medians over `repeats` runs after a warm-up (compilation excluded).

With `train_lengths`, the whole train step of cftrack_jax/configs/synthetic_small.py with the
network (benchmarks/train.py's figures, `train_clip{T}_*`): `train_batch_clips` clips of T frames
with the clip loss (cfg.loss.clip_frames = T), against `train_pair{T}_*`, the frame-pair loss on
batches of as many frames (clips * T), so that the two see the same number of images per step;
and `train_clip{T}_remat_*`, the clip step with the network run frame by frame under
jax.checkpoint (cfg.loss.remat, cftrack_task.per_frame): its XLA temporaries against the clip
step's are the memory that rematerialisation saves, its step time what it costs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from benchmarks import suite
from benchmarks import track as bench_track
from benchmarks import train as bench_train
from cftrack_jax.configs import synthetic_small
from cftrack_jax.detections import gt
from cftrack_jax.tracking import camera
from cftrack_jax.tracking import soft as soft_tracking

NOISE = dict(center_px=8.0, depth_m=1.5, velocity_mps=0.5, drop=0.1, fp=1.0, seed=0)


def _clips(lengths, clips: int):
  """One synthetic scene of clips * max(lengths) frames cut into `clips` sequences of each
  length: {T: (Scene [clips, T], Detections, instances)}."""
  t_max = max(lengths)
  scene = bench_track.synthetic_scene(frames=clips * t_max, input_hw=(64, 112))
  noise = gt.Noise.create(**NOISE)
  label = jax.jit(jax.vmap(lambda f, e: gt.detect_labelled(noise, f, None, None, e)))
  dets, inst, _ = label(scene.frames, scene.extra)
  out = {}
  for t in lengths:
    cut = lambda x, t=t: x[:clips * t_max].reshape((clips, t_max) + x.shape[1:])[:, :t]
    clip_scene = camera.Scene(frames=jax.tree.map(cut, scene.frames),
                                extra=jax.tree.map(cut, scene.extra),
                                id_base=jnp.zeros((clips,), jnp.int32))
    out[t] = (clip_scene, jax.tree.map(cut, dets), cut(inst))
  return out, noise


def bench_clip_train(lengths=(2, 4, 8), clips: int = 2, steps: int = 3) -> dict:
  """The network train step on clips against frame pairs (module docstring)."""
  out = {'train_batch_clips': clips}
  for t in lengths:
    for name, clip_frames, batch, remat in ((f'train_clip{t}', t, clips, False),
                                            (f'train_clip{t}_remat', t, clips, True),
                                            (f'train_pair{t}', 0, clips * t, False)):
      cfg = bench_train.prepare(synthetic_small.get_config(), 4, max(lengths) + 4)
      cfg.loss.association = 1.0
      cfg.loss.clip_frames = clip_frames
      cfg.loss.remat = remat
      cfg.batch_size = batch
      figures = bench_train.bench_config(cfg, name, steps)
      out.update({k: v for k, v in figures.items()
                  if k.endswith(('_step_ms', '_temp_mib', '_compile_s', '_loss_finite'))})
    out[f'train_clip{t}_vs_pair_speedup'] = (out[f'train_pair{t}_step_ms']
                                             / out[f'train_clip{t}_step_ms'])
  return out


def bench_clip(lengths=(2, 4, 8), clips: int = 8, repeats: int = 5,
               train_lengths=(2, 4, 8)) -> dict:
  """The figures of the module docstring."""
  cfg = camera.TrackConfig.from_config({}, num_slots=128)
  theta = jnp.log(jnp.asarray([3e-3, 0.1, 1.0, 20.0], jnp.float32))
  data, noise = _clips(lengths, clips)
  figures = {'clip_clips': clips}
  for t, (scene, dets, inst) in data.items():
    reset = soft_tracking.clip_resets(t, t)

    def loss(th, scene=scene, dets=dets, inst=inst, reset=reset):
      e = jnp.exp(th)
      sw = soft_tracking.SoftWeights(alpha=e[0], beta=e[1], delta=e[2], unmatched_cost=e[3],
                                     temperature=jnp.float32(1.0))
      run = lambda f, d, i: soft_tracking.track_clips(sw, f, d, i, reset, cfg)[1]
      return soft_tracking.clip_loss(jax.vmap(run)(scene.frames, dets, inst))

    grad = jax.jit(jax.value_and_grad(loss)).lower(theta).compile()
    hard = jax.jit(jax.vmap(lambda s: camera.track_scene(gt.detect, noise, s, cfg)[1]))
    figures[f'clip_T{t}_grad_ms'] = suite.median_ms(lambda: grad(theta), repeats)
    figures[f'clip_T{t}_hard_ms'] = suite.median_ms(lambda: hard(scene), repeats)
    figures[f'clip_T{t}_speedup'] = figures[f'clip_T{t}_hard_ms'] / figures[f'clip_T{t}_grad_ms']
    mem = grad.memory_analysis()
    figures[f'clip_T{t}_temp_mb'] = (float(mem.temp_size_in_bytes) / 2**20
                                     if mem is not None else -1.0)
  if train_lengths:
    figures.update(bench_clip_train(train_lengths))
  return figures


__all__ = ['bench_clip']
