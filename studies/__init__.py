"""Studies: experiments that choose or justify a default (`cftrack study ...`).

ablation.py defines the five association variants and replays a run's recorded detections
through each (`cftrack eval --ablation association`); association.py is the association study
on perturbed ground truth (`cftrack study association`, docs/association_study.md) and the
variants on perturbed ground truth (`cftrack study gt-ablation`); learn_association.py fits the
cost weights through the soft association (`cftrack study learn-association`). Each study's
settings are a config of studies/configs/ (its --config; --config.key=value overrides them);
cftrack_jax/cli/study.py names each study's module, whose run(args) runs it.
"""
