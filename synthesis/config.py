"""Validation helpers for TOML configuration files (scenarios, studies).

Every helper takes the parsed table, the dotted key of that table and the entry name,
and raises :class:`~runtime.errors.ConfigError` naming ``key.name``, the value received
and what is allowed.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import ConfigError
from runtime.fileio import read_toml
from runtime.units import accepted_units, to_si


def read_config(path: str | Path, *, what: str) -> dict:
    """Read a UTF-8 TOML configuration file (runtime.fileio); every failure, an integer
    beyond Python's digit limit included, is a ConfigError naming the file."""
    try:
        return read_toml(path, what=what)
    except ConfigError:
        raise
    except ValueError as exc:  # tomllib's int() past sys.get_int_max_str_digits, a NUL in a path
        raise ConfigError(str(path), f"{what} unreadable: {exc}") from None


def get_table(data: dict, key: str, allowed: set[str], *, required=True) -> dict:
    """The table at dotted ``key`` with only ``allowed`` keys (``{}`` if optional and absent)."""
    node: Any = data
    for part in key.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    if node is None and not required:
        return {}
    if node is None:
        raise ConfigError(key, f"missing table [{key}]")
    if not isinstance(node, dict):
        raise ConfigError(key, f"expected a table [{key}], got {show(node)}")
    extra = set(node) - allowed
    if extra:
        raise ConfigError(f"{key}.{sorted(extra)[0]}", f"unknown key; allowed: {sorted(allowed)}")
    return node


def show(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, for messages about hostile input."""
    try:
        text = repr(value)
    except ValueError:  # an integer beyond Python's digit limit for str()
        return "an integer with too many digits"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _finite(value: Any) -> float | None:
    """``value`` as a finite float, or None for a bool, a non-number, NaN/inf or an
    integer too large for a float."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None


def get_number(
    table: dict, key: str, name: str, *, lo=-math.inf, hi=math.inf, default=None
) -> float:
    """A finite number in [lo, hi] (``default`` if absent and given). Only for
    dimensionless numbers: a quantity with a unit is read with :func:`get_quantity`."""
    full = f"{key}.{name}"
    value = table.get(name, default)
    if value is None:
        raise ConfigError(full, "missing")
    return check_number(full, value, lo=lo, hi=hi)


def check_number(full: str, value: Any, *, lo=-math.inf, hi=math.inf) -> float:
    """``value`` (an entry named ``full``) as a finite number in [lo, hi]."""
    number = _finite(value)
    if number is None:
        raise ConfigError(full, f"{show(value)} is not a finite number")
    if not lo <= number <= hi:
        raise ConfigError(full, f"{show(value)} is outside [{lo:g}, {hi:g}]")
    return number


def get_integer(table: dict, key: str, name: str, *, lo: int, hi: int, default=None) -> int:
    """An integer in [lo, hi] (``default`` if absent and given)."""
    value = table.get(name, default)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ConfigError(f"{key}.{name}", f"{show(value)} is not an integer in [{lo}, {hi}]")
    return value


def _unit_entry(table: dict, full: str, name: str, si_unit: str) -> tuple[Any, str]:
    entry = table.get(name)
    example = f'{{ value = ..., unit = "{si_unit}" }}'
    if not isinstance(entry, dict):
        raise ConfigError(
            full, f"expected {example} (units: {accepted_units(si_unit)}), got {show(entry)}"
        )
    extra = set(entry) - {"value", "unit"}
    if extra:
        raise ConfigError(f"{full}.{sorted(extra)[0]}", "unknown key; allowed: value, unit")
    if "value" not in entry:
        raise ConfigError(full, f"missing 'value'; expected {example}")
    if "unit" not in entry:  # never SI by default: 0.04 (bar) must not become 0.04 Pa
        raise ConfigError(
            full,
            f"missing 'unit' for {show(entry['value'])}; a quantity needs its unit, one of "
            f"{accepted_units(si_unit)}",
        )
    return entry["value"], entry["unit"]


def get_quantity(
    table: dict, key: str, name: str, si_unit: str, *, lo=-math.inf, hi=math.inf, default=None
):
    """``{ value, unit }`` converted to ``si_unit`` and checked against [lo, hi] (SI).

    The unit is required: a bare number, or a table without ``unit``, is refused, so no
    value silently means SI. ``default`` (SI) applies only when the entry is absent.
    """
    full = f"{key}.{name}"
    if table.get(name) is None:
        if default is None:
            raise ConfigError(full, f'missing (give {{ value = ..., unit = "{si_unit}" }})')
        return default
    value, unit = _unit_entry(table, full, name, si_unit)
    return _in_range(full, _to_si(full, value, unit, si_unit), si_unit, lo, hi)


def get_quantity_list(
    table: dict,
    key: str,
    name: str,
    si_unit: str,
    *,
    lo=-math.inf,
    hi=math.inf,
    length: int | None = None,
    default=None,
) -> tuple[float, ...]:
    """``{ value = [...], unit }``: a list of quantities (``length`` of them when given)
    converted to ``si_unit``, each in [lo, hi] (SI). ``default`` applies when absent."""
    full = f"{key}.{name}"
    if table.get(name) is None:
        if default is None:
            raise ConfigError(full, f'missing (give {{ value = [...], unit = "{si_unit}" }})')
        return tuple(default)
    values, unit = _unit_entry(table, full, name, si_unit)
    if not isinstance(values, list) or (length is not None and len(values) != length):
        size = "a list" if length is None else f"a list of {length} numbers"
        raise ConfigError(f"{full}.value", f"expected {size}, got {show(values)}")
    return tuple(
        _in_range(f"{full}[{i}]", _to_si(f"{full}[{i}]", v, unit, si_unit), si_unit, lo, hi)
        for i, v in enumerate(values)
    )


def _to_si(full: str, value: Any, unit: Any, si_unit: str) -> float:
    number = _finite(value)
    if number is None:
        raise ConfigError(full, f"{show(value)} is not a finite number")
    return to_si(full, number, unit, si_unit)


def _in_range(full: str, si: float, si_unit: str, lo: float, hi: float) -> float:
    if not lo <= si <= hi:
        raise ConfigError(full, f"{si:g} {si_unit} is outside [{lo:g}, {hi:g}] {si_unit}")
    return si


def get_vector(table: dict, key: str, name: str, n: int) -> np.ndarray:
    """A list of ``n`` finite numbers as an array."""
    full = f"{key}.{name}"
    value = table.get(name)
    if not isinstance(value, list) or len(value) != n:
        raise ConfigError(full, f"expected a list of {n} numbers, got {show(value)}")
    if any(_finite(v) is None for v in value):
        raise ConfigError(full, f"entries must be finite numbers, got {show(value)}")
    return np.asarray(value, dtype=float)


def get_choice(table: dict, key: str, name: str, allowed, default=None) -> Any:
    """One of ``allowed`` (``default`` if absent)."""
    value = table.get(name, default)
    if not isinstance(value, str | type(default)) or value not in allowed:
        raise ConfigError(f"{key}.{name}", f"{show(value)} is not one of {list(allowed)}")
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
