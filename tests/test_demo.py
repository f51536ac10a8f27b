"""`cftrack demo` end to end in CI-sized settings: data -> train -> track -> eval -> pictures."""

import json

from eval import demo

# A few steps only: an untrained network scores below the default thresholds, so the test
# lowers them to export its (poor) detections; the devkit then evaluates a real submission.
CI_OVERRIDES = ('--config.batch_size=2', '--config.train.eval_every=0',
                '--config.train.checkpoint_every=4', '--config.track.track_thresh=0.0',
                '--config.track.new_thresh=0.0', '--config.track.pre_thresh=0.0')


def test_demo_end_to_end(synth_root, tmp_path):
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
