"""The network as a tracker's `detect_fn`: forward (prediction-driven fusion) -> decode.

    detect = make_detect_fn(config)
    state, outputs = tracker.track_scenes_jit(detect, variables, scenes, track_cfg, mode)

`detect(variables, frame, pre_hm, pre_image, extra)` runs CFTrackNet on one frame (batch of one
inside the scan; `vmap` over scenes and cameras batches it), with the frustum fusion driven by
the primary heads' top-K, and decodes the top-K detections (secondary depth and rotation, amodal
centre decoded as config.decode.amodal_origin says, camera-frame 3D boxes), and returns them
with the number of peaks above config.track.track_thresh that the K slots could not hold
(decode.beyond_k; tracking.Lost.detections). `extra` is unused (the ground-truth detector's
slot).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cftrack_jax.core import types
from cftrack_jax.model import decode
from cftrack_jax.model import network


def make_detect_fn(config):
  """A detect_fn for tracking.track_scene(s); build it once per config (it is a static arg)."""
  net = network.CFTrackNet(config)
  k = int(config.decode.K)
  velocity_mode = config.decode.velocity_mode
  amodal_origin = config.decode.get('amodal_origin', 'bbox')
  thresh = float(config.track.get('track_thresh', 0.1))

  def detect(variables, frame: types.Frame, pre_hm, pre_image, extra
             ) -> tuple[types.Detections, jax.Array]:
    del extra
    add = lambda x: x[None]
    outputs = net.apply(variables, add(frame.image), add(pre_image), add(pre_hm),
                        add(frame.pc_dep), add(frame.calib), add(frame.trans_output))
    one = {name: out[0] for name, out in outputs.items() if name != 'pc_hm'}
    return (decode.decode(one, frame, k, velocity_mode, amodal_origin),
            decode.beyond_k(one['hm'], k, thresh))

  return detect


def forward_only(config):
  """A jitted forward of the network alone on a batch of frames (the benchmarks' network share).

  Returns f(variables, frames [B,...], pre_hm [B,H,W,1]) -> outputs dict.
  """
  net = network.CFTrackNet(config)

  @jax.jit
  def forward(variables, frames: types.Frame, pre_hm):
    return net.apply(variables, frames.image, frames.pre_image, pre_hm, frames.pc_dep,
                     frames.calib, frames.trans_output)

  return forward


def zero_pre_hm(frames: types.Frame) -> jax.Array:
  """[...,H,W,1] zeros matching frames.image."""
  return jnp.zeros(frames.image.shape[:-1] + (1,), jnp.float32)
