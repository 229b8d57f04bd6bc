"""Strict test configuration: float64 JAX, no implicit rank promotion."""

import jax

import synthesis  # noqa: F401  (enables x64 and registers the parameter pytrees)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
