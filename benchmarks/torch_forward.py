"""`cftrack bench forward_vs_torch`: our jitted forward against PyTorch CenterFusion, same weights.

The reference is benchmarks/torch_centerfusion.py (CenterFusion's / CenterTrack's DLASeg in
plain PyTorch; DCNv2's sampling by the exact row gather, `sample_rows`: its grid_sample option
is ~15% faster at 800x448 but rounds the positions) in the `cftrack` layout (every module
CFTrackNet has), randomised, saved as a .pth, read with `torch_file.load` and converted by
`import_weights.convert`: both networks hold the same weights. Per neck node ('dcn', 'conv'), at
`input_wh` (800x448, the paper's) and batch 1, on the same CPU:

* forward_vs_torch_<node>_ms: jitted CFTrackNet inference (uint8 BGR in, normalisation, the
  in-graph frustum fusion from the heads' top-K and the secondary heads included), median of
  `reps` after a warm-up (compilation excluded, reported as _compile_s);
* forward_vs_torch_<node>_torch_ms: the torch model's forward under torch.no_grad() in eval
  mode (normalised float input, the secondary heads on our pc_hm, which torch is given and does
  not compute), `torch_reps` after a warm-up, torch.set_num_threads(machine cores);
  _torch_1thread_ms the same with one thread. On a machine shared with other jobs, torch's
  OpenMP threads spin at their barriers and `cores` threads can be ~10x slower than one;
* forward_vs_torch_<node>_speedup = torch time / our time, torch's time being the faster of
  the two thread settings (_torch_best_threads says which): the reference at its best here;
* forward_vs_torch_<node>_max_rel_err: max over heads of max|ours - torch| / max|torch| on that
  input (the parity the times are for).

Without torch it returns forward_vs_torch_skipped with the reason (`make parity` installs the
CPU wheel). torch is imported only here and in torch_centerfusion.

  cftrack bench forward_vs_torch [--quick] [--json FILE]
"""

from __future__ import annotations

import os
import pathlib
import tempfile
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import suite
from cftrack_jax.configs import paper_nuscenes
from cftrack_jax.interop import import_weights
from cftrack_jax.interop import torch_file
from cftrack_jax.model import network

PREFIX = 'forward_vs_torch'


def _config(node: str, input_wh: tuple[int, int]):
  """cftrack_jax/configs/paper_nuscenes.py at input_wh (full-res image = the input, as
  dummy_inputs' calib)."""
  cfg = paper_nuscenes.get_config()
  cfg.data.input_w, cfg.data.input_h = input_wh
  cfg.data.image_w, cfg.data.image_h = input_wh
  cfg.model.node = node
  cfg.model.pre_img = cfg.model.pre_hm = True
  return cfg


def random_inputs(cfg, seed: int, radar_fraction: float = 0.2, max_depth: float = 60.0,
                  pre_hm=None) -> dict:
  """network.dummy_inputs(cfg, 1) made random: uint8 images, a pillar map (depth 1..max_depth m,
  |v| < 5 m/s) on `radar_fraction` of the output pixels, and pre_hm: uniform noise, or
  pre_hm(rng, shape) -> [1,H,W,1] (the tests' blobs)."""
  rng = np.random.default_rng(seed)
  x = network.dummy_inputs(cfg, 1)
  pc = rng.uniform([1, -5, -5], [max_depth, 5, 5], x['pc_dep'].shape).astype(np.float32)
  pc *= rng.random(x['pc_dep'].shape[:-1] + (1,)) < radar_fraction
  image = jnp.asarray(rng.integers(0, 256, x['image'].shape), jnp.uint8)
  pre_image = jnp.asarray(rng.integers(0, 256, x['image'].shape), jnp.uint8)
  hm = (pre_hm or (lambda r, shape: r.random(shape, np.float32)))(rng, x['pre_hm'].shape)
  x.update(image=image, pre_image=pre_image, pre_hm=jnp.asarray(hm), pc_dep=jnp.asarray(pc))
  return x


def bench_node(node: str, input_wh: tuple[int, int], reps: int, torch_reps: int, seed: int,
               workdir: pathlib.Path, threads: int) -> dict[str, Any]:
  """The figures of one neck node (see the module docstring)."""
  import torch  # pylint: disable=g-import-not-at-top

  from benchmarks import torch_centerfusion as tcf  # pylint: disable=g-import-not-at-top
  cfg = _config(node, input_wh)
  model = tcf.randomize(tcf.cftrack(node), seed=seed)
  path = workdir / f'cftrack_{node}.pth'
  tcf.save_checkpoint(model, path, optimizer=False)
  variables, report = import_weights.convert(
      import_weights.state_dict(torch_file.load(path)), cfg, source=path.name)
  path.unlink()
  if report.new or report.unused:
    raise RuntimeError(f'{PREFIX}: the import is not one to one:\n{report.summary()}')
  variables = jax.device_put(variables)
  inputs = random_inputs(cfg, seed)
  net = network.CFTrackNet(cfg)
  forward = jax.jit(lambda v, x: net.apply(v, **x))
  t0 = time.perf_counter()
  ours = jax.block_until_ready(forward(variables, inputs))
  compile_s = time.perf_counter() - t0
  ours_ms = suite.median_ms(lambda: forward(variables, inputs), reps)

  nchw = lambda a: torch.from_numpy(np.array(np.asarray(a, np.float32).transpose(0, 3, 1, 2),
                                             order='C'))
  x = nchw(network.normalize_image(inputs['image']))
  pre = nchw(network.normalize_image(inputs['pre_image']))
  phm, pc_hm = nchw(inputs['pre_hm']), nchw(ours['pc_hm'])

  def torch_forward():
    with torch.no_grad():
      return model(x, pre, phm, pc_hm)

  ref = torch_forward()
  torch_ms = {}
  for n in dict.fromkeys((threads, 1)):
    torch.set_num_threads(n)
    torch_ms[n] = suite.median_ms(torch_forward, torch_reps)
  torch.set_num_threads(threads)
  best = min(torch_ms, key=torch_ms.get)
  err = max(float(np.abs(np.asarray(ours[k]) - v.numpy().transpose(0, 2, 3, 1)).max()
                  / np.abs(v.numpy()).max()) for k, v in ref.items())
  p = f'{PREFIX}_{node}'
  return {f'{p}_ms': ours_ms, f'{p}_torch_ms': torch_ms[threads],
          f'{p}_torch_1thread_ms': torch_ms[1], f'{p}_torch_best_threads': best,
          f'{p}_speedup': torch_ms[best] / ours_ms, f'{p}_compile_s': compile_s,
          f'{p}_max_rel_err': err}


def bench_forward_vs_torch(nodes: Sequence[str] = ('dcn', 'conv'),
                           input_wh: Sequence[int] = (800, 448), reps: int = 3,
                           torch_reps: int = 3, seed: int = 0) -> dict[str, Any]:
  """All figures as a flat dict, or forward_vs_torch_skipped without torch."""
  try:
    import torch  # pylint: disable=g-import-not-at-top
  except ImportError:
    return {f'{PREFIX}_skipped': 'torch is not installed (make parity installs the CPU wheel: '
                                 'python3 -m pip --python .venv/bin/python install torch==2.13.0)'}
  threads = os.cpu_count() or 1
  torch.set_num_threads(threads)
  input_wh = (int(input_wh[0]), int(input_wh[1]))
  res: dict[str, Any] = {
      f'{PREFIX}_input': f'{input_wh[0]}x{input_wh[1]}', f'{PREFIX}_batch': 1,
      f'{PREFIX}_torch_version': torch.__version__, f'{PREFIX}_torch_threads': threads,
      f'{PREFIX}_device': jax.devices()[0].device_kind}
  with tempfile.TemporaryDirectory(prefix='cftrack-bench-') as tmp:
    for node in nodes:
      res.update(bench_node(node, input_wh, reps, torch_reps, seed, pathlib.Path(tmp), threads))
  return res
