"""Validation helpers for TOML configuration files (scenarios, studies).

Every helper takes the parsed table, the dotted key of that table and the entry name,
and raises :class:`~runtime.errors.ConfigError` naming ``key.name``, the value received
and what is allowed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from runtime.errors import ConfigError
from runtime.units import to_si


def get_table(data: dict, key: str, allowed: set[str], *, required=True) -> dict:
    """The table at dotted ``key`` with only ``allowed`` keys (``{}`` if optional and absent)."""
    node: Any = data
    for part in key.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    if node is None and not required:
        return {}
    if not isinstance(node, dict):
        raise ConfigError(key, "missing table")
    extra = set(node) - allowed
    if extra:
        raise ConfigError(f"{key}.{sorted(extra)[0]}", f"unknown key; allowed: {sorted(allowed)}")
    return node


def get_number(
    table: dict, key: str, name: str, *, lo=-math.inf, hi=math.inf, default=None
) -> float:
    """A finite number in [lo, hi] (``default`` if absent and given)."""
    full = f"{key}.{name}"
    value = table.get(name, default)
    if value is None:
        raise ConfigError(full, "missing")
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(full, f"{value!r} is not a finite number")
    if not lo <= value <= hi:
        raise ConfigError(full, f"{value!r} is outside [{lo:g}, {hi:g}]")
    return float(value)


def get_integer(table: dict, key: str, name: str, *, lo: int, hi: int, default=None) -> int:
    """An integer in [lo, hi] (``default`` if absent and given)."""
    value = table.get(name, default)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ConfigError(f"{key}.{name}", f"{value!r} is not an integer in [{lo}, {hi}]")
    return value


def get_quantity(
    table: dict, key: str, name: str, si_unit: str, *, lo=-math.inf, hi=math.inf, default=None
):
    """``{ value, unit }`` converted to ``si_unit`` and checked against [lo, hi] (SI)."""
    full = f"{key}.{name}"
    entry = table.get(name)
    if entry is None:
        if default is None:
            raise ConfigError(full, f'missing (give {{ value = ..., unit = "{si_unit}" }})')
        return default
    if not isinstance(entry, dict) or set(entry) - {"value", "unit"} or "value" not in entry:
        raise ConfigError(full, f"expected {{ value = ..., unit = ... }}, got {entry!r}")
    value = get_number(entry, full, "value")
    si = to_si(full, value, str(entry.get("unit", si_unit)), si_unit)
    if not lo <= si <= hi:
        raise ConfigError(full, f"{si:g} {si_unit} is outside [{lo:g}, {hi:g}] {si_unit}")
    return si


def get_vector(table: dict, key: str, name: str, n: int) -> np.ndarray:
    """A list of ``n`` finite numbers as an array."""
    full = f"{key}.{name}"
    value = table.get(name)
    if not isinstance(value, list) or len(value) != n:
        raise ConfigError(full, f"expected a list of {n} numbers, got {value!r}")
    if not all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value
    ):
        raise ConfigError(full, f"entries must be finite numbers, got {value!r}")
    return np.asarray(value, dtype=float)


def get_choice(table: dict, key: str, name: str, allowed, default=None) -> Any:
    """One of ``allowed`` (``default`` if absent)."""
    value = table.get(name, default)
    if value not in allowed:
        raise ConfigError(f"{key}.{name}", f"{value!r} is not one of {list(allowed)}")
    return value


def weight_matrix(key: str, value: Any, n: int, *, definite: bool) -> np.ndarray:
    """A finite symmetric (n, n) matrix, positive definite or semidefinite (a scalar is 1x1)."""
    kind = "positive definite" if definite else "positive semidefinite"
    try:
        mat = np.atleast_2d(np.asarray(value, dtype=float))
    except (TypeError, ValueError):
        raise ConfigError(key, f"expected a {n}x{n} {kind} matrix, got {value!r}") from None
    if mat.shape != (n, n):
        raise ConfigError(key, f"expected shape ({n}, {n}), got {mat.shape}")
    if not np.all(np.isfinite(mat)):
        raise ConfigError(key, f"contains non-finite entries {mat.tolist()}; give finite numbers")
    if not np.allclose(mat, mat.T, rtol=1e-12, atol=0.0):
        raise ConfigError(key, f"must be symmetric, got {mat.tolist()}")
    eig_min = float(np.linalg.eigvalsh(mat).min())
    tol = 1e-12 * max(1.0, float(np.abs(mat).max()))
    if (definite and eig_min <= tol) or (not definite and eig_min < -tol):
        raise ConfigError(
            key, f"must be {kind}; smallest eigenvalue {eig_min:.3g} of {mat.tolist()}"
        )
    return mat
