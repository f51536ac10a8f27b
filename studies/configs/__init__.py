"""Study configs (studies/, `cftrack study ...`): one Python file each, `get_config()`.

Not experiment configs: they hold a study's settings (noise, seeds, grids) and the tracker
settings it keeps fixed, not a model and its training (tests/configs/test_configs.py checks
cftrack_jax/configs/*.py).
"""
