"""Code that the tests share; no tests here (pytest collects only test_*.py).

annotations.py: devkit annotations as Boxes and the Frame of their camera image (decoding's
  shapes); camera_cases.py: moving objects before a static camera, as ground-truth scenes of the
  camera-mode tracker; scene_cases.py: hand-built cameras and detections of world-frame objects
  (scene mode's hand-offs); checkpoints.py: torch.save files built by hand and CenterFusion's
  state dicts by the inverse of the import mapping; results.py: nuScenes results that are the
  ground truth itself; toy_task.py: the tiny training Task (also a config file and a command).
"""
