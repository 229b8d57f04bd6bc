"""Strict test configuration: float64 JAX, no implicit rank promotion, and hypothesis with
no example database (every test is derandomized: a case stored by one machine's run must not
decide another's)."""

import os

import jax
from hypothesis import settings

from synthesis.jaxsetup import enable_float64

# `synthesize run` persists compiled programs in the user's cache; not from the suite
os.environ.setdefault("SOFTARM_JAX_CACHE", "off")
enable_float64()
jax.config.update("jax_numpy_rank_promotion", "raise")

settings.register_profile("workbench", database=None)
settings.load_profile("workbench")
