"""Plant parameters: frozen dataclasses in SI units, loaded from TOML with provenance.

Every field carries its SI unit and the interval of admissible values in its metadata.
Files give each value as ``key = { value = 3.0, unit = "bar_g", source = "paper Sec. V" }``;
the loader converts to SI, checks the interval and keeps the source text as provenance.
Fields hold floats (or arrays of floats when a batch of plants is simulated), so
synthesis can register these classes as JAX pytrees and ``vmap`` over them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from runtime.errors import ConfigError
from runtime.units import to_si


def _p(unit: str, lo: float = -math.inf, hi: float = math.inf, *, open_lo=False, open_hi=False):
    """A parameter field: SI ``unit`` and admissible interval (closed unless told open)."""
    return field(
        metadata={"unit": unit, "lo": lo, "hi": hi, "open_lo": open_lo, "open_hi": open_hi}
    )


@dataclass(frozen=True)
class GasParams:
    """Air and the ambient, ISO 6358 reference state."""

    R: float = _p("J/(kg*K)", 0, open_lo=True)  # specific gas constant
    T: float = _p("K", 0, open_lo=True)  # gas temperature (supply and bladders)
    p0: float = _p("Pa", 0, open_lo=True)  # ambient pressure (absolute)
    kappa: float = _p("1", 1.0, 1.4)  # polytropic coefficient of the bladders, eq. (1)
    rho0: float = _p("kg/m3", 0, open_lo=True)  # ISO 6358 reference density
    T0: float = _p("K", 0, open_lo=True)  # ISO 6358 reference temperature


@dataclass(frozen=True)
class ValveParams:
    """One 2/2 switching valve (all four are identical), ISO 6358 flow with a PWM dead band."""

    C: float = _p("m3/(s*Pa)", 0, open_lo=True)  # sonic conductance
    b: float = _p("1", 0, 1, open_lo=True, open_hi=True)  # critical pressure ratio
    r_lam: float = _p("1", 0, 1, open_lo=True, open_hi=True)  # start of laminar band near r = 1
    a0: float = _p("1", 0, 1)  # dead band line dc < a0 + a1*mdot_f0, eq. (3) / Fig. 4
    a1: float = _p("s/kg", 0)
    f_pwm: float = _p("Hz", 0, open_lo=True)  # PWM frequency


@dataclass(frozen=True)
class SupplyParams:
    p_src: float = _p("Pa", 0, open_lo=True)  # source pressure (absolute)


@dataclass(frozen=True)
class BladderParams:
    """V_A(alpha) = V0 + V1*alpha + V2*alpha**2 and V_B(alpha) = V_A(-alpha)."""

    V0: float = _p("m3", 0, open_lo=True)
    V1: float = _p("m3/rad")
    V2: float = _p("m3/rad2")
    V_min: float = _p("m3", 0, open_lo=True)  # floor of V(alpha) (dead volume of tube + bladder)


@dataclass(frozen=True)
class BypassParams:
    """Bypass throttle from each bladder to ambient, eq. (14); ``enabled`` is 0 or 1."""

    enabled: float = _p("1", 0, 1)
    C: float = _p("m3/(s*Pa)", 0)
    b: float = _p("1", 0, 1, open_lo=True, open_hi=True)


@dataclass(frozen=True)
class ArmParams:
    """Arm eq. (4)-(5): gain, natural frequency, damping, transport delay; end stops."""

    k: float = _p("rad/Pa", 0, open_lo=True)
    omega0: float = _p("1/s", 0, open_lo=True)
    delta: float = _p("1", 0)
    delay: float = _p("s", 0, 0.05)
    alpha_stop: float = _p("rad", 0, open_lo=True)
    stop_omega: float = _p("1/s", 0, open_lo=True)  # natural frequency of the stop contact
    stop_zeta: float = _p("1", 0)  # damping ratio of the stop contact


@dataclass(frozen=True)
class FrictionParams:
    """LuGre joint friction, expressed as an equivalent pressure difference acting on eq. (5)."""

    Fs: float = _p("Pa", 0)  # stiction level
    Fc: float = _p("Pa", 0, open_lo=True)  # Coulomb level
    sigma0: float = _p("Pa/rad", 0, open_lo=True)  # bristle stiffness
    sigma1: float = _p("Pa*s/rad", 0)  # bristle damping
    vs: float = _p("rad/s", 0, open_lo=True)  # Stribeck velocity


@dataclass(frozen=True)
class PendulumParams:
    """Furuta pendulum eq. (6), Table I."""

    J2: float = _p("kg*m2", 0, open_lo=True)
    L1: float = _p("m", 0, open_lo=True)
    L2: float = _p("m", 0, open_lo=True)
    l2: float = _p("m", 0, open_lo=True)
    m2: float = _p("kg", 0, open_lo=True)
    d2: float = _p("N*m*s/rad", 0)
    g: float = _p("m/s2", 0, open_lo=True)


@dataclass(frozen=True)
class SensorParams:
    """Motion capture (200 Hz) and pressure sensors."""

    mocap_sigma: float = _p("rad", 0)
    mocap_latency: float = _p("s", 0, 0.005)
    pressure_sigma: float = _p("Pa", 0)


_GROUPS: dict[str, type] = {
    "gas": GasParams,
    "valve": ValveParams,
    "supply": SupplyParams,
    "bladder": BladderParams,
    "bypass": BypassParams,
    "arm": ArmParams,
    "friction": FrictionParams,
    "pendulum": PendulumParams,
    "sensors": SensorParams,
}


@dataclass(frozen=True)
class PlantParams:
    """The whole plant. ``provenance`` maps ``"group.key"`` to where the value came from."""

    gas: GasParams
    valve: ValveParams
    supply: SupplyParams
    bladder: BladderParams
    bypass: BypassParams
    arm: ArmParams
    friction: FrictionParams
    pendulum: PendulumParams
    sensors: SensorParams
    provenance: tuple[tuple[str, str], ...] = ()

    def replace(self, **dotted: float) -> PlantParams:
        """Copy with some values changed, by dotted key: ``p.replace(**{"arm.delay": 0.0})``."""
        groups = {name: getattr(self, name) for name in _GROUPS}
        for key, value in dotted.items():
            group, _, name = key.partition(".")
            if group not in groups or name not in _field_names(_GROUPS[group]):
                raise ConfigError(key, f"unknown parameter; groups are {sorted(_GROUPS)}")
            groups[group] = dataclasses.replace(groups[group], **{name: value})
        return PlantParams(**groups, provenance=self.provenance)

    def as_dict(self) -> dict[str, float]:
        """Flat ``{"group.key": value}`` in SI units."""
        return {
            f"{g}.{f.name}": getattr(getattr(self, g), f.name)
            for g, cls in _GROUPS.items()
            for f in dataclasses.fields(cls)
        }

    def digest(self) -> str:
        """SHA-256 of the SI values (hex), to tie artifacts to the plant they were made for."""
        text = json.dumps({k: float(v) for k, v in self.as_dict().items()}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()


def _field_names(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def check_field(key: str, cls: type, name: str, value: float) -> None:
    """Raise ConfigError naming ``key`` when ``value`` lies outside the admissible interval
    of field ``name`` of the parameter class ``cls`` (its metadata, SI units)."""
    meta = next(f.metadata for f in dataclasses.fields(cls) if f.name == name)
    _check_range(key, value, meta)


def check_laminar_band(prefix: str, valve: ValveParams, *ratios: float) -> None:
    """The laminar band must start above every critical pressure ratio it is used with
    (the valve's b and, in the plant, the bypass's), else ISO 6358 is not C1 there.

    Raises:
        ConfigError: naming ``<prefix>.r_lam``.
    """
    for b in (valve.b, *ratios):
        if not valve.r_lam > b:
            raise ConfigError(
                f"{prefix}.r_lam",
                f"{valve.r_lam:g} must exceed the critical pressure ratio {b:g}",
            )


def _check_range(key: str, value: float, meta: dict[str, Any]) -> None:
    lo, hi = meta["lo"], meta["hi"]
    too_low = value <= lo if meta["open_lo"] else value < lo
    too_high = value >= hi if meta["open_hi"] else value > hi
    if too_low or too_high:
        left = "(" if meta["open_lo"] else "["
        right = ")" if meta["open_hi"] else "]"
        raise ConfigError(
            key,
            f"value {value:g} {meta['unit']} is outside the allowed {left}{lo:g}, {hi:g}{right}",
        )


def _parse_entry(key: str, entry: Any, meta: dict[str, Any]) -> tuple[float, str]:
    if not isinstance(entry, dict):
        raise ConfigError(
            key, f'expected {{ value = ..., unit = "{meta["unit"]}" }}, got {entry!r}'
        )
    unknown = set(entry) - {"value", "unit", "source"}
    if unknown:
        raise ConfigError(key, f"unknown field(s) {sorted(unknown)}; allowed: value, unit, source")
    for required in ("value", "unit"):
        if required not in entry:
            raise ConfigError(key, f"missing '{required}'")
    value = entry["value"]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(key, f"value must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(key, f"value must be finite, got {value!r}")
    si = to_si(key, value, str(entry["unit"]), meta["unit"])
    _check_range(key, si, meta)
    return si, str(entry.get("source", "unspecified"))


def params_from_mapping(data: dict[str, Any]) -> PlantParams:
    """Build and validate :class:`PlantParams` from a parsed TOML mapping.

    Raises:
        ConfigError: on an unknown or missing group or key, a unit that does not fit the
            quantity, a non-finite value or a value outside its admissible interval.
    """
    unknown = set(data) - set(_GROUPS)
    if unknown:
        raise ConfigError(sorted(unknown)[0], f"unknown group; allowed: {sorted(_GROUPS)}")
    groups, provenance = {}, []
    for gname, cls in _GROUPS.items():
        if gname not in data:
            raise ConfigError(gname, "missing group")
        table = data[gname]
        names = _field_names(cls)
        extra = set(table) - set(names)
        if extra:
            raise ConfigError(f"{gname}.{sorted(extra)[0]}", f"unknown key; allowed: {names}")
        values = {}
        for f in dataclasses.fields(cls):
            key = f"{gname}.{f.name}"
            if f.name not in table:
                raise ConfigError(key, f"missing key (unit {f.metadata['unit']})")
            values[f.name], source = _parse_entry(key, table[f.name], f.metadata)
            provenance.append((key, source))
        groups[gname] = cls(**values)
    check_laminar_band("valve", groups["valve"], groups["bypass"].b)
    friction = groups["friction"]
    if friction.Fs < friction.Fc:
        raise ConfigError("friction.Fs", "stiction level Fs must be >= Coulomb level Fc")
    return PlantParams(**groups, provenance=tuple(provenance))


def load_params(path: str | Path | None = None) -> PlantParams:
    """Load plant parameters from a TOML file; ``None`` gives the shipped reference set."""
    if path is None:
        text = resources.files("runtime").joinpath("data/reference_plant.toml").read_text()
        origin = "reference_plant.toml"
    else:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(str(path), "parameter file not found")
        text, origin = path.read_text(), str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(origin, f"not valid TOML: {exc}") from None
    return params_from_mapping(data)


def reference_params() -> PlantParams:
    """The reference plant of PLANT.md (paper values plus documented assumptions)."""
    return load_params(None)
