"""Model benchmarks: forward time per frame, and the in-graph frustum fusion vs the reference loop.

* forward_<config>_<node>_ms: jitted CFTrackNet inference (fusion from the heads' top-K included)
  per frame, at the config's resolution and batch 1, for node 'dcn' and 'conv'.
* fusion: K = 100 objects on the 112x200 map. The reference is CenterFusion's per-object NumPy
  loop (get_dist_thresh + pc_dep_to_hm, benchmarks/reference.py), frame by frame; ours is
  `fusion.paint_pc_hm` vmapped over a batch of 16 frames, jitted, per frame amortised. Both get
  the same objects (the parity top-K boxes of random head outputs) and must paint identical maps.
  fusion_speedup = reference time / our time.

  cftrack bench model [--quick] [--json FILE]
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import reference
from benchmarks import suite
from cftrack_jax.configs import paper_nuscenes
from cftrack_jax.configs import synthetic_small
from cftrack_jax.model import fusion
from cftrack_jax.model import network


def bench_forward(config, reps: int, seed: int = 0) -> float:
  """ms per frame of the jitted inference forward (batch 1) at the config's resolution."""
  variables = network.init_variables(config, jax.random.key(seed))
  inputs = network.dummy_inputs(config, 1)
  rng = np.random.default_rng(seed)
  inputs['image'] = jnp.asarray(rng.integers(0, 256, inputs['image'].shape), jnp.uint8)
  inputs['pre_image'] = jnp.asarray(rng.integers(0, 256, inputs['image'].shape), jnp.uint8)
  forward = jax.jit(lambda v, x: network.CFTrackNet(config).apply(v, **x))
  return suite.median_ms(lambda: forward(variables, inputs), reps)


def fusion_inputs(batch: int, k: int, seed: int = 0):
  """Random pillar maps and the K parity top-K objects of random head outputs, per frame."""
  ref = reference
  rng = np.random.default_rng(seed)
  pcs = np.stack([ref.random_pc_dep(rng) for _ in range(batch)])
  outs = [ref.random_outputs(rng, pc) for pc in pcs]
  cfg = ref.make_config(parity=True, k=k)
  objects = jax.jit(jax.vmap(
      lambda o: fusion.predicted_objects(o, jnp.asarray(ref.CALIB), jnp.asarray(ref.TRANS_OUT), k,
                                         cfg.fusion)))
  stacked = {name: jnp.asarray(np.stack([o[name] for o in outs])) for name in outs[0]}
  bbox, dep, thresh, valid = (np.asarray(a) for a in objects(stacked))
  return pcs, bbox, dep, thresh, valid


def bench_fusion(batch: int = 16, k: int = 100, reps: int = 10, seed: int = 0) -> dict:
  """Our jitted fusion (vmapped over `batch` frames) vs the reference loop, ms per frame.

  Both timings are medians over `reps` runs (ours) or 3 runs (the reference, ~30 ms each).
  """
  ref = reference
  pcs, bbox, dep, thresh, valid = fusion_inputs(batch, k, seed)
  paint = jax.jit(jax.vmap(functools.partial(fusion.paint_pc_hm, max_pc_dist=60.0)))
  args = tuple(jnp.asarray(a) for a in (pcs, bbox, dep, thresh, valid))
  ours_s = suite.median_ms(lambda: paint(*args), reps) / 1e3 / batch

  def reference_frame(i):
    pc = np.ascontiguousarray(pcs[i].transpose(2, 0, 1))
    pc_hm = np.zeros_like(pc)
    for j in range(k):   # the reference's per-object loop (thresholds precomputed, as ours)
      ref.ref_pc_dep_to_hm(pc_hm, pc, dep[i, j], bbox[i, j], thresh[i, j], 60.0)
    return pc_hm.transpose(1, 2, 0)

  ref_times = []
  for _ in range(3):
    t = time.perf_counter()
    want = np.stack([reference_frame(i) for i in range(batch)])
    ref_times.append(time.perf_counter() - t)
  ref_s = float(np.median(ref_times)) / batch
  got = np.asarray(paint(*args))
  runs = jax.vmap(fusion.vertical_runs)(jnp.asarray(pcs[..., 0]))[2][:, -1]
  return {
      'fusion_reference_ms_per_frame': 1e3 * ref_s,
      'fusion_ms_per_frame': 1e3 * ours_s,
      'fusion_speedup': ref_s / ours_s,
      'fusion_identical': bool(np.array_equal(got, want)),
      'fusion_batch': batch,
      'fusion_k': k,
      'fusion_max_runs_per_frame': int(runs.max()),   # vs fusion.RUN_BLOCK per loop step
      'fusion_nonzero_px_per_frame': float((pcs[..., 0] != 0).sum((1, 2)).mean()),
  }


def bench_model(configs=('paper_nuscenes', 'synthetic_small'), nodes=('dcn', 'conv'),
                paper_reps: int = 2, small_reps: int = 5, fusion_batch: int = 16,
                fusion_k: int = 100) -> dict:
  """All model figures as a flat dict (ms per frame, speedups; see the module docstring)."""
  getters = {'paper_nuscenes': paper_nuscenes.get_config,
             'synthetic_small': synthetic_small.get_config}
  res = {'device': jax.devices()[0].device_kind}
  for name in configs:
    for node in nodes:
      cfg = getters[name]()
      cfg.model.node = node
      reps = paper_reps if name == 'paper_nuscenes' else small_reps
      res[f'forward_{name}_{node}_ms'] = bench_forward(cfg, reps)
      res[f'forward_{name}_{node}_input'] = f'{cfg.data.input_w}x{cfg.data.input_h}'
  cfg = getters[configs[0]]()
  res['params_' + configs[0]] = network.count_params(network.variable_shapes(cfg)['params'])
  res.update(bench_fusion(fusion_batch, fusion_k))
  return res
