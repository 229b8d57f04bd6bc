"""Plausibility checks on measured channels before any fit: units, stuck and saturated
sensors, a uniform time axis. Each raises ConfigError naming ``FILE:column``.
"""

from __future__ import annotations

import numpy as np

from runtime.errors import ConfigError

STUCK_RUN = 10  # consecutive identical readings of a noisy sensor: stuck (or saturated)
MAX_GAP = 1.5  # largest tolerated sampling interval, in median intervals
MIN_SAMPLES = 20


def check_range(where: str, values: np.ndarray, lo: float, hi: float, unit: str) -> None:
    """Every value in [lo, hi] ``unit``, else a units error (e.g. bar given for Pa)."""
    bad = np.flatnonzero((values < lo) | (values > hi))
    if bad.size:
        raise ConfigError(
            where,
            f"value {values[bad[0]]:.6g} at row {bad[0]} is outside [{lo:g}, {hi:g}] {unit}: "
            f"inconsistent units? (expected {unit})",
        )


def check_not_stuck(where: str, values: np.ndarray) -> None:
    """No run of STUCK_RUN identical consecutive readings (a stuck or saturated sensor:
    real readings carry noise)."""
    same = np.concatenate([[False], values[1:] == values[:-1]])
    run = 0
    for i, s in enumerate(same):
        run = run + 1 if s else 0
        if run + 1 >= STUCK_RUN:
            raise ConfigError(
                where,
                f"{STUCK_RUN} identical readings ({values[i]:.6g}) ending at row {i}: "
                "stuck or saturated sensor",
            )


def check_time(where: str, t: np.ndarray, *, period: float | None = None) -> float:
    """Strictly increasing, uniform time [s] (no gaps), at least MIN_SAMPLES rows; with
    ``period`` [s] the sampling interval must equal it within 1 %. Returns the interval."""
    if t.size < MIN_SAMPLES:
        raise ConfigError(where, f"{t.size} rows: data too short (need >= {MIN_SAMPLES})")
    dt = np.diff(t)
    if np.any(dt <= 0.0):
        raise ConfigError(
            where, f"time not strictly increasing at row {int(np.argmax(dt <= 0)) + 1}"
        )
    step = float(np.median(dt))
    if np.max(dt) > MAX_GAP * step:
        gap = int(np.argmax(dt))
        raise ConfigError(where, f"gap of {dt[gap]:.4g} s after t = {t[gap]:.6g} s in the log")
    if period is not None and abs(step - period) > 0.01 * period:
        raise ConfigError(
            where, f"sampling interval {step:.6g} s; expected one PWM period, {period:.6g} s"
        )
    return step
