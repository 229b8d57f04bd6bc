"""Strict test configuration: float64 JAX, no implicit rank promotion, and hypothesis with
no example database (every test is derandomized: a case stored by one machine's run must not
decide another's)."""

import atexit
import os
import shutil
import tempfile

import jax
from hypothesis import settings

from synthesis.jaxsetup import compilation_cache_dir, enable_compilation_cache, enable_float64

# Compiled programs persist in a cache of this session alone (never the user's cache, never
# kept): the suite's processes, and its many closures over the same closed loop, then
# compile each program once. Subprocesses (`synthesize run`, dask workers) inherit it.
if "SOFTARM_JAX_CACHE" not in os.environ:  # a cache the caller chose (or "off") stays theirs
    _cache = tempfile.mkdtemp(prefix="softarm-test-jax-")
    os.environ["SOFTARM_JAX_CACHE"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
enable_compilation_cache(compilation_cache_dir())
enable_float64()
jax.config.update("jax_numpy_rank_promotion", "raise")

settings.register_profile("workbench", database=None)
settings.load_profile("workbench")
