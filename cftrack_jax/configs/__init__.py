"""Experiment configs: one Python file each, `get_config()` -> ml_collections.ConfigDict."""
