"""Synthetic data sources for tests and benchmarks."""
from .synthetic import synthetic_lidar
