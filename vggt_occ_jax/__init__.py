"""VGGT-Occ in JAX/Flax: camera-only 3D semantic occupancy prediction."""

__version__ = '0.1.0'
