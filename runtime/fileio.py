"""Reading the workbench's text files strictly: UTF-8 only, no duplicate keys, no NaN.

Every file kind (plant, scenario, study, artifact, telemetry metadata) is read through
these functions, so a malformed file is one :class:`~runtime.errors.ConfigError` naming
the file (and the key), never a traceback. TOML forbids duplicate keys itself (tomllib
refuses them); JSON does not, and Python's ``json`` keeps the last one silently, which
would let an appended ``"alpha_max": 1.6`` relax a safety limit. Here it is refused.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

from runtime.errors import ConfigError


def read_text(path: str | Path, *, what: str = "file") -> str:
    """The contents of ``path`` as UTF-8 text; a missing, unreadable or binary file is a
    ConfigError naming it."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(str(path), f"{what} not found")
    try:
        return path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(str(path), f"{what} unreadable: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            str(path), f"{what} is not UTF-8 text (byte {exc.start}): give the text file"
        ) from None


MAX_INT_DIGITS = 4300  # Python's int/str conversion limit; the loaders range-check the rest


def _finite_float(origin: str):
    def hook(token: str) -> float:
        value = float(token)
        if not math.isfinite(value):
            raise ConfigError(origin, f"number {token} overflows a float")
        return value

    return hook


def _bounded_int(origin: str):
    def hook(token: str) -> int:
        if len(token.lstrip("-")) > MAX_INT_DIGITS:
            raise ConfigError(origin, f"integer of {len(token)} digits is out of range")
        return int(token)

    return hook


def parse_toml(text: str, origin: str) -> dict:
    """Parse TOML text (duplicate keys are refused by the TOML grammar; floats that
    overflow, ``1e400``, are refused here)."""
    try:
        return tomllib.loads(text, parse_float=_finite_float(origin))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(origin, f"not valid TOML: {exc}") from None
    except ConfigError:
        raise
    except ValueError as exc:  # e.g. an integer of more than 4,300 digits
        raise ConfigError(origin, f"not valid TOML: {exc}") from None


def read_toml(path: str | Path, *, what: str = "file") -> dict:
    """Read and parse a UTF-8 TOML file; every failure is a ConfigError naming it."""
    return parse_toml(read_text(path, what=what), str(path))


def _no_duplicates(origin: str):
    def hook(pairs: list[tuple[str, Any]]) -> dict:
        out: dict = {}
        for key, value in pairs:
            if key in out:
                raise ConfigError(origin, f"duplicate key {key!r}: each key may appear once")
            out[key] = value
        return out

    return hook


def _no_constant(origin: str):
    def hook(token: str):
        raise ConfigError(origin, f"non-finite number {token} is not allowed")

    return hook


def parse_json(text: str, origin: str) -> Any:
    """Parse JSON refusing duplicate object keys, NaN/Infinity, floats that overflow
    (``1e400``) and integers of more than :data:`MAX_INT_DIGITS` digits; ConfigError
    naming ``origin`` on any failure."""
    try:
        return json.loads(
            text,
            object_pairs_hook=_no_duplicates(origin),
            parse_constant=_no_constant(origin),
            parse_float=_finite_float(origin),
            parse_int=_bounded_int(origin),
        )
    except json.JSONDecodeError as exc:
        raise ConfigError(origin, f"not valid JSON: {exc}") from None
    except RecursionError:
        raise ConfigError(origin, "not valid JSON: nested too deeply") from None


def json_ready(value: Any) -> Any:
    """``value`` as plain JSON types (arrays via ``tolist``), every non-finite float
    replaced by None; a dict entry so replaced (or a list holding one) gets
    ``<key>_reason`` next to it ("non-finite value") unless the dict has one already."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            out[str(k)] = json_ready(v)
            if f"{k}_reason" not in value and not isinstance(v, dict) and _has_nonfinite(v):
                out[f"{k}_reason"] = "non-finite value"
        return out
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _has_nonfinite(v: Any) -> bool:
    if hasattr(v, "tolist"):
        v = v.tolist()
    if isinstance(v, list | tuple):
        return any(_has_nonfinite(x) for x in v)
    return isinstance(v, float) and not math.isfinite(v)


def dumps_json(value: Any) -> str:
    """Strict JSON text of ``json_ready(value)`` (no NaN or Infinity tokens), indented."""
    return json.dumps(json_ready(value), indent=2, allow_nan=False)


def write_json(path: str | Path, value: Any) -> None:
    """Write ``dumps_json(value)`` and a newline to ``path``."""
    Path(path).write_text(dumps_json(value) + "\n", encoding="utf-8")
