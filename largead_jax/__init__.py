"""largead_jax: LargeAD image-to-LiDAR pretraining in JAX/Flax."""
__version__ = "0.1.0"
