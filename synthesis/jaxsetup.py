"""JAX set-up of the design side, switched on explicitly, never at import.

Importing ``synthesis`` changes nothing in jax. The design side computes in float64 (the
plant's pressures, ~1e5 Pa, beside angles of ~1e-3 rad, lose the small terms in float32),
so the ``synthesize`` command calls :func:`enable_float64` before it builds any array, and
so does a program that uses the library directly. The jax entry points
(``simulate_closed_loop``, ``rollout``, ``linearize``, the jax QP) call
:func:`require_float64`, which refuses to compute in float32 rather than silently
giving different numbers.
"""

from __future__ import annotations


def enable_float64() -> None:
    """Switch jax to float64 (process-wide; call before creating jax arrays)."""
    import jax  # here, not at import: the CLI installs its signal handlers before jax loads

    jax.config.update("jax_enable_x64", True)


def require_float64() -> None:
    """Raise RuntimeError unless :func:`enable_float64` was called."""
    import jax

    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            "synthesis computes in float64: call synthesis.jaxsetup.enable_float64() "
            "before using it (the synthesize command does)"
        )


CACHE_ENV = "SOFTARM_JAX_CACHE"  # a directory, or "off"


def compilation_cache_dir() -> str | None:
    """Where compiled jax programs persist across processes: ``$SOFTARM_JAX_CACHE`` when
    set ("off" or empty: none), else ``$XDG_CACHE_HOME/softarm-workbench/jax`` (XDG's
    default ``~/.cache``). A user cache, not an output: it is outside ``--out`` on purpose
    (README "Compilation cache")."""
    import os
    from pathlib import Path

    given = os.environ.get(CACHE_ENV)
    if given is not None:
        return None if given.strip().lower() in ("", "off") else given
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return str(Path(base) / "softarm-workbench" / "jax")


def enable_compilation_cache(path: str | None) -> None:
    """Persist every compiled program under ``path`` (None: leave jax as it is), so that a
    law shape compiles once per machine (per worker: once per node), not once per process."""
    import jax

    if path is None:
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
