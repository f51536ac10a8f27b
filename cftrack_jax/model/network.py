"""CFTrackNet: CenterFusion's radar-camera detector with CenterTrack's tracking inputs.

    image, pre_image (uint8 BGR) -> normalise -> DLA-34 (+ pre_img / pre_hm stems) -> DLAUp/IDAUp
      -> features [B,Ho,Wo,channels[2]] -> primary heads (hm, reg, wh, tracking, dep, rot, dim,
         amodel_offset)
      -> frustum fusion with pc_dep (GT boxes in training, the primary heads' top-K at inference)
         -> pc_hm [B,Ho,Wo,3] (zeros with config.fusion.radar = False: the camera-only ablation)
      -> secondary heads on concat(features, pc_hm) (dep_sec, rot_sec, velocity, nuscenes_att)

All outputs are raw (no sigmoid), [B,Ho,Wo,C] float32, plus 'pc_hm'. No gradient flows through
pc_hm (it is painted from the radar map).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from cftrack_jax.core import types
from cftrack_jax.model import dla
from cftrack_jax.model import fusion
from cftrack_jax.model import heads

# CenterNet's BGR image statistics (docs/reference.md §1.3).
MEAN_BGR = np.array([0.40789654, 0.44719302, 0.47026115], np.float32)
STD_BGR = np.array([0.28863828, 0.27408164, 0.27809835], np.float32)


def normalize_image(image: jax.Array) -> jax.Array:
  """[...,3] uint8 BGR -> float32 (x/255 - mean) / std."""
  return (image.astype(jnp.float32) / 255.0 - MEAN_BGR) / STD_BGR


class CFTrackNet(nn.Module):
  """The full network; `config` is the experiment's ConfigDict (model, data, fusion, decode)."""
  config: ml_collections.ConfigDict

  @nn.compact
  def __call__(self, image, pre_image, pre_hm, pc_dep, calib, trans_output,
               fusion_boxes: types.Boxes | None = None, train: bool = False):
    """Forward pass.

    Args:
      image, pre_image: [B,H,W,3] uint8 BGR at input resolution (pre_image unused unless
        config.model.pre_img). pre_hm: [B,H,W,1] f32 previous-detection heatmap (unused unless
        config.model.pre_hm). pc_dep: [B,Ho,Wo,3] pillar map. calib: [B,3,4] full-res.
      trans_output: [B,2,3] full-res -> output map.
      fusion_boxes: batched GT Boxes (full-res) for the training-time fusion; None = inference,
        fusion from the primary heads' top-K.
      train: BatchNorm in training mode (batch statistics, updates 'batch_stats').
    Returns:
      {head: [B,Ho,Wo,C]} raw outputs of all heads and 'pc_hm' [B,Ho,Wo,3].
    """
    m = self.config.model
    dtype = jnp.dtype(m.dtype)
    x = normalize_image(image).astype(dtype)
    pre = normalize_image(pre_image).astype(dtype) if m.pre_img else None
    phm = pre_hm.astype(dtype) if m.pre_hm else None
    feats = dla.DLASeg(tuple(m.levels), tuple(m.channels), m.node, m.pre_img, m.pre_hm, dtype,
                       name='backbone')(x, pre, phm, train)
    dep_prior = float(m.get('dep_prior', 0.0))
    out = heads.Heads(heads.primary_head_channels(self.config.data.num_classes), m.head_conv, 1,
                      dtype, dep_prior, name='primary')(feats)
    if not self.config.fusion.get('radar', True):   # the camera-only ablation
      pc_hm = jnp.zeros(feats.shape[:3] + (3,), jnp.float32)
    elif fusion_boxes is not None:
      pc_hm = fusion.fusion_pc_hm(pc_dep, calib, trans_output, self.config, boxes=fusion_boxes)
    else:
      pc_hm = fusion.fusion_pc_hm(pc_dep, calib, trans_output, self.config, outputs=out)
    fused = jnp.concatenate([feats, pc_hm.astype(dtype)], axis=-1)
    out.update(heads.Heads(heads.SECONDARY_HEAD_CHANNELS, m.sec_head_conv, m.num_sec_head_convs,
                           dtype, dep_prior, name='secondary')(fused))
    out['pc_hm'] = pc_hm
    return out


def dummy_inputs(config, batch: int = 1) -> dict:
  """Zero inputs of the config's shapes (for init, eval_shape and benchmarks)."""
  d = config.data
  h, w = d.input_h, d.input_w
  ho, wo = h // d.down_ratio, w // d.down_ratio
  trans = np.array([[1.0 / d.down_ratio, 0, 0], [0, 1.0 / d.down_ratio, 0]], np.float32)
  calib = np.array([[w, 0, w / 2, 0], [0, w, h / 2, 0], [0, 0, 1, 0]], np.float32)
  return dict(
      image=jnp.zeros((batch, h, w, 3), jnp.uint8),
      pre_image=jnp.zeros((batch, h, w, 3), jnp.uint8),
      pre_hm=jnp.zeros((batch, h, w, 1), jnp.float32),
      pc_dep=jnp.zeros((batch, ho, wo, 3), jnp.float32),
      calib=jnp.asarray(np.broadcast_to(calib, (batch, 3, 4))),
      trans_output=jnp.asarray(np.broadcast_to(trans, (batch, 2, 3))))


def init_variables(config, rng: jax.Array, batch: int = 1) -> dict:
  """{'params', 'batch_stats'} of CFTrackNet(config), initialised on dummy inputs.

  The draws use an 'rbg' key derived from `rng` (deterministic for a given rng and backend):
  with threefry keys XLA compiles one threefry kernel per parameter tensor, minutes on a CPU.
  """
  inputs = dummy_inputs(config, batch)

  def init(rng):
    rbg = jax.random.wrap_key_data(jax.random.bits(rng, (4,), jnp.uint32), impl='rbg')
    return CFTrackNet(config).init(rbg, **inputs)

  return jax.jit(init)(rng)


def variable_shapes(config) -> dict:
  """The variables' ShapeDtypeStructs, without running the network (jax.eval_shape)."""
  return jax.eval_shape(lambda r: init_variables(config, r), jax.random.key(0))


def count_params(params) -> int:
  """Number of scalars in a parameter pytree (arrays or ShapeDtypeStructs)."""
  return int(sum(np.prod(p.shape) for p in jax.tree.leaves(params)))
