"""Strict test configuration: float64 JAX, no implicit rank promotion."""

import jax

from synthesis.jaxsetup import enable_float64

enable_float64()
jax.config.update("jax_numpy_rank_promotion", "raise")
