"""Unit conversion at the edges: files and plots may use bar, degrees, litres; code uses SI.

Each quantity declares its SI unit (a canonical string such as ``"Pa"``); a file value
names its unit and is converted with :func:`to_si`. Gauge pressure (``"bar_g"``) is
converted to absolute with the standard atmosphere.
"""

from __future__ import annotations

import math

from runtime.errors import ConfigError

P_ATM = 101325.0  # Pa, standard atmosphere used for gauge pressures
BAR = 1e5  # Pa, one bar
RAD_PER_DEG = math.pi / 180.0  # degrees -> radians: angle_rad = angle_deg * RAD_PER_DEG
DEG_PER_RAD = 180.0 / math.pi  # radians -> degrees: angle_deg = angle_rad * DEG_PER_RAD
LITRE_PER_SECOND_BAR = 1e-3 / BAR  # one l/(s*bar) (valve conductance C) in m^3/(s*Pa)

# SI unit -> {accepted unit: (factor, offset)}; value_si = value * factor + offset
_CONVERSIONS: dict[str, dict[str, tuple[float, float]]] = {
    "Pa": {
        "Pa": (1.0, 0.0),
        "kPa": (1e3, 0.0),
        "bar": (BAR, 0.0),
        "bar_g": (BAR, P_ATM),
        "Pa_g": (1.0, P_ATM),
    },
    "Pa/rad": {"Pa/rad": (1.0, 0.0), "bar/rad": (BAR, 0.0), "bar/deg": (BAR / RAD_PER_DEG, 0.0)},
    "Pa*s/rad": {"Pa*s/rad": (1.0, 0.0), "bar*s/rad": (BAR, 0.0)},
    "rad": {"rad": (1.0, 0.0), "deg": (RAD_PER_DEG, 0.0)},
    "rad/s": {"rad/s": (1.0, 0.0), "deg/s": (RAD_PER_DEG, 0.0)},
    "rad/Pa": {"rad/Pa": (1.0, 0.0), "rad/bar": (1.0 / BAR, 0.0)},
    "m3": {"m3": (1.0, 0.0), "l": (1e-3, 0.0), "cm3": (1e-6, 0.0)},
    "m3/rad": {"m3/rad": (1.0, 0.0), "l/rad": (1e-3, 0.0)},
    "m3/rad2": {"m3/rad2": (1.0, 0.0), "l/rad2": (1e-3, 0.0)},
    "m3/(s*Pa)": {"m3/(s*Pa)": (1.0, 0.0), "l/(s*bar)": (LITRE_PER_SECOND_BAR, 0.0)},
    "s": {"s": (1.0, 0.0), "ms": (1e-3, 0.0)},
    "Hz": {"Hz": (1.0, 0.0), "1/s": (1.0, 0.0)},  # cycles (or flips) per second
    "1/s": {"1/s": (1.0, 0.0), "rad/s": (1.0, 0.0)},
    "s/kg": {"s/kg": (1.0, 0.0)},
    "K": {"K": (1.0, 0.0)},
    "kg/m3": {"kg/m3": (1.0, 0.0)},
    "J/(kg*K)": {"J/(kg*K)": (1.0, 0.0)},
    "kg*m2": {"kg*m2": (1.0, 0.0)},
    "kg": {"kg": (1.0, 0.0), "g": (1e-3, 0.0)},
    "m": {"m": (1.0, 0.0), "mm": (1e-3, 0.0)},
    "m/s2": {"m/s2": (1.0, 0.0)},
    "N*m*s/rad": {"N*m*s/rad": (1.0, 0.0)},
    "1": {"1": (1.0, 0.0)},
}


def to_si(key: str, value: float, unit: str, si_unit: str) -> float:
    """Convert ``value`` given in ``unit`` to ``si_unit``.

    Raises:
        ConfigError: naming ``key`` when the unit is not a string accepted for that quantity,
            or when the value is not finite in SI (e.g. 1e308 bar overflows to inf Pa).
    """
    accepted = _CONVERSIONS[si_unit]
    if not isinstance(unit, str) or unit not in accepted:
        shown = repr(unit) if isinstance(unit, str) else f"{type(unit).__name__} {unit!r:.40}"
        raise ConfigError(key, f"unit {shown} is not allowed here; use one of {sorted(accepted)}")
    factor, offset = accepted[unit]
    try:
        si = float(value) * factor + offset
    except OverflowError:
        raise ConfigError(
            key, f"an integer too large for a float ({unit}); give a finite value"
        ) from None
    if not math.isfinite(si):
        raise ConfigError(
            key, f"{value!r:.40} {unit} is not a finite quantity in {si_unit}; give a finite value"
        )
    return si


def accepted_units(si_unit: str) -> list[str]:
    """The units a file may use for a quantity whose SI unit is ``si_unit``."""
    return sorted(_CONVERSIONS[si_unit])
