"""Studies: experiments that choose or justify a default (`cftrack study ...`).

ablation.py replays a run's recorded detections through each association variant (`cftrack eval
--ablation association`); association.py is the association study on perturbed ground truth
(docs/association_study.md); learn_association.py fits the cost weights through the soft
association.
"""
