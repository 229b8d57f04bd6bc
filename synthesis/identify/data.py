"""Identification data: the valve samples and arm series, read from CSV files and the
runtime's MCAP telemetry (channel ``/tick``), written back as CSV.

Units are SI throughout (Pa absolute, kg/s, rad, s). Every reader raises ConfigError naming
the file, column or field at fault, so a bad file exits 2 with a message, never a traceback.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.errors import ConfigError
from runtime.fileio import read_text
from runtime.telemetry import MCAP_MAGIC, TICK_TOPIC, read_log

VALVE_COLUMNS = ("dc", "p_up", "p_down", "mdot")
ARM_COLUMNS = ("t", "dp", "alpha")
MCAP_FIELDS = ("t", "p_a", "p_b", "alpha")


@dataclass(frozen=True)
class ValveData:
    """Static valve samples, each (n,): duty [-], p_up, p_down [Pa abs], mdot [kg/s]."""

    dc: np.ndarray
    p_up: np.ndarray
    p_down: np.ndarray
    mdot: np.ndarray

    def columns(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in VALVE_COLUMNS}


@dataclass(frozen=True)
class ArmData:
    """Arm time series, each (n,): time [s], Delta p = p_A - p_B [Pa], alpha [rad]."""

    t: np.ndarray
    dp: np.ndarray
    alpha: np.ndarray

    def columns(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in ARM_COLUMNS}


def finite_column(name: str, values) -> np.ndarray:
    """(n,) float array, or ConfigError naming the column if a value is missing/non-finite."""
    array = np.asarray(values, dtype=float)
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        raise ConfigError(name, f"{bad.size} missing or non-finite value(s), first at row {bad[0]}")
    return array


def read_csv_columns(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The ``required`` columns of a CSV file with a header row, as (n,) float arrays.

    Extra columns are ignored. Raises ConfigError naming the file (missing, empty) or the
    first missing column or the column holding a value that is not a finite number.
    """
    if path.is_file() and path.read_bytes()[:8] == MCAP_MAGIC:
        raise ConfigError(str(path), "is an MCAP telemetry log, not CSV: give it a .mcap name")
    text = read_text(path)
    try:
        rows = [row for row in csv.reader(io.StringIO(text, newline="")) if row]
    except csv.Error as exc:
        raise ConfigError(str(path), f"not a CSV file: {exc}") from None
    if not rows:
        raise ConfigError(str(path), "empty file (expected a header row)")
    header = [h.strip() for h in rows[0]]
    missing = [name for name in required if name not in header]
    if missing:
        raise ConfigError(
            f"{path.name}:{missing[0]}", f"missing column(s) {missing}; header is {header}"
        )
    out = {}
    for name in required:
        j = header.index(name)
        try:
            values = [float(row[j]) for row in rows[1:]]
        except (ValueError, IndexError):
            raise ConfigError(f"{path.name}:{name}", "a value is not a number") from None
        out[name] = finite_column(f"{path.name}:{name}", values)
    return out


def write_csv(path: Path, columns: dict[str, np.ndarray]) -> None:
    """Write equal-length (n,) columns with a header row (full float precision)."""
    names = list(columns)
    table = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    np.savetxt(path, table, delimiter=",", header=",".join(names), comments="", fmt="%.17g")


def read_valve_csv(path: Path) -> ValveData:
    """Valve samples from CSV columns dc [-], p_up, p_down [Pa abs], mdot [kg/s]."""
    return ValveData(**read_csv_columns(path, VALVE_COLUMNS))


def read_arm_csv(path: Path) -> ArmData:
    """Arm series from CSV columns t [s], dp [Pa], alpha [rad]."""
    return ArmData(**read_csv_columns(path, ARM_COLUMNS))


def read_arm_mcap(path: Path) -> ArmData:
    """Arm series from a runtime telemetry log: channel ``/tick`` with t, p_a, p_b, alpha.

    Raises:
        ConfigError: the file is not a telemetry log, has no ``/tick`` channel, or its
            ticks lack one of the fields or hold non-finite values in them.
    """
    log = read_log(path)
    missing = [name for name in MCAP_FIELDS if name not in log.fields]
    if missing:
        raise ConfigError(f"{TICK_TOPIC}.{missing[0]}", f"field(s) {missing} not in the log")
    ticks = {name: finite_column(f"{TICK_TOPIC}.{name}", log.ticks[name]) for name in MCAP_FIELDS}
    return ArmData(t=ticks["t"], dp=ticks["p_a"] - ticks["p_b"], alpha=ticks["alpha"])
