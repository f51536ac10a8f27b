"""`cftrack track` (cftrack_jax/evaluation/track.py) on splits shaped like real nuScenes: scenes of
different lengths, scene batches padded.

The shared synthetic world writes scenes of unequal length (synth.scene_lengths), and its
mini_val holds two of them, as every official split does. Every sequence of a split is padded
to the longest; a padding frame must report nothing, whatever produced its detections: here
perturbed ground truth with false positives (`fp` > 0, which fire on any frame), tracked,
exported and scored by the devkit. The network's case (an untrained network detects on a zero
image) runs end to end in tests/evaluation/test_demo.py, which also tracks its checkpoint on a
second dataset without flags. Also here: a last scene batch padded with invalid scenes gives the
same results as one batch, a checkpoint's cache is not reused for another dataset, a failed run
leaves no output, and the capacity warnings. (The tracker's own tests: tests/tracking/; ground
truth through it and the devkit: tests/e2e/test_gt_tracking.py.)
"""

from __future__ import annotations

import json

import jax
import ml_collections
import numpy as np
import pytest

from cftrack_jax.configs import synthetic_small
from cftrack_jax.detections import gt as gt_detections
from cftrack_jax.evaluation import evaluate
from cftrack_jax.evaluation import track as track_lib
from cftrack_jax.tracking import split as split_lib

SPLIT = 'mini_val'
NOISE = 'center_px=12,depth_m=1.5,velocity_mps=1.0,drop=0.15,fp=3,seed=7'


def _config(root, cache_dir):
  cfg = synthetic_small.get_config()
  cfg.dataroot, cfg.version, cfg.cache_dir = str(root), 'v1.0-mini', str(cache_dir)
  cfg.track.max_age = 2
  return cfg


@pytest.fixture(scope='module')
def gt_cache(synth_root, tmp_path_factory):
  return tmp_path_factory.mktemp('splits_cache')


@pytest.fixture(scope='module')
def noisy_run(synth_root, synth_nusc, gt_cache, tmp_path_factory):
  """`cftrack track --detections gt --noise ...fp=3` on mini_val, then `cftrack eval`."""
  out = tmp_path_factory.mktemp('noisy')
  cfg = _config(synth_root, gt_cache)
  track_lib.track(cfg, out, detections='gt', noise=NOISE, split=SPLIT, nusc=synth_nusc)
  metrics = evaluate.evaluate(out, synth_root, 'v1.0-mini', SPLIT, nusc=synth_nusc, render=False)
  seqs = split_lib.load_split(cfg, SPLIT)
  return out, metrics, seqs


def test_split_has_scenes_of_unequal_length(noisy_run):
  _, _, seqs = noisy_run
  assert len(seqs) == 2 and seqs[0].num_frames != seqs[1].num_frames
  assert {s.frames.valid.shape[0] for s in seqs} == {max(s.num_frames for s in seqs)}


def test_padding_frames_detect_nothing(noisy_run):
  out, _, seqs = noisy_run
  [dets] = split_lib.load_detections(out / 'detections.npz')        # one batch: [S,C,T,K]
  groups = split_lib.group_scenes(seqs, ('CAM_FRONT',))
  for s, [seq] in enumerate(groups):
    n = seq.num_frames
    assert not dets.valid[s, 0, n:].any(), seq.scene_name
    # False boxes (scored below 0.9, gt_detections) do fire on the real frames.
    assert (dets.valid[s, 0, :n] & (dets.score[s, 0, :n] < 0.9)).sum() >= n
  assert dets.valid.shape[2] > min(seq.num_frames for [seq] in groups)   # some frame is padding


def test_noisy_split_exports_and_scores(noisy_run, synth_nusc):
  out, metrics, seqs = noisy_run
  tokens = {t for s in seqs for t in s.sample_tokens}
  for kind in ('tracking', 'detection'):
    results = json.loads((out / f'{kind}_results.json').read_text())['results']
    assert set(results) == tokens
    assert sum(map(len, results.values())) > 0
  trk = metrics['tracking']
  # Noisy ground truth tracks well, but not perfectly (false boxes, misses).
  assert 0.3 < trk['amota'] < 1.0 and trk['recall'] > 0.5
  assert 0.3 < metrics['detection']['nds'] < 1.0


def test_last_batch_padded_with_invalid_scenes(synth_root, synth_nusc, gt_cache, tmp_path):
  """split 'all' (4 scenes of 3 lengths) in batches of 3: the second holds 1 scene and 2 invalid
  copies. Same results as one batch of 4: the noise of every (scene, camera, frame) is keyed by
  its place in the split, not in the batch."""
  cfg = _config(synth_root, gt_cache)
  seqs = split_lib.annotated_boxes(cfg, split_lib.load_split(cfg, 'all'), synth_nusc)
  assert len({s.num_frames for s in seqs}) == 3
  noise = gt_detections.Noise.parse(NOISE)
  extras = gt_detections.split_extras(lookback=cfg.track.max_age + 1)   # camera mode
  texts = []
  for spb in (3, 4):
    results, timing = split_lib.track_split(cfg, seqs, gt_detections.detect, noise, spb,
                                            extras=extras)
    assert len(results) == (2 if spb == 3 else 1)
    if spb == 3:
      _, out, dets = results[1]
      assert not out.valid[1:].any() and not dets.valid[1:].any()   # the invalid copies
      # The second batch is read while the device tracks the first (timing.json's hidden host
      # time): never more than all of the host time. How much is hidden depends on the load
      # (none when the prefetching thread gets no core): benchmarks measure that, not tests.
      assert timing['batch_host_s'] > 0
      assert 0 <= timing['batch_host_hidden_s'] <= timing['batch_host_s']
    cut = {}
    split_lib.write_results(results, seqs, tmp_path / str(spb), cut=cut)
    texts.append({k: (tmp_path / str(spb) / f'{k}_results.json').read_text()
                  for k in ('tracking', 'detection')})
    # `cftrack track` exports batch by batch (SplitWriter as track_split's on_batch): the same
    # files, byte for byte, the same recorded detections and losses.
    with split_lib.SplitWriter(tmp_path / f'streamed{spb}', radar=False) as written:
      for batch in results:
        written.add(*batch)
    for k, text in texts[-1].items():
      assert (tmp_path / f'streamed{spb}' / f'{k}_results.json').read_text() == text
    recorded = split_lib.load_detections(tmp_path / f'streamed{spb}' / 'detections.npz')
    for (_, _, dets), back in zip(results, recorded, strict=True):
      for a, b in zip(jax.tree.leaves(dets), jax.tree.leaves(back), strict=True):
        np.testing.assert_array_equal(a, b)
    assert written.lost_per_scene == split_lib.lost_per_scene(results, cut, radar=False)
    assert written.frames == sum(s.num_frames for s in seqs) and written.sequences == len(seqs)
  assert texts[0] == texts[1]


# ----------------------------------------------------------------------------- the cache
def test_checkpoint_cache_is_not_reused_for_another_dataset(tmp_path):
  work = tmp_path / 'train'
  work.mkdir()
  cfg = synthetic_small.get_config()
  cfg.dataroot, cfg.version, cfg.cache_dir = str(tmp_path / 'a'), 'v1.0-mini', 'runs/x/cache'
  (work / 'config.json').write_text(json.dumps(cfg.to_dict(), default=list))
  same = track_lib.run_config(str(work), None, [], str(tmp_path / 'a'), 'v1.0-mini')
  assert same.cache_dir == 'runs/x/cache'
  for root, version in (('b', 'v1.0-mini'), ('a', 'v1.0-trainval')):
    other = track_lib.run_config(str(work), None, [], str(tmp_path / root), version)
    assert other.cache_dir == '' and isinstance(other, ml_collections.ConfigDict)
  given = track_lib.run_config(str(work), None, ['--config.cache_dir=C'], str(tmp_path / 'b'),
                               'v1.0-mini')
  assert given.cache_dir == 'C'


def test_failed_track_leaves_no_output(synth_root, gt_cache, tmp_path):
  cfg = _config(synth_root, gt_cache)
  with pytest.raises(ValueError):
    track_lib.track(cfg, tmp_path / 'out', detections='gt', noise='center_px=-1', split=SPLIT)
  assert not (tmp_path / 'out').exists()


def test_track_failing_midway_leaves_no_partial_file(synth_root, gt_cache, tmp_path,
                                                     monkeypatch):
  """An error after the first scene batch was exported: no results file, no partial one, and
  the earlier run's files in an existing folder as they were."""
  cfg = _config(synth_root, gt_cache)
  out = tmp_path / 'out'
  out.mkdir()
  (out / 'tracking_results.json').write_text('earlier')
  add = split_lib.SplitWriter.add

  def add_then_fail(self, *batch):
    add(self, *batch)
    raise RuntimeError('killed')

  monkeypatch.setattr(split_lib.SplitWriter, 'add', add_then_fail)
  with pytest.raises(RuntimeError, match='killed'):
    track_lib.track(cfg, out, detections='gt', split=SPLIT)
  assert [p.name for p in out.iterdir()] == ['tracking_results.json']
  assert (out / 'tracking_results.json').read_text() == 'earlier'


def test_the_ablation_replays_the_recorded_detections(noisy_run, synth_root, synth_nusc):
  """`cftrack eval --ablation association` (evaluation/ablation.py) replays R/detections.npz
  batch by batch: its 'full' variant is the run's own association, so its export is the run's
  tracking_results.json byte for byte and scores what the run scored; 'pixel' drops the depth
  and velocity terms on the same detections (the same boxes: only their ids can differ)."""
  from cftrack_jax.evaluation import ablation  # pylint: disable=g-import-not-at-top
  out, metrics, _ = noisy_run
  table = ablation.ablation_from_results(out, synth_root, 'v1.0-mini', SPLIT,
                                         variants=('full', 'pixel'), nusc=synth_nusc)
  full = out / 'ablation' / 'full'
  assert ((full / 'tracking_results.json').read_bytes() ==
          (out / 'tracking_results.json').read_bytes())
  assert not (full / 'detections.npz').exists() and not list(full.glob('*.partial'))
  assert table['full']['amota'] == pytest.approx(metrics['tracking']['amota'])
  assert table['full']['ids'] == metrics['tracking']['ids']
  pixel = json.loads((out / 'ablation' / 'pixel' / 'tracking_results.json').read_text())
  run = json.loads((out / 'tracking_results.json').read_text())
  boxes = lambda r: sorted((tok, tuple(b['translation'])) for tok, bs in r['results'].items()
                           for b in bs)
  assert boxes(pixel) == boxes(run)
  # The run's beta is 0 (the tracker's default): pixel + depth is pixel by construction, and
  # the table says so under it.
  track = ablation.run_track(out)
  assert track['beta'] == 0.0 and track['delta'] > 0
  assert ablation.same_as_pixel(track) == {'pixel_depth': 'beta is 0'}
  assert ablation.same_as_pixel(dict(beta=0.0, delta=0.0)).keys() == {
      'pixel_depth', 'pixel_velocity', 'full'}
  text = ablation.format_table({**table, 'pixel_depth': table['pixel']}, track)
  assert text.splitlines()[-1] == "pixel_depth: the run's beta is 0, so its cost is pixel's"
  assert ablation.format_table(table, track) == ablation.format_table(table)   # none shown
