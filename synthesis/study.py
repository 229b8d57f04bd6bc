"""Study files (TOML): plant, scenarios, candidates, sweeps, tuning and the selection rule.

Everything is validated before any simulation: an unknown candidate design, metric or
parameter, a sweep with an empty range or a point outside the candidate setting's range,
duplicate names, a quantity without its unit, or a selection rule over a metric that is
not computed raises :class:`~runtime.errors.ConfigError` naming the key (exit code 2).
Quantities are ``{ value = ..., unit = "..." }`` (``disturbance_times`` a list in
``value``); sweep axes carry their unit in their name (``jitter_bar``, ``tau_p_ms``).
``[selection] then`` (the tie-break) defaults to ``minimize``.
See ``studies/paper.toml`` for the annotated default.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runtime import paper
from runtime.control.pressure import MAPPINGS
from runtime.control.slew import SLEW_MODES
from runtime.errors import ConfigError
from runtime.physics.params import (
    PlantParams,
    check_consistency,
    check_field,
    ci95_of,
    load_params,
)
from runtime.units import BAR, accepted_units, to_si
from synthesis.config import (
    check_number,
    get_choice,
    get_integer,
    get_number,
    get_quantity,
    get_quantity_list,
    get_table,
    read_config,
    show,
)

CANDIDATE_DESIGNS = ("lqg-paper", "lqg-aware", "mpc", "nmpc")  # a study candidate's `design`
TRACKING_DESIGNS = ("lqg-paper", "lqg-aware", "mpc")  # designs a [scenarios] setpoint admits
EMITTABLE = CANDIDATE_DESIGNS
TRACKING = (  # the set-point metrics (synthesis.metrics); NaN without [scenarios] setpoint
    "settled_rate",
    "settling_s",
    "overshoot_deg",
    "tracking_error_deg",
    "move_beta_peak_deg",
)  # what the runtime artifact holds: all (LQG; (N)MPC with its LQG)
METRICS = (
    "balanced_rate",
    "fell_time_s",
    "alpha_p2p_deg",
    "beta_rms_deg",
    "beta_peak_deg",
    "recovery_s",
    "p_track_rms_bar",
    "air_g",
    "air_g_per_s",
    "pulses_per_s",
    "p_peak_bar",
    "violation_rate",
    *TRACKING,
)
# candidate settings a sweep may vary: axis (its file unit in its name) -> (Candidate
# attribute, factor to SI, SI range: the range the candidate key itself admits)
SWEEPABLE = {
    "jitter_bar": ("jitter_amp", BAR, 0.0, 0.5 * BAR),
    "jitter_flips": ("jitter_flips", 1.0, 0.0, 200.0),  # sign flips per second
    "c_bypass_lsbar": ("c_bypass", 1e-8, 0.0, 2e-8),
    "p_bias_bar": ("p_bias_offset", BAR, 0.0, None),  # gauge; up to P_BIAS_MAX absolute
    "q_scale": ("q_scale", 1.0, 1e-3, 1e3),
    "r_scale": ("r_scale", 1.0, 1e-3, 1e3),
    "tau_p_ms": ("tau_p", 1e-3, 1e-3, 0.2),
    "horizon": ("mpc_horizon", 1.0, 1.0, 200.0),  # MPC candidates only
    "alpha_bound_deg": ("mpc_alpha_bound", math.pi / 180.0, math.radians(1.0), math.radians(55.0)),
}
MPC_ONLY = ("mpc_horizon", "mpc_alpha_bound")  # Candidate settings of the MPC design alone
P_BIAS_MAX = 6e5  # Pa absolute, bias pressure of the co-contraction mapping
TUNABLE = ("log_q", "log_r", "jitter_amp", "tau_p")


@dataclass(frozen=True)
class Candidate:
    """One controller configuration (SI units).

    jitter_amp [Pa], jitter_flips [1/s], bypass (bool) with c_bypass [m^3/(s Pa)],
    mapping ``eq15`` or ``bias`` with p_bias_offset [Pa above ambient], tau_p [s] of the
    inner loop, q_scale / r_scale multiplying the paper's LQR weights; q_log / r_log are
    set by tuning (log-diagonal weights, None for the paper's); design_tau_p, when set, is
    the inner-loop time constant of the pressure-aware design model (tuning changes the
    loop's tau_p but keeps the model the gains were tuned on). mpc_horizon [outer ticks],
    mpc_alpha_bound [rad] (the soft bound on |alpha|) and mpc_slew (``"constant"``: the
    rate limit du_max; ``"flow"``: per-tick bounds from the valve flow at the current
    bladder pressures, ``runtime.control.slew``) apply to the ``mpc`` design.
    """

    name: str
    design: str
    jitter_amp: float = 0.0
    jitter_flips: float = 60.0
    bypass: bool = False
    c_bypass: float = 3e-9
    mapping: str = "eq15"
    p_bias_offset: float = BAR
    tau_p: float = paper.TAU_P
    q_scale: float = 1.0
    r_scale: float = 1.0
    q_log: tuple[float, ...] | None = None
    r_log: float | None = None
    design_tau_p: float | None = None
    mpc_horizon: int = 25  # synthesis.mpc.DEFAULT_HORIZON: 0.5 s at 50 Hz
    mpc_alpha_bound: float = math.radians(50.0)  # inside the +-55 deg end stops
    mpc_slew: str = "constant"
    group: str = "candidate"


@dataclass(frozen=True)
class Draw:
    """One drawn plant parameter: uniform on [lo, hi], in the field's SI unit.

    ``source`` says where the interval came from: ``"relative +-w"`` (nominal x (1 +- w)),
    ``"range"`` (given in the study) or ``"ci95 of FILE"`` (the plant file's 95 % interval).
    """

    key: str
    lo: float
    hi: float
    source: str


DRAW_SOURCES = ("ci95",)  # values of an uncertainty entry's `from`
MAX_REDRAWS = 1000  # rejection sampling of draws that break a cross-field plant check
MAX_DRAWS = 100_000  # Monte-Carlo plants per set (10^4 and more: a cluster study, README)


def _field_unit(plant: PlantParams, key: str) -> tuple[type, str, str]:
    """(parameter class, field name, SI unit) of the dotted plant parameter ``key``."""
    group, _, name = key.partition(".")
    cls = type(getattr(plant, group))
    meta = next(f.metadata for f in dataclasses.fields(cls) if f.name == name)
    return cls, name, meta["unit"]


def _draw(plant: PlantParams, key: str, entry, full: str, source_file: str) -> Draw:
    """Validate one ``[scenarios.uncertainty]`` entry (see :func:`_uncertainty`)."""
    cls, name, si_unit = _field_unit(plant, key)
    nominal = plant.as_dict()[key]
    if not isinstance(entry, dict):
        width = check_number(full, entry, lo=0.0, hi=0.9)
        draw = _clipped(_relative(key, nominal, width), cls, name)
    else:
        allowed = {"range", "unit", "relative", "from"}
        extra = set(entry) - allowed
        if extra:
            raise ConfigError(
                f"{full}.{sorted(extra)[0]}", f"unknown key; allowed: {sorted(allowed)}"
            )
        source = entry.get("from")
        if source is not None and source not in DRAW_SOURCES:
            raise ConfigError(f"{full}.from", f"{show(source)} is not one of {DRAW_SOURCES}")
        ranged = "range" in entry or "unit" in entry
        if ranged and "relative" in entry:
            raise ConfigError(f"{full}.relative", "give either relative or range, not both")
        fallback = None
        if "relative" in entry:
            width = check_number(f"{full}.relative", entry["relative"], lo=0.0, hi=0.9)
            fallback = _clipped(_relative(key, nominal, width), cls, name)
        elif ranged:
            fallback = Draw(key, *_range(entry, full, si_unit), "range")
        ci = ci95_of(plant).get(key) if source == "ci95" else None
        if ci is not None:
            draw = _clipped(Draw(key, ci[0], ci[1], f"ci95 of {source_file}"), cls, name)
        elif fallback is not None:
            note = f" (fallback: {source_file} gives no ci95)" if source == "ci95" else ""
            draw = dataclasses.replace(fallback, source=fallback.source + note)
        elif source == "ci95":
            raise ConfigError(
                f"{full}.from",
                f"the plant file {source_file} gives no ci95 for {key}; add ci95 = [lo, hi] "
                "to its entry or give a fallback: relative = w, or range = [lo, hi] with its "
                f'unit ("{si_unit}")',
            )
        else:
            raise ConfigError(
                full,
                f'give relative = w, range = [lo, hi] with unit (e.g. "{si_unit}") or '
                'from = "ci95"',
            )
    for end in (draw.lo, draw.hi):
        try:
            check_field(key, cls, name, end)
        except ConfigError as exc:
            raise ConfigError(full, f"draws reach {end:g} {si_unit}: {exc.message}") from None
    return draw


def _relative(key: str, nominal: float, width: float) -> Draw:
    """Nominal x (1 +- width), ends in ascending order."""
    lo, hi = sorted((nominal * (1.0 - width), nominal * (1.0 + width)))
    return Draw(key, lo, hi, f"relative +-{width:g}")


def _clipped(draw: Draw, cls: type, name: str) -> Draw:
    """A derived interval (ci95, relative) cut to the field's closed admissible bounds (a
    latency of 5 ms +- 20 % is drawn up to the 5 ms the plant admits); open bounds are not
    cut, so an interval reaching one is refused, and so is a given range outside them."""
    meta = next(f.metadata for f in dataclasses.fields(cls) if f.name == name)
    lo = max(draw.lo, meta["lo"]) if not meta["open_lo"] else draw.lo
    hi = min(draw.hi, meta["hi"]) if not meta["open_hi"] else draw.hi
    if (lo, hi) == (draw.lo, draw.hi):
        return draw
    note = f", cut to the admissible [{meta['lo']:g}, {meta['hi']:g}] {meta['unit']}"
    return Draw(draw.key, lo, hi, draw.source + note)


def _range(entry: dict, full: str, si_unit: str) -> tuple[float, float]:
    """``range = [lo, hi]`` with its ``unit``, in SI, lo <= hi."""
    values, unit = entry.get("range"), entry.get("unit")
    if not isinstance(values, list) or len(values) != 2:
        raise ConfigError(f"{full}.range", f"expected [lo, hi], got {show(values)}")
    if unit is None:  # never SI by default
        raise ConfigError(
            full, f"missing 'unit' for range {show(values)}; one of {accepted_units(si_unit)}"
        )
    if not isinstance(unit, str) or unit not in accepted_units(si_unit):
        raise ConfigError(
            f"{full}.unit",
            f"{show(unit)} is not allowed here; use one of {accepted_units(si_unit)}",
        )
    lo, hi = (
        to_si(f"{full}.range[{i}]", check_number(f"{full}.range[{i}]", v), unit, si_unit)
        for i, v in enumerate(values)
    )
    if not lo <= hi:
        raise ConfigError(f"{full}.range", f"{show(values)}: lo must not exceed hi")
    return lo, hi


def _uncertainty(sc: dict, plant: PlantParams, source_file: str) -> dict[str, Draw]:
    """``[scenarios.uncertainty]``: ``"group.key" = ENTRY`` for any plant parameter, ENTRY
    one of ``0.2`` or ``{ relative = 0.2 }`` (half-width: nominal x (1 +- 0.2)),
    ``{ range = [lo, hi], unit = "..." }`` or ``{ from = "ci95" }`` (the plant file's
    interval for the key; with ``relative`` or ``range`` as the fallback where the file
    gives none). Every draw is uniform on its
    interval, which must lie in the field's admissible interval; draws that break a
    check across fields (Fs >= Fc, r_lam > b, p_src > p0) are redrawn, and the study is
    refused when even the most favourable corner of the intervals breaks one."""
    uncertainty = sc.get("uncertainty", {})
    if not isinstance(uncertainty, dict):
        raise ConfigError(
            "scenarios.uncertainty",
            f'expected a table {{ "group.key" = 0.2 }}, got {show(uncertainty)}',
        )
    known = plant.as_dict()
    draws = {}
    for key, entry in uncertainty.items():
        full = f"scenarios.uncertainty.{key}"
        if key not in known:
            raise ConfigError(full, "unknown plant parameter")
        draws[key] = _draw(plant, key, entry, full, source_file)
    best = {k: d.lo if k in LOW_IS_FEASIBLE else d.hi for k, d in draws.items()}
    try:
        check_consistency(plant.replace(**best))
    except ConfigError as exc:
        raise ConfigError(
            f"scenarios.uncertainty.{exc.key}",
            f"no draw can satisfy it: {exc.message} (at the most favourable ends of the intervals)",
        ) from None
    return draws


# parameters whose low end favours the cross-field checks (check_consistency): the
# Coulomb level under stiction, critical ratios under the laminar band, ambient under source
LOW_IS_FEASIBLE = {"friction.Fc", "valve.b", "bypass.b", "gas.p0"}


@dataclass(frozen=True)
class Scenarios:
    beta0: float  # rad
    disturbance_times: tuple[float, ...]  # s
    kick: float  # rad/s added to the pendulum rate at each disturbance
    train_seeds: int
    heldout_seeds: int
    train_draws: int
    heldout_draws: int
    uncertainty: dict[str, Draw]  # "group.key" -> its uniform draw
    push: float = 0.0  # rad/s added to the arm rate at each disturbance
    supply_drop: tuple[float, float] | None = None  # (time [s], source pressure [Pa abs])
    setpoint: Setpoint | None = None  # the arm reference; None: regulate to alpha = 0


SETPOINT_LIMIT = math.radians(45.0)  # |alpha_ref| inside the artifact's +-50 deg working range


@dataclass(frozen=True)
class Setpoint:
    """A piecewise-constant arm reference: ``alpha[i]`` [rad] from ``times[i]`` [s] (strictly
    increasing) to the next time; 0 before the first."""

    times: tuple[float, ...]
    alpha: tuple[float, ...]

    def at(self, t):
        """alpha_ref [rad] at the times ``t`` (numpy array, s)."""
        index = np.searchsorted(np.asarray(self.times), t, side="right")
        return np.concatenate([[0.0], self.alpha])[index]

    def moves(self) -> tuple[tuple[float, float], ...]:
        """(time [s], new alpha_ref [rad]) of each step that changes the reference."""
        before = (0.0, *self.alpha[:-1])
        steps = zip(self.times, self.alpha, before, strict=True)
        return tuple((t, a) for t, a, b in steps if a != b)


@dataclass(frozen=True)
class Tuning:
    enabled: bool
    base: str
    parameters: tuple[str, ...]
    iterations: int
    learning_rate: float
    horizon: float  # s
    batch: int


QUANTILE_NAME = re.compile(r"(?P<metric>[a-z0-9_]+)_q(?P<q>[1-9][0-9]?)")  # alpha_p2p_deg_q90
AIR_RATE_UNITS = {"kg/s": 1.0, "g/s": 1e-3, "g/min": 1e-3 / 60.0}  # -> kg/s


def split_metric(name: str) -> tuple[str, int | None]:
    """``"alpha_p2p_deg_q90"`` -> ``("alpha_p2p_deg", 90)``; a plain metric -> ``(name, None)``."""
    match = QUANTILE_NAME.fullmatch(name)
    if match and match["metric"] in METRICS:
        return match["metric"], int(match["q"])
    return name, None


def is_statistic(name: object) -> bool:
    """Whether ``name`` is a metric (its held-out mean) or ``METRIC_qNN`` (its NN-th
    percentile over the held-out runs with a value, NN in 1..99)."""
    return isinstance(name, str) and split_metric(name)[0] in METRICS


@dataclass(frozen=True)
class Selection:
    """How candidates qualify and rank (``synthesis.select``).

    require: statistic -> (">=" or "<=", bound), a statistic being a metric's held-out
    mean (``alpha_p2p_deg``) or percentile (``alpha_p2p_deg_q90``); minimize, then: the
    statistics ranked on. Air budget, at most one kind: ``air_budget`` [kg/s], absolute,
    on the mean air rate; or ``air_budget_factor`` times the mean air rate of
    ``air_budget_reference`` (a candidate, the baseline by default), which must balance in
    every held-out run (else the budget is undefined and no candidate meets it); neither:
    no budget. quantile [percent]: the percentile reported beside every mean.
    """

    require: dict[str, tuple[str, float]]
    minimize: str
    then: str
    baseline: str
    air_budget: float | None = None
    air_budget_factor: float | None = None
    air_budget_reference: str | None = None
    quantile: int = 90

    @property
    def quantiles(self) -> tuple[int, ...]:
        """Every percentile reported or used by a rule, ascending."""
        used = {split_metric(m)[1] for m in (*self.require, self.minimize, self.then)}
        return tuple(sorted({self.quantile, *used} - {None}))


@dataclass(frozen=True)
class Study:
    name: str
    plant: PlantParams
    duration: float
    substeps: int
    pwm: str
    seed: int
    scenarios: Scenarios
    candidates: tuple[Candidate, ...]
    tuning: Tuning
    selection: Selection
    source: Path = field(default=Path("."))
    quick: bool = False  # --quick: held-out runs only, no tuning

    @property
    def max_delay(self) -> float:
        """Largest arm transport delay [s] of the nominal plant and its draws."""
        draw = self.scenarios.uncertainty.get("arm.delay")
        return max(self.plant.arm.delay, draw.hi if draw is not None else 0.0)


CANDIDATE_KEYS = {
    "name",
    "design",
    "jitter",
    "jitter_flips",
    "bypass",
    "c_bypass",
    "mapping",
    "p_bias",
    "tau_p",
    "q_scale",
    "r_scale",
    "horizon",
    "alpha_bound",
    "slew",
}


def _candidate(entry: dict, key: str, p0: float) -> Candidate:
    if not isinstance(entry, dict):
        raise ConfigError(key, f"expected a [[candidate]] table, got {show(entry)}")
    extra = set(entry) - CANDIDATE_KEYS
    if extra:
        raise ConfigError(
            f"{key}.{sorted(extra)[0]}", f"unknown key; allowed: {sorted(CANDIDATE_KEYS)}"
        )
    name = entry.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{key}.name", "missing or empty")
    design = entry.get("design")
    if not isinstance(design, str) or design not in CANDIDATE_DESIGNS:
        raise ConfigError(f"{key}.design", f"{show(design)} is not one of {CANDIDATE_DESIGNS}")
    mapping = entry.get("mapping", "eq15")
    if not isinstance(mapping, str) or mapping not in MAPPINGS:
        raise ConfigError(f"{key}.mapping", f"{show(mapping)} is not one of {sorted(MAPPINGS)}")
    bypass = entry.get("bypass", False)
    if not isinstance(bypass, bool):
        raise ConfigError(f"{key}.bypass", f"{show(bypass)} is not true or false")
    p_bias = get_quantity(entry, key, "p_bias", "Pa", lo=p0, hi=P_BIAS_MAX, default=p0 + BAR)
    for setting in ("horizon", "alpha_bound", "slew"):
        if setting in entry and design != "mpc":
            raise ConfigError(f"{key}.{setting}", f"applies to design 'mpc' only, not {design!r}")
    slew = entry.get("slew", "constant")
    if not isinstance(slew, str) or slew not in SLEW_MODES:
        raise ConfigError(f"{key}.slew", f"{show(slew)} is not one of {list(SLEW_MODES)}")
    return Candidate(
        name=name,
        design=design,
        jitter_amp=get_quantity(entry, key, "jitter", "Pa", lo=0.0, hi=0.5e5, default=0.0),
        jitter_flips=get_quantity(entry, key, "jitter_flips", "Hz", lo=0.0, hi=200.0, default=60.0),
        bypass=bypass,
        c_bypass=get_quantity(entry, key, "c_bypass", "m3/(s*Pa)", lo=0.0, hi=2e-8, default=3e-9),
        mapping=mapping,
        p_bias_offset=p_bias - p0,
        tau_p=get_quantity(entry, key, "tau_p", "s", lo=1e-3, hi=0.2, default=paper.TAU_P),
        q_scale=get_number(entry, key, "q_scale", lo=1e-3, hi=1e3, default=1.0),
        r_scale=get_number(entry, key, "r_scale", lo=1e-3, hi=1e3, default=1.0),
        mpc_horizon=get_integer(entry, key, "horizon", lo=1, hi=200, default=25),
        mpc_alpha_bound=get_quantity(
            entry,
            key,
            "alpha_bound",
            "rad",
            lo=math.radians(1.0),
            hi=math.radians(55.0),
            default=math.radians(50.0),
        ),
        mpc_slew=slew,
    )


def _sweep_candidates(
    entry: dict, key: str, by_name: dict[str, Candidate], p0: float
) -> list[Candidate]:
    import itertools

    if not isinstance(entry, dict):
        raise ConfigError(key, f"expected a [[sweep]] table, got {show(entry)}")
    allowed = {"name", "base", *SWEEPABLE}
    extra = set(entry) - allowed
    if extra:
        raise ConfigError(f"{key}.{sorted(extra)[0]}", f"unknown key; allowed: {sorted(allowed)}")
    name, base = entry.get("name"), entry.get("base")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{key}.name", "missing or empty")
    if not isinstance(base, str) or base not in by_name:
        raise ConfigError(
            f"{key}.base", f"{show(base)} is not a candidate; candidates: {sorted(by_name)}"
        )
    axes = []
    for axis in (k for k in entry if k in SWEEPABLE):
        attr, factor, lo, hi = SWEEPABLE[axis]
        if attr in MPC_ONLY and by_name[base].design != "mpc":
            raise ConfigError(
                f"{key}.{axis}",
                f"applies to an 'mpc' base only; {base!r} is {by_name[base].design!r}",
            )
        if axis == "horizon" and any(not isinstance(v, int) for v in entry[axis]):
            raise ConfigError(f"{key}.{axis}", f"{show(entry[axis])}: horizons are integers")
        hi = (P_BIAS_MAX - p0) if hi is None else hi
        values = entry[axis]
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{key}.{axis}", "a sweep range must be a non-empty list of numbers")
        for i, v in enumerate(values):
            number = check_number(f"{key}.{axis}[{i}]", v)
            if not lo <= number * factor <= hi:
                raise ConfigError(
                    f"{key}.{axis}",
                    f"{show(v)} is outside [{lo / factor:g}, {hi / factor:g}], the range of the "
                    f"candidate setting {attr}",
                )
        if len(set(values)) != len(values):
            raise ConfigError(f"{key}.{axis}", f"{show(values)} repeats a value")
        axes.append((axis, values))
    if not axes:
        raise ConfigError(key, f"a sweep needs at least one axis of {sorted(SWEEPABLE)}")
    out = []
    for combo in itertools.product(*(values for _, values in axes)):
        changes, label = {}, []
        for (axis, _), v in zip(axes, combo, strict=True):
            attr, factor = SWEEPABLE[axis][:2]
            changes[attr] = int(v) if attr == "mpc_horizon" else float(v) * factor
            label.append(f"{axis}={v:g}")
        if "c_bypass" in changes:
            changes["bypass"] = True
        out.append(
            dataclasses.replace(
                by_name[base], name=f"{name}[{','.join(label)}]", group=name, **changes
            )
        )
    return out


SELECTION_KEYS = {
    "require",
    "minimize",
    "then",
    "baseline",
    "air_budget",
    "air_budget_factor",
    "air_budget_reference",
    "quantile",
}


def _selection(data: dict, names: set[str]) -> Selection:
    table = get_table(data, "selection", SELECTION_KEYS)
    statistics = f"a metric of {METRICS}, or METRIC_qNN for its NN-th percentile (1-99)"
    require = {}
    rules = table.get("require", {})
    if not isinstance(rules, dict):
        raise ConfigError(
            "selection.require",
            f'expected a table {{ metric = [">=" or "<=", number], ... }}, got {show(rules)}',
        )
    for metric, rule in rules.items():
        full = f"selection.require.{metric}"
        if not is_statistic(metric):
            raise ConfigError(full, f"not a computed metric; give {statistics}")
        if not (
            isinstance(rule, list)
            and len(rule) == 2
            and isinstance(rule[0], str)
            and rule[0] in (">=", "<=")
        ):
            raise ConfigError(full, f'expected [">=" or "<=", number], got {show(rule)}')
        require[metric] = (rule[0], check_number(full, rule[1]))
    if "minimize" not in table:
        raise ConfigError("selection.minimize", f"missing; give {statistics}")
    chosen = {"minimize": table["minimize"], "then": table.get("then", table["minimize"])}
    for key, metric in chosen.items():
        if not is_statistic(metric):
            raise ConfigError(
                f"selection.{key}", f"{show(metric)} is not a computed metric; give {statistics}"
            )
    baseline = table.get("baseline")
    if not isinstance(baseline, str) or baseline not in names:
        raise ConfigError("selection.baseline", f"{show(baseline)} is not a candidate")
    return Selection(
        require=require,
        minimize=chosen["minimize"],
        then=chosen["then"],
        baseline=table["baseline"],
        **_air_budget(table, baseline, names),
        quantile=get_integer(table, "selection", "quantile", lo=1, hi=99, default=90),
    )


def _air_budget(table: dict, baseline: str, names: set[str]) -> dict:
    """The ``air_budget*`` fields of :class:`Selection` (absolute, relative or none)."""
    given = sorted({"air_budget", "air_budget_factor"} & set(table))
    if len(given) == 2:
        raise ConfigError(
            "selection.air_budget_factor",
            "give either an absolute air_budget or an air_budget_factor, not both",
        )
    if "air_budget_reference" in table and "air_budget_factor" not in table:
        raise ConfigError("selection.air_budget_reference", "applies only with air_budget_factor")
    if "air_budget" in table:
        entry, full = table["air_budget"], "selection.air_budget"
        units = sorted(AIR_RATE_UNITS)
        if isinstance(entry, dict) and set(entry) == {"value"}:  # never SI by default
            raise ConfigError(full, f"missing 'unit' for {show(entry['value'])}; one of {units}")
        if not isinstance(entry, dict) or set(entry) != {"value", "unit"}:
            raise ConfigError(
                full, f'expected {{ value = ..., unit = "g/s" }} (units {units}), got {show(entry)}'
            )
        if not isinstance(entry["unit"], str) or entry["unit"] not in AIR_RATE_UNITS:
            raise ConfigError(f"{full}.unit", f"{show(entry['unit'])} is not one of {units}")
        value = check_number(f"{full}.value", entry["value"], lo=0.0)
        return {"air_budget": value * AIR_RATE_UNITS[entry["unit"]]}
    if "air_budget_factor" in table:
        reference = table.get("air_budget_reference", baseline)
        if not isinstance(reference, str) or reference not in names:
            raise ConfigError(
                "selection.air_budget_reference", f"{show(reference)} is not a candidate"
            )
        factor = get_number(table, "selection", "air_budget_factor", lo=0.1, hi=100.0)
        return {"air_budget_factor": factor, "air_budget_reference": reference}
    return {}


def _supply_drop(sc: dict, plant: PlantParams, duration: float) -> tuple[float, float] | None:
    """``supply_drop = { at = { value, unit = "s" }, to = { value, unit = "bar_g" } }``: the
    source pressure steps to ``to`` at ``at`` (a regulator sag), above ambient and below the
    nominal source; None when absent."""
    entry = sc.get("supply_drop")
    if entry is None:
        return None
    key = "scenarios.supply_drop"
    if not isinstance(entry, dict):
        raise ConfigError(key, f"expected {{ at = {{...}}, to = {{...}} }}, got {show(entry)}")
    extra = set(entry) - {"at", "to"}
    if extra or not {"at", "to"} <= set(entry):
        raise ConfigError(key, f"give exactly 'at' (s) and 'to' (bar_g), got {sorted(entry)}")
    p0, p_src = plant.gas.p0, plant.supply.p_src
    at = get_quantity(entry, key, "at", "s", lo=0.0, hi=duration)
    to = get_quantity(entry, key, "to", "Pa", lo=p0, hi=p_src)
    if not p0 < to:
        raise ConfigError(f"{key}.to", "must lie above ambient (0 bar_g): no air would flow in")
    return at, to


def _setpoint(sc: dict, duration: float) -> Setpoint | None:
    """``setpoint = { times = { value = [...], unit = "s" }, alpha = { value = [...],
    unit = "deg" } }``: the arm reference (:class:`Setpoint`); None when absent."""
    entry = sc.get("setpoint")
    if entry is None:
        return None
    key = "scenarios.setpoint"
    example = (
        '{ times = { value = [1.0, 4.0], unit = "s" }, '
        'alpha = { value = [30.0, 0.0], unit = "deg" } }'
    )
    if not isinstance(entry, dict) or set(entry) != {"times", "alpha"}:
        got = sorted(entry) if isinstance(entry, dict) else show(entry)
        raise ConfigError(
            key, f"give exactly 'times' (s) and 'alpha' (deg), e.g. {example}; got {got}"
        )
    times = get_quantity_list(entry, key, "times", "s", lo=0.0, hi=duration)
    limit = SETPOINT_LIMIT
    alpha = get_quantity_list(entry, key, "alpha", "rad", lo=-limit, hi=limit, length=len(times))
    if not times:
        raise ConfigError(f"{key}.times", f"give at least one time, e.g. {example}")
    for i in range(1, len(times)):
        if not times[i] > times[i - 1]:
            raise ConfigError(
                f"{key}.times[{i}]",
                f"{times[i]:g} s is not after times[{i - 1}] = {times[i - 1]:g} s; "
                "give strictly increasing times",
            )
    return Setpoint(times=times, alpha=alpha)


def _tuning(data: dict, names: set[str]) -> Tuning:
    table = get_table(
        data,
        "tuning",
        {"enabled", "base", "parameters", "iterations", "learning_rate", "horizon", "batch"},
        required=False,
    )
    enabled = table.get("enabled", False)
    if not isinstance(enabled, bool):
        raise ConfigError("tuning.enabled", f"{show(enabled)} is not true or false")
    if not enabled:
        return Tuning(False, "", (), 0, 0.0, 0.0, 0)
    base = table.get("base")
    if not isinstance(base, str) or base not in names:
        raise ConfigError("tuning.base", f"{show(base)} is not a candidate")
    params = table.get("parameters", list(TUNABLE))
    if (
        not isinstance(params, list)
        or not params
        or any(not isinstance(p, str) or p not in TUNABLE for p in params)
        or len(set(params)) != len(params)
    ):
        raise ConfigError(
            "tuning.parameters", f"{show(params)}: choose a non-empty subset of {TUNABLE}"
        )
    return Tuning(
        enabled=True,
        base=table["base"],
        parameters=tuple(params),
        iterations=get_integer(table, "tuning", "iterations", lo=1, hi=500, default=10),
        learning_rate=get_number(table, "tuning", "learning_rate", lo=1e-5, hi=1.0, default=0.05),
        horizon=get_quantity(table, "tuning", "horizon", "s", lo=0.5, hi=30.0, default=4.0),
        batch=get_integer(table, "tuning", "batch", lo=1, hi=256, default=8),
    )


def study_from_mapping(data: dict, *, base_dir: Path, quick: bool = False) -> Study:
    """Validate a parsed study; ``quick`` shrinks it (seeds, draws, duration, sweeps)."""
    tables = {"study", "scenarios", "candidate", "sweep", "tuning", "selection", "cluster"}
    extra = set(data) - tables  # [cluster]: synthesis.cluster (where tasks run)
    if extra:
        raise ConfigError(sorted(extra)[0], "unknown table")
    st = get_table(data, "study", {"kind", "name", "params", "duration", "substeps", "pwm", "seed"})
    if st.get("kind", "compare") != "compare":
        raise ConfigError("study.kind", f"{show(st.get('kind'))}: expected 'compare' or 'figure'")
    name = st.get("name", "study")
    if not isinstance(name, str) or not name:
        raise ConfigError("study.name", f"{show(name)} is not a non-empty string")
    params_ref = st.get("params", "reference")
    if not isinstance(params_ref, str):
        raise ConfigError("study.params", "expected 'reference' or a parameter file path")
    plant = load_params(None if params_ref == "reference" else base_dir / params_ref)
    p0 = plant.gas.p0
    sc = get_table(
        data,
        "scenarios",
        {
            "beta0",
            "disturbance_times",
            "kick",
            "train_seeds",
            "heldout_seeds",
            "train_draws",
            "heldout_draws",
            "uncertainty",
            "push",
            "supply_drop",
            "setpoint",
        },
    )
    duration = get_quantity(st, "study", "duration", "s", lo=1.0, hi=120.0)
    times = get_quantity_list(
        sc, "scenarios", "disturbance_times", "s", lo=0.0, hi=duration - 1.0, default=()
    )
    uncertainty = _uncertainty(sc, plant, params_ref)
    scenarios = Scenarios(
        beta0=get_quantity(
            sc, "scenarios", "beta0", "rad", lo=-0.5, hi=0.5, default=math.radians(5.0)
        ),
        disturbance_times=times,
        kick=get_quantity(sc, "scenarios", "kick", "rad/s", lo=0.0, hi=10.0, default=0.5),
        push=get_quantity(sc, "scenarios", "push", "rad/s", lo=-10.0, hi=10.0, default=0.0),
        supply_drop=_supply_drop(sc, plant, duration),
        setpoint=_setpoint(sc, duration),
        train_seeds=get_integer(sc, "scenarios", "train_seeds", lo=1, hi=64, default=4),
        heldout_seeds=get_integer(sc, "scenarios", "heldout_seeds", lo=1, hi=64, default=4),
        train_draws=get_integer(sc, "scenarios", "train_draws", lo=0, hi=MAX_DRAWS, default=2),
        heldout_draws=get_integer(sc, "scenarios", "heldout_draws", lo=0, hi=MAX_DRAWS, default=2),
        uncertainty=uncertainty,
    )
    entries = data.get("candidate", [])
    if not isinstance(entries, list) or not entries:
        raise ConfigError("candidate", "a study needs at least one [[candidate]]")
    candidates = [_candidate(e, f"candidate[{i}]", p0) for i, e in enumerate(entries)]
    if scenarios.setpoint is not None:
        for i, c in enumerate(candidates):
            if c.design not in TRACKING_DESIGNS:
                raise ConfigError(
                    f"candidate[{i}].design",
                    f"{c.name!r} is an {c.design!r} candidate, which does not track an arm "
                    "reference (scenarios.setpoint): its cost has no reference term; remove "
                    f"the candidate or the set point (designs that track one: {TRACKING_DESIGNS})",
                )
    by_name: dict[str, Candidate] = {}
    for i, c in enumerate(candidates):
        if c.name in by_name:
            raise ConfigError(
                f"candidate[{i}].name", f"{c.name!r} is used twice; names must be unique"
            )
        by_name[c.name] = c
    sweeps = data.get("sweep", [])
    if not isinstance(sweeps, list):
        raise ConfigError("sweep", "expected [[sweep]] tables")
    groups: set[str] = set()
    for i, entry in enumerate(sweeps):
        points = _sweep_candidates(entry, f"sweep[{i}]", by_name, p0)
        group = points[0].group
        if group in groups or group in by_name:
            raise ConfigError(
                f"sweep[{i}].name",
                f"{group!r} is already a sweep or candidate name; sweep names must be unique",
            )
        groups.add(group)
        candidates += points
    names = {c.name for c in candidates}
    if len(names) != len(candidates):  # e.g. two points that print alike (0.1, 0.1000001)
        twice = sorted(
            {c.name for c in candidates if [d.name for d in candidates].count(c.name) > 1}
        )
        raise ConfigError("sweep", f"candidate names {twice} occur twice; give distinct values")
    tuning = _tuning(data, names)
    if tuning.enabled and scenarios.setpoint is not None:
        raise ConfigError(
            "tuning.enabled",
            "the tuning cost (synthesis.tune) does not follow [scenarios] setpoint; tune in "
            "a study without the set point, or set enabled = false",
        )
    study = Study(
        name=name,
        plant=plant,
        duration=duration,
        substeps=get_integer(st, "study", "substeps", lo=1, hi=100, default=10),
        pwm=get_choice(st, "study", "pwm", ("averaged", "resolved"), default="resolved"),
        seed=get_integer(st, "study", "seed", lo=0, hi=2**31 - 1, default=0),
        scenarios=scenarios,
        candidates=tuple(candidates),
        tuning=tuning,
        selection=_selection(data, names),
        source=base_dir,
    )
    return shrink(study) if quick else study


def shrink(study: Study) -> Study:
    """The ``--quick`` study: 2 held-out seeds, no draws, every 3rd sweep point, no train
    runs and no tuning (its compilation alone takes most of a minute)."""
    sc = dataclasses.replace(
        study.scenarios, train_seeds=2, heldout_seeds=2, train_draws=0, heldout_draws=0
    )
    keep = [c for i, c in enumerate(study.candidates) if c.group == "candidate" or i % 3 == 0]
    tuning = dataclasses.replace(study.tuning, enabled=False)
    return dataclasses.replace(
        study, scenarios=sc, candidates=tuple(keep), tuning=tuning, quick=True
    )


def read_toml(path: str | Path) -> dict:
    """Parse a study file (strict UTF-8 TOML); a missing or malformed file is a
    ConfigError naming it; so is a ``study`` entry that is not a table (the command
    reads ``[study] kind`` before validating the rest)."""
    data = read_config(path, what="study file")
    if not isinstance(data.get("study", {}), dict):
        raise ConfigError("study", f"expected a table [study], got {show(data['study'])}")
    return data


def load_study(path: str | Path, *, quick: bool = False) -> Study:
    """Read and validate a comparison study (``[study] kind = "compare"``, the default)."""
    return study_from_mapping(read_toml(path), base_dir=Path(path).parent, quick=quick)
