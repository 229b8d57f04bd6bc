"""Strict test configuration: float64 JAX, no implicit rank promotion."""

import os

import jax

from synthesis.jaxsetup import enable_float64

# `synthesize run` persists compiled programs in the user's cache; not from the suite
os.environ.setdefault("SOFTARM_JAX_CACHE", "off")
enable_float64()
jax.config.update("jax_numpy_rank_promotion", "raise")
