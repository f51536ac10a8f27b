"""`cftrack import`: CenterFusion / CenterTrack PyTorch checkpoints as a run folder of this project.

    cftrack import --checkpoint centerfusion_e60.pth \
        --config cftrack_jax/configs/paper_nuscenes.py --out W [--config.key=value ...]
    cftrack track --checkpoint W ...            # the imported weights as they are
    cftrack train --config.init_from=W ...      # fine-tuning from them

No PyTorch is needed: `torch_file.load` reads the file. `state_dict` takes the state dict out of
the checkpoint ({'epoch', 'state_dict'[, 'optimizer']}, as CenterFusion's and CenterTrack's
save_model write it, or a bare state dict), without DataParallel's `module.` prefix. `convert`
maps each tensor onto the Flax variables of `CFTrackNet(config)`:

  names   torch's module path, dots as '/', rewritten by `_MODULE_RULES` (our module names
          follow the reference, so only the Sequential indices and the ConvBN / Node wrappers
          differ), heads by `_head_path`: `<head>.<2i>` -> {primary|secondary}/<head>/conv<i>.
  leaves  a module ending in 'bn' is a BatchNorm: weight -> params scale, bias -> params bias,
          running_mean / running_var -> batch_stats mean / var, num_batches_tracked read and
          dropped; any other module: weight -> kernel, bias -> bias.
  layout  every 4-D weight OIHW -> HWIO (transpose 2, 3, 1, 0): the convs, DCNv2's main weight
          and its conv_offset_mask (channels kept in order: DCNv2's offsets (dy, dx) per tap,
          then the mask logits, as dcn.py reads them), and the depthwise transposed `up_i`
          kernels [C,1,k,k] -> [k,k,1,C], unflipped (dla.transposed_depthwise_up takes torch's
          orientation).

Every tensor of the file lands in exactly one Flax array or is reported `unused` (e.g. base.fc,
the ImageNet classifier that DLA's load_pretrained_model adds; the CenterNet baseline's
primary-stage velocity / nuscenes_att heads, which this network computes in the secondary stage
on image + radar features). Arrays the file lacks keep the config's fresh init (that of
`cftrack train` with config.seed) and are reported `new`. A tensor whose shape does not fit is a
WeightsError naming the key and both shapes (CenterFusion's load_model would skip it silently):
the config must describe the checkpoint's network (data.num_classes, model.channels,
model.node, ...). A file that fills less than MIN_SHARE (half) of the network's parameter and
BatchNorm elements (one that matches no key, an empty state dict, a backbone alone) is a
WeightsError unless allow_partial (`cftrack import --allow-partial`): the run folder would be
mostly fresh init. A loaded tensor with a NaN or infinite value, or a BatchNorm running_var
below 0, is a WeightsError naming the key (the network would output nothing usable).

`import_checkpoint` writes W as `cftrack train` would have, at step 0: W/config.json, the
TrainState (imported params / batch_stats, a fresh Adam state, the trainer's rng) in
W/checkpoints/0 through training.checkpoint.Checkpointer, and W/import.json (the source file, its
epoch and sha256, the report). The file's epoch is recorded, not turned into a step: a step here
is one update at this config's batch size, and the optimizer state is not imported. W appears
only once complete (written beside it as .W.writing-<pid>, then renamed: training/run_folder.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import pathlib
import re
import tempfile
from typing import Any, Callable

from flax import traverse_util
import numpy as np

from cftrack_jax.core import errors
from cftrack_jax.interop import torch_file
from cftrack_jax.model import heads as heads_lib

PC_CHANNELS = 3   # pc_hm channels the secondary heads see besides the image features
# The least share of the network's parameter and BatchNorm elements the file must fill (without
# allow_partial). Every released file fills over 90% of its config's network; DLA-34's base
# alone about 70% of the paper network's; a file of another network's names 0%.
MIN_SHARE = 0.5


class WeightsError(errors.CftrackError, ValueError):
  """A checkpoint that cannot be imported under this config (the message says which tensor)."""


# ------------------------------------------------------------------------------------ the mapping

def _conv_level(m: re.Match) -> str:
  """DLA level0 / level1: Sequential of (conv, BN, ReLU) x n -> level{l}_{i}/{conv|bn}."""
  i, part = divmod(int(m.group(2)), 3)
  return f'/level{m.group(1)}_{i}/' + ('conv', 'bn', 'relu')[part]


# torch module path (dots as '/') -> ours, applied in order (re.sub).
_MODULE_RULES: tuple[tuple[str, str | Callable[[re.Match], str]], ...] = (
    (r'^base/', 'backbone/base/'),
    (r'^(dla_up|ida_up)/', r'backbone/\1/'),
    # The 7x7 stems: Sequential(conv, BN, ReLU).
    (r'/(base_layer|pre_img_layer|pre_hm_layer)/0$', r'/\1/conv'),
    (r'/(base_layer|pre_img_layer|pre_hm_layer)/1$', r'/\1/bn'),
    (r'/level([01])/(\d+)$', _conv_level),
    # BasicBlock conv1, bn1, conv2, bn2 -> ConvBN conv1, conv2.
    (r'/(conv|bn)([12])$', r'/conv\2/\1'),
    # Root's conv + bn -> Root/ConvBN 'conv'; Tree.project = Sequential(conv, BN).
    (r'/root/(conv|bn)$', r'/root/conv/\1'),
    (r'/project/0$', '/project/conv'),
    (r'/project/1$', '/project/bn'),
    # Neck nodes: DeformConv (conv = DCN with conv_offset_mask, actf = Sequential(BN, ReLU)),
    # or Conv (conv = Sequential(conv, BN, ReLU)). up_i keep their names.
    (r'/((?:proj|node)_\d+)/actf/0$', r'/\1/bn'),
    (r'/((?:proj|node)_\d+)/conv/0$', r'/\1/conv/conv'),
    (r'/((?:proj|node)_\d+)/conv/1$', r'/\1/conv/bn'),
)
_BN_LEAVES = {'weight': ('params', 'scale'), 'bias': ('params', 'bias'),
              'running_mean': ('batch_stats', 'mean'), 'running_var': ('batch_stats', 'var')}
_CONV_LEAVES = {'weight': ('params', 'kernel'), 'bias': ('params', 'bias')}
COUNTER = 'num_batches_tracked'


def _head_path(module: str, head_names: dict[str, str]) -> str | None:
  """'hm/2' -> 'primary/hm/conv1'; 'dep_sec/6' -> 'secondary/dep_sec/conv3' (torch's heads are
  Sequential(conv, ReLU, ..., conv): the convs sit at the even indices)."""
  m = re.fullmatch(r'(\w+)/(\d+)', module)
  if m is None or m.group(1) not in head_names or int(m.group(2)) % 2:
    return None
  return f'{head_names[m.group(1)]}/{m.group(1)}/conv{int(m.group(2)) // 2}'


def flax_path(key: str, head_names: dict[str, str]) -> str | None:
  """The 'collection/module/.../leaf' path of a torch state-dict key under the rules (None: the
  key names no parameter or statistic, e.g. a ReLU index); `COUNTER` keys map to themselves."""
  module, _, leaf = key.replace('.', '/').rpartition('/')
  if leaf == COUNTER:
    return COUNTER
  head = _head_path(module, head_names)
  if head is not None:
    module = head
  else:
    for pattern, repl in _MODULE_RULES:
      module = re.sub(pattern, repl, module)
  leaves = _BN_LEAVES if module.endswith('/bn') else _CONV_LEAVES
  if leaf not in leaves:
    return None
  collection, name = leaves[leaf]
  return f'{collection}/{module}/{name}'


def to_flax_layout(value: np.ndarray) -> np.ndarray:
  """torch OIHW conv / [C,1,k,k] transposed-depthwise weights -> HWIO; others unchanged."""
  return np.transpose(value, (2, 3, 1, 0)) if value.ndim == 4 else value


def _torch_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
  """Our HWIO shape in torch's OIHW order (for error messages)."""
  return (shape[3], shape[2], shape[0], shape[1]) if len(shape) == 4 else tuple(shape)


# -------------------------------------------------------------------------------------- the report

_STEMS = ('base_layer', 'pre_img_layer', 'pre_hm_layer')
_NOTES = {
    'base.fc': "DLA's ImageNet classifier (load_pretrained_model adds it), not part of the "
               'detector',
    'primary-stage': 'a primary-stage head on the image features alone (CenterNet / CenterTrack '
                     'layout); this network computes it in the secondary stage on image + radar '
                     'features, so it keeps its fresh init',
}


def _group_ours(path: str) -> str:
  """'params/primary/tracking/conv0/kernel' -> 'tracking head'; backbone parts by torch name."""
  parts = path.split('/')[1:]
  if parts[0] in ('primary', 'secondary') and len(parts) > 1:
    return f'{parts[1]} head'
  if parts[0] == 'backbone' and len(parts) > 2:
    if parts[1] == 'base':
      return parts[2] if parts[2] in _STEMS else f'base.{parts[2]}'
    return f'dla_up.{parts[2]}' if parts[1] == 'dla_up' else parts[1]
  return parts[0]


def _group_file(key: str, head_names: dict[str, str]) -> str:
  """'base.fc.weight' -> 'base.fc'; 'velocity.0.weight' -> 'velocity head'; else 2 levels."""
  parts = key.split('.')
  if parts[0] in head_names or (len(parts) > 2 and parts[1].isdigit()):
    return f'{parts[0]} head'
  return '.'.join(parts[:2]) if parts[0] in ('base', 'dla_up') else parts[0]


def _grouped(keys: list[str], group: Callable[[str], str]) -> dict[str, int]:
  out: dict[str, int] = {}
  for k in keys:
    out[group(k)] = out.get(group(k), 0) + 1
  return out


def _join_groups(groups: dict[str, int]) -> str:
  """'tracking head, pre_img_layer, ...' with the secondary heads folded when all are there."""
  names = list(groups)
  sec = [f'{h} head' for h in heads_lib.SECONDARY_HEAD_CHANNELS]
  if all(s in names for s in sec):
    first = names.index(sec[0])
    names = [n for n in names if n not in sec]
    names.insert(first, 'secondary heads (' + ', '.join(heads_lib.SECONDARY_HEAD_CHANNELS) + ')')
  return ', '.join(names)


def _order(path: str) -> tuple:
  """New arrays listed heads first, then the CenterTrack stems, then the rest."""
  parts = path.split('/')
  if len(parts) > 3 and parts[3] in _STEMS:
    return 2, _STEMS.index(parts[3]), path
  return {'primary': 0, 'secondary': 1}.get(parts[1], 3), 0, path


@dataclasses.dataclass
class ImportReport:
  """What `convert` did. loaded / new: our 'collection/a/b/leaf' paths; unused / consumed: the
  file's keys; mapping: file key -> our path; reasons: unused group -> why it has no place."""
  source: str
  epoch: int | None
  loaded: list[str]
  new: list[str]
  unused: list[str]
  consumed: list[str]
  mapping: dict[str, str]
  reasons: dict[str, str]
  head_names: dict[str, str] = dataclasses.field(default_factory=dict, repr=False)

  def summary(self) -> str:
    """The grouped lines CenterFusion's load_model prints one by one ('No param', 'Drop')."""
    epoch = '' if self.epoch is None else f', epoch {self.epoch}'
    lines = [f'loaded {self.source}{epoch}: {len(self.loaded)} arrays from its '
             f'{len(self.loaded) + len(self.unused) + len(self.consumed)} tensors '
             f'({len(self.consumed)} BatchNorm num_batches_tracked counters read, not kept)']
    new = _grouped(sorted(self.new, key=_order), _group_ours)
    lines.append(f'  new, not in the file: the config\'s fresh init ({len(self.new)} arrays): '
                 f'{_join_groups(new) or "none"}')
    unused = _grouped(self.unused, lambda k: _group_file(k, self.head_names))
    lines.append(f'  unused, no place in this network ({len(self.unused)} tensors): '
                 f'{", ".join(unused) or "none"}')
    for group in unused:
      if group in self.reasons:
        lines.append(f'    {group}: {self.reasons[group]}')
    return '\n'.join(lines)

  def to_json(self) -> dict[str, Any]:
    d = dataclasses.asdict(self)
    d.pop('head_names')
    d['summary'] = self.summary().splitlines()
    return d


# ------------------------------------------------------------------------------------- conversion

def state_dict(obj: Any) -> dict[str, np.ndarray]:
  """The state dict of a loaded checkpoint ({'epoch', 'state_dict', ...} or a bare state dict),
  without DataParallel's 'module.' prefix (as CenterFusion's load_model strips it)."""
  if isinstance(obj, dict) and 'state_dict' in obj:
    sd = obj['state_dict']
  elif isinstance(obj, dict) and obj and all(isinstance(v, np.ndarray) for v in obj.values()):
    sd = obj
  else:
    what = f'a dict with keys {sorted(map(str, obj))[:8]}' if isinstance(obj, dict) else \
        f'a {type(obj).__name__}'
    raise WeightsError(f'not a model checkpoint: {what}; expected {{"state_dict": ...}} '
                       '(CenterFusion / CenterTrack save_model) or a state dict of tensors')
  if not isinstance(sd, dict):
    raise WeightsError(f'the checkpoint\'s state_dict is a {type(sd).__name__}, not a dict')
  out: dict[str, np.ndarray] = {}
  for key, value in sd.items():
    if not isinstance(key, str) or not isinstance(value, np.ndarray):
      raise WeightsError(f'state_dict entry {key!r} is a {type(value).__name__}, not a tensor')
    name = key[len('module.'):] if key.startswith('module.') else key
    if name in out:
      raise WeightsError(f'state_dict holds {name!r} twice (with and without "module.")')
    out[name] = value
  return out


def epoch_of(obj: Any) -> int | None:
  epoch = obj.get('epoch') if isinstance(obj, dict) else None
  return int(epoch) if isinstance(epoch, (int, np.integer)) else None


def _head_names(config) -> dict[str, str]:
  names = {h: 'primary' for h in heads_lib.primary_head_channels(config.data.num_classes)}
  names.update({h: 'secondary' for h in heads_lib.SECONDARY_HEAD_CHANNELS})
  return names


def _check_node_type(sd: dict[str, np.ndarray], config, source: str) -> None:
  """A DCN neck into a 'conv' config (or back) would load nothing of the neck: refuse it."""
  node = config.model.node
  dcn = next((k for k in sd if '.conv_offset_mask.' in k), None)
  conv = next((k for k in sd if re.search(r'(proj|node)_\d+\.conv\.0\.weight$', k)), None)
  for found, kind in ((dcn, 'dcn'), (conv, 'conv')):
    if found is not None and node != kind:
      raise WeightsError(f'{source}: its neck nodes are {kind!r} ({found}), the config\'s '
                         f'model.node is {node!r}: import with --config.model.node={kind}')


def _primary_stage_heads(sd: dict[str, np.ndarray], shapes: dict[str, Any], config) -> set[str]:
  """Secondary-head names the file holds as primary-stage heads (input: image features only)."""
  image_channels = config.model.channels[2]
  out = set()
  for h in heads_lib.SECONDARY_HEAD_CHANNELS:
    w = sd.get(f'{h}.0.weight')
    ours = shapes.get(f'params/secondary/{h}/conv0/kernel')
    if (w is not None and w.ndim == 4 and ours is not None and w.shape[1] == image_channels
        and ours.shape[2] == image_channels + PC_CHANNELS):
      out.add(h)
  return out


def _fresh_variables(config) -> dict[str, np.ndarray]:
  """The flattened init of `cftrack train` for this config (its init rng of config.seed)."""
  from cftrack_jax.model import network  # pylint: disable=g-import-not-at-top
  from cftrack_jax.training import trainer  # pylint: disable=g-import-not-at-top
  init_rng, _ = trainer.run_rngs(config.seed)
  variables = network.init_variables(config, init_rng)
  return {k: np.asarray(v) for k, v in traverse_util.flatten_dict(variables, sep='/').items()}


def _value_problem(key: str, path: str, value: np.ndarray) -> str | None:
  """Why a file tensor cannot be loaded into `path` (non-finite values, a negative variance)."""
  if value.dtype.kind not in 'fc':
    return None
  bad = ~np.isfinite(value)
  if bad.any():
    return (f'{key} holds {int(bad.sum())} non-finite value(s) of its {value.size} (e.g. '
            f'{value.reshape(-1)[np.argmax(bad.reshape(-1))]}): a diverged or corrupt '
            'checkpoint')
  if path.endswith('/var') and path.startswith('batch_stats/') and value.size and \
      value.min() < 0:
    return (f'{key} (a BatchNorm running_var) holds {int((value < 0).sum())} negative '
            f'value(s), the least {value.min():g}: a variance is >= 0')
  return None


def _share(shapes: dict, paths) -> tuple[int, int]:
  """(elements of `paths`, elements of all of `shapes`)."""
  size = lambda p: int(np.prod(shapes[p].shape))
  return sum(size(p) for p in paths), sum(size(p) for p in shapes)


def _check_share(sd: dict, loaded: list[str], shapes: dict, source: str) -> None:
  """WeightsError unless the file's `loaded` arrays hold MIN_SHARE of the network's elements."""
  got, total = _share(shapes, loaded)
  if total and got >= MIN_SHARE * total:
    return
  if not sd:
    what = 'its state dict is empty'
  elif not loaded:
    what = (f'none of its {len(sd)} tensors matches an array of this network (e.g. '
            f'{", ".join(list(sd)[:3])}): is it a CenterFusion / CenterTrack checkpoint?')
  else:
    what = f'{len(loaded)} arrays from its {len(sd)} tensors'
  raise WeightsError(
      f'{source}: fills {got} of the network\'s {total} parameter and BatchNorm elements '
      f'({100 * got / max(total, 1):.1f}%, less than the {MIN_SHARE:.0%} required): {what}; '
      '--allow-partial imports it anyway, the rest at the config\'s fresh init')


def convert(sd: dict[str, np.ndarray], config, *, fresh: dict | None = None,
            source: str = 'the checkpoint', allow_partial: bool = False
            ) -> tuple[dict, ImportReport]:
  """({'params', 'batch_stats'} of CFTrackNet(config) as NumPy, the report) from a state dict.

  Args:
    sd: a state dict in CenterFusion / CenterTrack naming (`state_dict`'s output).
    config: the experiment config whose network receives the weights.
    fresh: variables (nested or flattened 'params/...') for the arrays the file lacks; default:
      the config's own init (one jit compile, ~10 s on a CPU), computed only if something is
      missing.
    source: the file's name, for the report and the errors.
    allow_partial: import a file that fills less than MIN_SHARE of the network too.
  Raises:
    WeightsError: a tensor whose shape does not fit, or a neck of the other node type; a
      loaded tensor with non-finite values or a negative BatchNorm variance; a file that fills
      less than MIN_SHARE of the network (unless allow_partial).
  """
  from cftrack_jax.model import network  # pylint: disable=g-import-not-at-top
  shapes = traverse_util.flatten_dict(network.variable_shapes(config), sep='/')
  head_names = _head_names(config)
  _check_node_type(sd, config, source)
  primary_stage = _primary_stage_heads(sd, shapes, config)
  values: dict[str, np.ndarray] = {}
  report = ImportReport(source=source, epoch=None, loaded=[], new=[], unused=[], consumed=[],
                        mapping={}, reasons={}, head_names=head_names)
  mismatched = []
  for key, tensor in sd.items():
    path = flax_path(key, head_names)
    if path == COUNTER:
      report.consumed.append(key)
      continue
    group = _group_file(key, head_names)
    if key.split('.')[0] in primary_stage:
      report.unused.append(key)
      report.reasons[group] = _NOTES['primary-stage']
      continue
    if path is None or path not in shapes:
      report.unused.append(key)
      if group in _NOTES:
        report.reasons[group] = _NOTES[group]
      continue
    if path in values:   # two file keys on one array: a rule bug, never a file's fault
      raise AssertionError(f'{key} and another key both map to {path}')
    want = shapes[path]
    value = to_flax_layout(tensor)
    if value.shape != tuple(want.shape):
      mismatched.append(f'{key} is {tuple(tensor.shape)} in the file, {path} is '
                        f'{_torch_shape(tuple(want.shape))} here (torch order)')
      continue
    problem = _value_problem(key, path, value)
    if problem:
      raise WeightsError(f'{source}: {problem}')
    values[path] = np.asarray(value, dtype=want.dtype)
    report.mapping[key] = path
  if mismatched:
    shown = '; '.join(mismatched[:5]) + (f'; and {len(mismatched) - 5} more'
                                         if len(mismatched) > 5 else '')
    raise WeightsError(
        f'{source}: {len(mismatched)} tensor(s) do not fit the config\'s network (the config must '
        f'describe the checkpoint\'s network: data.num_classes, model.channels, model.levels, '
        f'model.head_conv, model.sec_head_conv, ...): {shown}')
  report.loaded = sorted(values)
  report.new = sorted(set(shapes) - set(values), key=_order)
  if not allow_partial:
    _check_share(sd, report.loaded, shapes, source)
  if report.new:
    if fresh is None:
      fresh = _fresh_variables(config)
    fresh = traverse_util.flatten_dict(fresh, sep='/')   # a flat dict stays as it is
    lacking = [p for p in report.new if p not in fresh]
    if lacking:
      raise ValueError(f'convert: `fresh` lacks {lacking[:3]} ({len(lacking)} arrays)')
    for path in report.new:
      values[path] = np.asarray(fresh[path], dtype=shapes[path].dtype)
  variables = traverse_util.unflatten_dict({tuple(k.split('/')): v for k, v in values.items()})
  params, batch_stats = variables.get('params', {}), variables.get('batch_stats', {})
  return {'params': params, 'batch_stats': batch_stats}, report


# ----------------------------------------------------------------------------------- the run folder

def sha256(path: pathlib.Path) -> str:
  """The hex sha256 of a file, read in 1 MiB blocks."""
  h = hashlib.sha256()
  with open(path, 'rb') as f:
    for block in iter(lambda: f.read(1 << 20), b''):
      h.update(block)
  return h.hexdigest()


def _check_out(out: pathlib.Path) -> None:
  if out.exists() and not out.is_dir():
    raise WeightsError(f'--out {out}: a file, not a folder')
  if out.is_dir() and any(out.iterdir()):
    raise WeightsError(f'--out {out}: the folder exists and is not empty (import into a new '
                       'folder)')


def _check_writable(out: pathlib.Path) -> None:
  """WeightsError naming the folder unless the run folder can be made beside `out` (tried: a
  probe folder in the nearest existing folder above it, removed again), before any work."""
  where = out.absolute().parent
  while not where.exists() and where != where.parent:
    where = where.parent
  if not where.is_dir():
    raise WeightsError(f'--out {out}: {where} is a file, not a folder')
  try:
    probe = tempfile.mkdtemp(prefix=f'.{out.name}.probe-', dir=where)
  except OSError as e:
    raise WeightsError(f'--out {out}: cannot create a folder in {where} ({e.strerror or e}); '
                       'choose a folder you can write') from None
  os.rmdir(probe)


def import_checkpoint(pth_path: str | os.PathLike, config, out_dir: str | os.PathLike,
                      allow_partial: bool = False) -> ImportReport:
  """Reads a torch checkpoint, converts it for `config` and writes the run folder `out_dir`.

  out_dir gets config.json, checkpoints/0 (the TrainState, orbax) and import.json (the report,
  the source file's name, epoch and sha256), all or nothing. allow_partial: as `convert`'s.
  """
  src, out = pathlib.Path(pth_path), pathlib.Path(out_dir)
  _check_out(out)
  _check_writable(out)
  try:
    obj = torch_file.load(src)
  except torch_file.TorchFileError as e:
    raise WeightsError(str(e)) from None
  try:
    sd = state_dict(obj)
  except WeightsError as e:
    raise WeightsError(f'{src}: {e}') from None
  variables, report = convert(sd, config, source=src.name, allow_partial=allow_partial)
  report.epoch = epoch_of(obj)
  from cftrack_jax.training import run_folder  # pylint: disable=g-import-not-at-top
  state = run_folder.state_from_variables(variables, config)
  if 'association' in state.params and 'association' not in variables['params']:
    report.new.append('params/association/log_weights')
  record = {'source': str(src), 'source_name': src.name, 'epoch': report.epoch,
            'sha256': sha256(src), 'step': 0, **report.to_json()}
  run_folder.write(out, config, state, 0,
                   files={'import.json': json.dumps(record, indent=1) + '\n'},
                   before_rename=_check_out)   # nobody filled it meanwhile
  return report


def run(args: argparse.Namespace) -> int:
  """`cftrack import` (flags in cftrack_jax/cli/import_.py)."""
  from cftrack_jax.core import config_util  # pylint: disable=g-import-not-at-top
  config = config_util.apply_overrides(config_util.load_config(args.config),
                                       getattr(args, 'overrides', ()))
  report = import_checkpoint(args.checkpoint, config, args.out,
                             allow_partial=bool(getattr(args, 'allow_partial', False)))
  print(report.summary())
  print(f'cftrack import: wrote {args.out} (step 0 of {args.config}); use it with '
        f'`cftrack track --checkpoint {args.out} ...` or '
        f'`cftrack train --config.init_from={args.out} ...`')
  return 0
