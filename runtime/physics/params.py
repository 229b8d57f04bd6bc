"""Plant parameters: frozen dataclasses in SI units, loaded from TOML with provenance.

Every field carries its SI unit and the interval of admissible values in its metadata:
finite physical bounds (a sonic conductance up to 100 l/(s*bar), a source up to 20 bar
absolute, ...), so a value that overflows in SI or no plant could have is refused.
Files give each value as ``key = { value = 3.0, unit = "bar_g", source = "paper Sec. V" }``;
the loader converts to SI, checks the interval and keeps the source text as provenance.
An entry may add ``ci95 = [lo, hi]`` (its 95 % interval, in the entry's unit, lo <= value
<= hi): kept in SI in the provenance under ``"<group>.<key>.ci95"`` (:func:`ci95_of`).
A field with a default (``bypass.C_leak``) may be left out of a file or of flat SI values:
it then takes its default, which is the behaviour before the field existed, and while it
holds its default it enters neither :meth:`PlantParams.stored_dict` (an artifact's
``meta.plant``) nor :meth:`PlantParams.digest`, so earlier artifacts and digests stay valid
and new ones of such plants are unchanged.
Across fields: the laminar band above every critical ratio, stiction >= Coulomb friction,
the source above ambient. :func:`params_from_si` applies the same checks to flat SI values
(an artifact's ``meta.plant``).
Fields hold floats (or arrays of floats when a batch of plants is simulated), so
synthesis can register these classes as JAX pytrees and ``vmap`` over them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from runtime.errors import ConfigError
from runtime.fileio import parse_toml, read_toml
from runtime.units import to_si


def _p(
    unit: str,
    lo: float = -math.inf,
    hi: float = math.inf,
    *,
    open_lo=False,
    open_hi=False,
    default: float | None = None,
):
    """A parameter field: SI ``unit`` and admissible interval (closed unless told open);
    with a ``default``, an optional one (see the module docstring)."""
    meta = {"unit": unit, "lo": lo, "hi": hi, "open_lo": open_lo, "open_hi": open_hi}
    if default is None:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


def _optional(f: dataclasses.Field) -> bool:
    """Whether a parameter field may be left out (it has a default)."""
    return f.default is not dataclasses.MISSING


@dataclass(frozen=True)
class GasParams:
    """Air and the ambient, ISO 6358 reference state."""

    R: float = _p("J/(kg*K)", 0, 1e4, open_lo=True)  # specific gas constant
    T: float = _p("K", 0, 1000.0, open_lo=True)  # gas temperature (supply and bladders)
    p0: float = _p("Pa", 0, 2e5, open_lo=True)  # ambient pressure (absolute)
    kappa: float = _p("1", 1.0, 1.4)  # polytropic coefficient of the bladders, eq. (1)
    rho0: float = _p("kg/m3", 0, 100.0, open_lo=True)  # ISO 6358 reference density
    T0: float = _p("K", 0, 1000.0, open_lo=True)  # ISO 6358 reference temperature


@dataclass(frozen=True)
class ValveParams:
    """One 2/2 switching valve (all four are identical), ISO 6358 flow with a PWM dead band."""

    C: float = _p("m3/(s*Pa)", 0, 1e-6, open_lo=True)  # sonic conductance
    b: float = _p("1", 0, 1, open_lo=True, open_hi=True)  # critical pressure ratio
    r_lam: float = _p("1", 0, 1, open_lo=True, open_hi=True)  # start of laminar band near r = 1
    a0: float = _p("1", 0, 1)  # dead band line dc < a0 + a1*mdot_f0, eq. (3) / Fig. 4
    a1: float = _p("s/kg", 0, 1e4)
    f_pwm: float = _p("Hz", 0, 1e5, open_lo=True)  # PWM frequency


@dataclass(frozen=True)
class SupplyParams:
    p_src: float = _p("Pa", 0, 2e6, open_lo=True)  # source pressure (absolute)


@dataclass(frozen=True)
class BladderParams:
    """V_A(alpha) = V0 + V1*alpha + V2*alpha**2 and V_B(alpha) = V_A(-alpha)."""

    V0: float = _p("m3", 0, 0.01, open_lo=True)
    V1: float = _p("m3/rad", -0.01, 0.01)
    V2: float = _p("m3/rad2", -0.01, 0.01)
    V_min: float = _p(
        "m3", 0, 0.01, open_lo=True
    )  # floor of V(alpha) (dead volume of tube + bladder)


@dataclass(frozen=True)
class BypassParams:
    """Bypass throttle from each bladder to ambient, eq. (14); ``enabled`` is 0 or 1.

    ``C_leak``: sonic conductance of a leak from each bladder to ambient in parallel
    (seams, fittings, a closed exhaust seat), always open, with the throttle's critical
    ratio ``b``; the controller does not know it (plant only). Optional, default 0.
    """

    enabled: float = _p("1", 0, 1)
    C: float = _p("m3/(s*Pa)", 0, 1e-6)
    b: float = _p("1", 0, 1, open_lo=True, open_hi=True)
    C_leak: float = _p("m3/(s*Pa)", 0, 1e-6, default=0.0)


@dataclass(frozen=True)
class ArmParams:
    """Arm eq. (4)-(5): gain, natural frequency, damping, transport delay; end stops."""

    k: float = _p("rad/Pa", 0, 1e-3, open_lo=True)
    omega0: float = _p("1/s", 0, 1e4, open_lo=True)
    delta: float = _p("1", 0, 100.0)
    delay: float = _p("s", 0, 0.05)
    alpha_stop: float = _p("rad", 0, math.pi, open_lo=True)
    stop_omega: float = _p("1/s", 0, 1e5, open_lo=True)  # natural frequency of the stop contact
    stop_zeta: float = _p("1", 0, 100.0)  # damping ratio of the stop contact


@dataclass(frozen=True)
class FrictionParams:
    """LuGre joint friction, expressed as an equivalent pressure difference acting on eq. (5)."""

    Fs: float = _p("Pa", 0, 1e6)  # stiction level
    Fc: float = _p("Pa", 0, 1e6, open_lo=True)  # Coulomb level
    sigma0: float = _p("Pa/rad", 0, 1e10, open_lo=True)  # bristle stiffness
    sigma1: float = _p("Pa*s/rad", 0, 1e8)  # bristle damping
    vs: float = _p("rad/s", 0, 100.0, open_lo=True)  # Stribeck velocity


@dataclass(frozen=True)
class PendulumParams:
    """Furuta pendulum eq. (6), Table I."""

    J2: float = _p("kg*m2", 0, 10.0, open_lo=True)
    L1: float = _p("m", 0, 10.0, open_lo=True)
    L2: float = _p("m", 0, 10.0, open_lo=True)
    l2: float = _p("m", 0, 10.0, open_lo=True)
    m2: float = _p("kg", 0, 100.0, open_lo=True)
    d2: float = _p("N*m*s/rad", 0, 100.0)
    g: float = _p("m/s2", 0, 100.0, open_lo=True)


@dataclass(frozen=True)
class SensorParams:
    """Motion capture (200 Hz) and pressure sensors."""

    mocap_sigma: float = _p("rad", 0, 0.5)
    mocap_latency: float = _p("s", 0, 0.005)
    pressure_sigma: float = _p("Pa", 0, 1e5)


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
    """The whole plant. ``provenance`` maps ``"group.key"`` to where the value came from,
    and ``"group.key.ci95"`` to its 95 % interval where the file gave one (``"lo hi"`` in SI,
    read by :func:`ci95_of`)."""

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

    def stored_dict(self) -> dict[str, float]:
        """:meth:`as_dict` as floats without the optional fields at their default: what an
        artifact stores (``meta.plant``), the same as before those fields existed."""
        at_default = {
            f"{g}.{f.name}"
            for g, cls in _GROUPS.items()
            for f in dataclasses.fields(cls)
            if _optional(f) and getattr(getattr(self, g), f.name) == f.default
        }
        return {k: float(v) for k, v in self.as_dict().items() if k not in at_default}

    def digest(self) -> str:
        """SHA-256 of :meth:`stored_dict` (hex), to tie artifacts to the plant they were
        made for (an optional field at its default leaves the digest it had before)."""
        text = json.dumps(self.stored_dict(), sort_keys=True)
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
    lo, hi, unit = meta["lo"], meta["hi"], meta["unit"]
    interval = f"{'(' if meta['open_lo'] else '['}{lo:g}, {hi:g}{')' if meta['open_hi'] else ']'}"
    if not math.isfinite(value):  # e.g. 1e308 bar overflowing to inf when converted to Pa
        raise ConfigError(key, f"value {value!r} {unit} is not finite; allowed {interval} {unit}")
    too_low = value <= lo if meta["open_lo"] else value < lo
    too_high = value >= hi if meta["open_hi"] else value > hi
    if too_low or too_high:
        raise ConfigError(key, f"value {value:g} {unit} is outside the allowed {interval}")


def _finite_float(key: str, value: Any) -> float:
    """``value`` as a finite float; a bool, a non-number, NaN/inf or an integer too large
    for a float is a ConfigError naming ``key``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(key, f"value must be a number, got {_short(value)}")
    try:
        number = float(value)
    except OverflowError:
        raise ConfigError(
            key, f"value must be finite, got {_short(value)} (too large for a float)"
        ) from None
    if not math.isfinite(number):
        raise ConfigError(key, f"value must be finite, got {value!r}")
    return number


def _short(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters (a hostile file may hold megabytes)."""
    try:
        text = repr(value)
    except ValueError:  # an integer beyond Python's digit limit for str()
        return f"an integer of more than {sys.get_int_max_str_digits()} digits"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _parse_ci95(key: str, entry: dict, unit: str, si_unit: str, si: float) -> tuple[float, float]:
    """The entry's ``ci95 = [lo, hi]`` (entry's unit) in SI, finite, with lo <= value <= hi."""
    ci = entry["ci95"]
    if not isinstance(ci, list) or len(ci) != 2:
        raise ConfigError(f"{key}.ci95", f"expected [lo, hi] in {unit}, got {_short(ci)}")
    lo, hi = (to_si(f"{key}.ci95", _finite_float(f"{key}.ci95", v), unit, si_unit) for v in ci)
    if not lo <= si <= hi:
        raise ConfigError(
            f"{key}.ci95", f"{_short(ci)} {unit} must satisfy lo <= value <= hi (value in it)"
        )
    return lo, hi


def ci95_of(plant: PlantParams) -> dict[str, tuple[float, float]]:
    """``{"group.key": (lo, hi)}`` [SI]: the 95 % intervals the plant file gave."""
    suffix = ".ci95"
    return {
        key[: -len(suffix)]: tuple(float(v) for v in text.split())
        for key, text in plant.provenance
        if key.endswith(suffix)
    }


def _parse_entry(
    key: str, entry: Any, meta: dict[str, Any]
) -> tuple[float, str, tuple[float, float] | None]:
    if not isinstance(entry, dict):
        raise ConfigError(
            key, f'expected {{ value = ..., unit = "{meta["unit"]}" }}, got {_short(entry)}'
        )
    unknown = set(entry) - {"value", "unit", "source", "ci95"}
    if unknown:
        raise ConfigError(
            key, f"unknown field(s) {sorted(unknown)}; allowed: value, unit, source, ci95"
        )
    for required in ("value", "unit"):
        if required not in entry:
            raise ConfigError(key, f"missing '{required}'")
    value = _finite_float(key, entry["value"])
    unit, source = entry["unit"], entry.get("source", "unspecified")
    if not isinstance(unit, str):
        raise ConfigError(
            key, f'unit must be a string such as "{meta["unit"]}", got {_short(unit)}'
        )
    if not isinstance(source, str):
        raise ConfigError(key, f"source must be a string, got {_short(source)}")
    si = to_si(key, value, unit, meta["unit"])
    _check_range(key, si, meta)
    ci = _parse_ci95(key, entry, unit, meta["unit"], si) if "ci95" in entry else None
    return si, source, ci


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
        if not isinstance(table, dict):
            raise ConfigError(
                gname, f"expected a table [{gname}] with the keys {names}, got {_short(table)}"
            )
        extra = set(table) - set(names)
        if extra:
            raise ConfigError(f"{gname}.{sorted(extra)[0]}", f"unknown key; allowed: {names}")
        values = {}
        for f in dataclasses.fields(cls):
            key = f"{gname}.{f.name}"
            if f.name not in table and _optional(f):
                values[f.name] = f.default
                provenance.append((key, f"default {f.default:g} {f.metadata['unit']} (not given)"))
                continue
            if f.name not in table:
                raise ConfigError(key, f"missing key (unit {f.metadata['unit']})")
            values[f.name], source, ci = _parse_entry(key, table[f.name], f.metadata)
            provenance.append((key, source))
            if ci is not None:
                provenance.append((f"{key}.ci95", f"{ci[0]!r} {ci[1]!r}"))
        groups[gname] = cls(**values)
    plant = PlantParams(**groups, provenance=tuple(provenance))
    check_consistency(plant)
    return plant


def check_consistency(plant: PlantParams, prefix: str = "") -> None:
    """The checks across fields: the laminar band above every critical ratio, stiction at
    least Coulomb friction, a source above ambient (else no valve could fill a bladder).

    Raises:
        ConfigError: naming ``<prefix><group>.<key>``.
    """
    check_laminar_band(f"{prefix}valve", plant.valve, plant.bypass.b)
    if plant.friction.Fs < plant.friction.Fc:
        raise ConfigError(f"{prefix}friction.Fs", "stiction level Fs must be >= Coulomb level Fc")
    if not plant.supply.p_src > plant.gas.p0:
        raise ConfigError(
            f"{prefix}supply.p_src",
            f"source pressure {plant.supply.p_src:g} Pa (absolute) must exceed the ambient "
            f"gas.p0 = {plant.gas.p0:g} Pa: give a gauge pressure > 0 (unit bar_g)",
        )


def params_from_si(values: Any, prefix: str) -> PlantParams:
    """Build and validate :class:`PlantParams` from flat SI values ``{"group.key": x}``
    (the output of :meth:`PlantParams.as_dict`), every key present exactly once (an
    optional one may be missing: it takes its default).

    Raises:
        ConfigError: naming ``<prefix>.<group>.<key>`` (or ``prefix``) for a missing or
            unknown key, a value that is not a finite number or outside its interval.
    """
    if not isinstance(values, dict):
        raise ConfigError(prefix, f"expected an object of SI plant values, got {_short(values)}")
    every = [(g, f) for g, cls in _GROUPS.items() for f in dataclasses.fields(cls)]
    expected = [f"{g}.{f.name}" for g, f in every]
    optional = {f"{g}.{f.name}": f.default for g, f in every if _optional(f)}
    values = {**optional, **values}
    missing, unknown = set(expected) - set(values), set(values) - set(expected)
    if missing or unknown:
        first = sorted(unknown or missing)[0]
        what = "unknown plant parameter" if unknown else "missing plant parameter"
        raise ConfigError(f"{prefix}.{first}", f"{what}; expected exactly {len(expected)} keys")
    groups: dict[str, dict[str, float]] = {g: {} for g in _GROUPS}
    for g, cls in _GROUPS.items():
        for f in dataclasses.fields(cls):
            key = f"{prefix}.{g}.{f.name}"
            groups[g][f.name] = _finite_float(key, values[f"{g}.{f.name}"])
            _check_range(key, groups[g][f.name], f.metadata)
    plant = PlantParams(**{g: cls(**groups[g]) for g, cls in _GROUPS.items()})
    check_consistency(plant, f"{prefix}.")
    return plant


def load_params(path: str | Path | None = None) -> PlantParams:
    """Load plant parameters from a TOML file; ``None`` gives the shipped reference set.

    Raises:
        ConfigError: naming the file for a missing, unreadable, binary or malformed file,
            else naming the ``group.key`` (see :func:`params_from_mapping`).
    """
    if path is None:
        text = resources.files("runtime").joinpath("data/reference_plant.toml").read_text()
        data = parse_toml(text, "reference_plant.toml")
    else:
        try:
            data = read_toml(path, what="parameter file")
        except ConfigError:
            raise
        except ValueError as exc:  # tomllib: an integer beyond Python's digit limit
            raise ConfigError(str(path), f"not valid TOML: {exc}") from None
    return params_from_mapping(data)


def reference_params() -> PlantParams:
    """The reference plant of PLANT.md (paper values plus documented assumptions)."""
    return load_params(None)
