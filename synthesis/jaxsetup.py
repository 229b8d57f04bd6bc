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
