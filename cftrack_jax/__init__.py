"""cftrack-jax: CFTrack (radar + camera 3D multi-object tracking) in JAX/Flax."""
