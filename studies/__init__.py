"""Studies: experiments that choose or justify a default (`cftrack study ...`).

ablation.py defines the five association variants and replays a run's recorded detections
through each (`cftrack eval --ablation association`); association.py is the association study
on perturbed ground truth (`cftrack study association`, docs/association_study.md) and the
variants on perturbed ground truth (`cftrack study gt-ablation`); learn_association.py fits the
cost weights through the soft association (`cftrack study learn-association`). Their settings
are studies/configs/association.py.
"""

import importlib


def run(args) -> int:
  """`cftrack study NAME ...`: NAME's module's run(args) (cftrack_jax/cli.py _STUDIES names it)."""
  return int(importlib.import_module(args.study_module).run(args) or 0)
