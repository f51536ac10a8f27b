"""`cftrack demo` end to end in CI-sized settings: data -> train -> track -> eval -> pictures.

The demo's world has scenes of different lengths (its mini_val two of them), so its tiny
checkpoint's network runs on padding frames (a zero image) and must report nothing there. Its
checkpoint is then tracked, as a new user would, on another dataset with no extra flag.
"""

import json

import jax
import numpy as np
import pytest

from cftrack_jax import cli
from cftrack_jax.core import config_util
from cftrack_jax.data import synth
from cftrack_jax.evaluation import demo
from cftrack_jax.evaluation import track as track_lib
from cftrack_jax.tracking import split as split_lib
from cftrack_jax.training import checkpoint as ckpt_lib
from studies import demo_curve

# A few steps only: an untrained network scores below the default thresholds, so the test
# lowers them to export its (poor) detections; the devkit then evaluates a real submission.
CI_OVERRIDES = ('--config.batch_size=2', '--config.train.eval_every=0',
                '--config.train.checkpoint_every=4', '--config.track.track_thresh=0.0',
                '--config.track.new_thresh=0.0', '--config.track.pre_thresh=0.0')


def test_demo_end_to_end(synth_root, tmp_path, monkeypatch):
  out = demo.demo(tmp_path / 'demo', minutes=5, dataroot=str(synth_root), total_steps=4,
                  overrides=CI_OVERRIDES)
  work = tmp_path / 'demo'
  metrics = json.loads((work / 'results' / 'metrics.json').read_text())
  assert set(metrics) >= {'tracking', 'detection', 'ablation'}
  assert 0.0 <= metrics['tracking']['amota'] <= 1.0
  assert 0.0 <= metrics['detection']['nds'] <= 1.0
  assert set(metrics['ablation']) == {'pixel', 'pixel_depth', 'pixel_velocity', 'full',
                                      'hungarian'}
  tracks = json.loads((work / 'results' / 'tracking_results.json').read_text())
  assert sum(len(v) for v in tracks['results'].values()) > 0
  assert (work / 'train' / 'loss_curve.png').stat().st_size > 0
  assert out['paths']['video'].endswith('.gif')
  assert len(list((work / 'pictures' / 'frames').glob('*.png'))) > 0
  assert json.loads((work / 'demo.json').read_text())['paths']['workdir'] == str(work)
  # The radar table: every object of mini_val once, split by radar and by distance band.
  rows = {r['group']: r for r in metrics['radar_depth']}
  n = rows['all objects']['objects']
  assert n > 0 and rows['with radar in the frustum']['objects'] > 0
  assert rows['with radar in the frustum']['objects'] + rows['without radar']['objects'] == n
  assert sum(r['objects'] for g, r in rows.items() if g.endswith(' m, with radar') or
             g.endswith(' m, without radar')) == n
  assert rows['radar used at inference']['objects'] <= n
  assert all(r['primary_mean'] >= 0 and r['secondary_mean'] >= 0 for r in rows.values()
             if r['objects'])
  text = demo.summary(out)
  assert f"AMOTA {metrics['tracking']['amota']:.3f}" in text and 'mAP' in text
  assert str(work / 'pictures') in text
  # Padding frames of the shorter scene: the network saw a zero image, nothing is recorded.
  run = json.loads((work / 'results' / 'run.json').read_text())
  lengths = [n['nbr_samples'] for n in json.loads(
      (synth_root / 'v1.0-mini' / 'scene.json').read_text()) if n['name'] in run['scenes']]
  [dets] = split_lib.load_detections(work / 'results' / 'detections.npz')
  assert len(set(lengths)) == 2 and dets.valid.shape[2] == max(lengths)
  assert all(not dets.valid[s, 0, n:].any() for s, n in enumerate(lengths))
  assert dets.valid[:, 0, :min(lengths)].sum() > 0

  # The checkpoint on another dataset: its cache goes to its own keyed folder, no flag needed.
  other = synth.write_dataset(tmp_path / 'other', scenes=4, samples_per_scene=3, seed=1)
  before = sorted(str(p) for p in (work / 'cache').rglob('*'))
  monkeypatch.chdir(tmp_path)
  argv = ['track', '--checkpoint', str(work / 'train'), '--dataroot', str(other), '--split',
          'mini_val', '--out', str(tmp_path / 'other_results')]
  assert cli.main(argv) == 0
  assert len(list((tmp_path / 'runs' / 'cache').glob('v1.0-mini-*/meta.json'))) == 1
  tokens = {r['token'] for r in json.loads((other / 'v1.0-mini' / 'sample.json').read_text())}
  results = json.loads((tmp_path / 'other_results' / 'tracking_results.json').read_text())
  assert set(results['results']) < tokens and len(results['results']) == 6   # scenes of 4 and 2
  assert sorted(str(p) for p in (work / 'cache').rglob('*')) == before   # the demo's, untouched

  # The run exported as a reference checkpoint: the demo without --train tracks with it, from its
  # own run folder, exactly as the trained run did.
  curve = dict(preset='default', overrides=[], rows=[])
  prov = demo.export_reference(work, curve, 'the test', 'HEAD', ref_dir=tmp_path / 'ref')
  assert prov['steps'] == 4 and demo.reference(tmp_path / 'ref')[1] == prov
  ref_out = demo.demo(tmp_path / 'demo_ref', dataroot=str(synth_root), overrides=CI_OVERRIDES,
                      train=False, ref_dir=tmp_path / 'ref')
  ref_work = tmp_path / 'demo_ref'
  assert not (ref_work / 'train').exists() and (ref_work / 'reference' / 'config.json').exists()
  assert ((ref_work / 'results' / 'tracking_results.json').read_bytes() ==
          (work / 'results' / 'tracking_results.json').read_bytes())
  text = demo.summary(ref_out)
  assert 'the reference checkpoint' in text and '4 steps' in text and 'loss curve' not in text


@pytest.mark.slow
def test_demo_curve_scores_every_checkpoint(synth_root, tmp_path):
  """The study behind the demo's reference (a training run and two scored checkpoints: slow)."""
  overrides = tuple(o[len('--config.'):] for o in CI_OVERRIDES if 'checkpoint_every' not in o)
  rows = demo_curve.curve(tmp_path, 'tiny', steps=4, every=2, dataroot=str(synth_root),
                          overrides=overrides + ('train.log_every=1',))
  assert [r['step'] for r in rows] == [2, 4]
  assert 0 < rows[0]['train_minutes'] < rows[1]['train_minutes']
  assert all(0.0 <= r['map'] <= 1.0 and 0.0 <= r['amota'] <= 1.0 for r in rows)
  saved = json.loads((tmp_path / 'tiny' / 'curve.json').read_text())
  assert saved['rows'] == rows and saved['overrides'][0] == 'batch_size=2'
  # Each row is its own checkpoint's: track --step reads that one, and refuses a missing step.
  assert json.loads((tmp_path / 'tiny' / 'results_2' / 'run.json').read_text())['scenes']
  first = track_lib.load_variables(str(tmp_path / 'tiny' / 'train'), step=2)
  last = track_lib.load_variables(str(tmp_path / 'tiny' / 'train'))
  assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(first),
                                                      jax.tree.leaves(last)))
  with pytest.raises(ckpt_lib.CheckpointError, match=r'no checkpoint of step 7; it has steps'):
    track_lib.load_variables(str(tmp_path / 'tiny' / 'train'), step=7)
  # A rerun scores nothing again: the rows of curve.json are kept.
  (tmp_path / 'tiny' / 'results_2').rename(tmp_path / 'tiny' / 'results_2_first')
  again = demo_curve.curve(tmp_path, 'tiny', steps=4, every=2, dataroot=str(synth_root),
                           overrides=overrides + ('train.log_every=1',))
  assert again == rows and not (tmp_path / 'tiny' / 'results_2').exists()


def test_demo_world_flag():
  """`make demo` tracks with the reference on the reference's world (`--train`: trains on the
  default world); `cftrack demo --world demo` asks for the preset, and `cftrack study
  demo-curve --preset demo` scores on it."""
  assert demo.WORLD == 'default'
  parser = cli.build_parser()
  args = parser.parse_args(['demo'])
  assert args.world is None and not args.train
  assert parser.parse_args(['demo', '--train']).train
  assert parser.parse_args(['demo', '--world', 'demo']).world == 'demo'
  args = parser.parse_args(['study', 'demo-curve', '--name', 'x', '--preset', 'demo'])
  assert args.preset == 'demo' and args.dataroot is None
  assert demo.preset_suffix('default') == '' and demo.preset_suffix('demo') == '_demo'


def test_demo_curve_takes_config_overrides_and_exports_the_demos_config_only(tmp_path):
  """`cftrack study demo-curve` varies the demo's config by --config.key=value (recorded as
  key=value, as the reference's provenance holds them); a run of another --config is refused
  --export-reference (the demo rebuilds the reference as its own config with the overrides)
  before anything trains."""
  args = cli.parse_args(['study', 'demo-curve', '--name', 'x', '--workdir', str(tmp_path),
                         '--config.data.input_w=320'])
  assert args.config == 'synthetic_small' and args.overrides == ['--config.data.input_w=320']
  args = cli.parse_args(['study', 'demo-curve', '--name', 'x', '--workdir', str(tmp_path),
                         '--config', 'paper_nuscenes', '--export-reference', 'abc'])
  with pytest.raises(config_util.ConfigError, match='--export-reference: .*synthetic_small.py'):
    demo_curve.run(args)
  assert not any(tmp_path.iterdir())


# ----------------------------------------------------------------------------- the reference
def test_the_reference_checkpoint_matches_its_provenance_and_detects(tmp_path):
  """The committed reference (cftrack_jax/assets/demo_reference) loads, matches the sha256 its
  provenance records, is float32 and small, and detects objects of one frame of a freshly
  written world of its preset: its confident detections lie on true objects of their class."""
  import shutil  # pylint: disable=g-import-not-at-top

  from cftrack_jax.configs import synthetic_small  # pylint: disable=g-import-not-at-top
  from cftrack_jax.data import pipeline  # pylint: disable=g-import-not-at-top
  from cftrack_jax.model import inference  # pylint: disable=g-import-not-at-top
  variables, prov = demo.reference()
  assert (demo.REFERENCE_DIR / 'variables.npz').stat().st_size <= demo.REFERENCE_MAX_BYTES
  assert all(v.dtype == np.float32 for v in jax.tree.leaves(variables))
  assert set(variables) == {'params', 'batch_stats'}
  assert {'command', 'commit', 'steps', 'train_minutes', 'curve'} <= set(prov)
  # An altered copy is refused, naming the file.
  bad = tmp_path / 'bad'
  shutil.copytree(demo.REFERENCE_DIR, bad)
  raw = bytearray((bad / 'variables.npz').read_bytes())
  raw[len(raw) // 2] ^= 1
  (bad / 'variables.npz').write_bytes(bytes(raw))
  with pytest.raises(demo.DemoError, match='variables.npz: sha256'):
    demo.reference(bad)

  root = synth.write_dataset(tmp_path / 'world', scenes=2, samples_per_scene=3,
                             preset=prov['preset'], seed=7)
  cfg = config_util.apply_overrides(synthetic_small.get_config(),
                                    [f'--config.{o}' for o in prov['overrides']])
  [seq] = pipeline.load_sequences(root, 'v1.0-mini', 'mini_val', ('CAM_FRONT',), cfg)
  frame = jax.tree.map(lambda x: x[1], seq.frames)
  boxes = jax.tree.map(lambda x: np.asarray(x[1]), seq.boxes)
  pre_hm = np.zeros(frame.image.shape[:2] + (1,), np.float32)
  dets, _ = jax.jit(inference.make_detect_fn(cfg))(variables, frame, pre_hm, frame.pre_image,
                                                   None)
  keep = np.asarray(dets.valid) & (np.asarray(dets.score) > cfg.track.new_thresh)
  true = np.asarray(boxes.center)[boxes.mask]           # full-res px
  hits = 0
  for c, k in zip(np.asarray(dets.center)[keep], np.asarray(dets.cls)[keep]):
    d = np.linalg.norm(true - c, axis=-1)
    hits += bool(((d < 32) & (np.asarray(boxes.cls)[boxes.mask] == k)).any())
  assert keep.sum() > 0 and hits >= max(1, keep.sum() // 2), (keep.sum(), hits)
