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

import math
from dataclasses import dataclass, field
from pathlib import Path

from runtime import paper
from runtime.control.pressure import MAPPINGS
from runtime.errors import ConfigError
from runtime.physics.params import PlantParams, load_params
from runtime.units import BAR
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

CANDIDATE_DESIGNS = ("lqg-paper", "lqg-aware", "mpc")  # a study candidate's `design`
EMITTABLE = CANDIDATE_DESIGNS  # what the runtime artifact holds: all (LQG; MPC with its LQG)
METRICS = (
    "balanced_rate",
    "fell_time_s",
    "alpha_p2p_deg",
    "beta_rms_deg",
    "beta_peak_deg",
    "recovery_s",
    "p_track_rms_bar",
    "air_g",
    "pulses_per_s",
    "p_peak_bar",
    "violation_rate",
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
}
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
    loop's tau_p but keeps the model the gains were tuned on).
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
    group: str = "candidate"


@dataclass(frozen=True)
class Scenarios:
    beta0: float  # rad
    disturbance_times: tuple[float, ...]  # s
    kick: float  # rad/s added to the pendulum rate at each disturbance
    train_seeds: int
    heldout_seeds: int
    train_draws: int
    heldout_draws: int
    uncertainty: dict[str, float]  # "group.key" -> relative half-width of a uniform draw


@dataclass(frozen=True)
class Tuning:
    enabled: bool
    base: str
    parameters: tuple[str, ...]
    iterations: int
    learning_rate: float
    horizon: float  # s
    batch: int


@dataclass(frozen=True)
class Selection:
    require: dict[str, tuple[str, float]]  # metric -> (">=" or "<=", bound)
    minimize: str
    then: str
    baseline: str
    air_budget_factor: float  # chosen may use at most this times the baseline's air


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
    )


def _sweep_candidates(
    entry: dict, key: str, by_name: dict[str, Candidate], p0: float
) -> list[Candidate]:
    import dataclasses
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
            changes[attr] = float(v) * factor
            label.append(f"{axis}={v:g}")
        if "c_bypass" in changes:
            changes["bypass"] = True
        out.append(
            dataclasses.replace(
                by_name[base], name=f"{name}[{','.join(label)}]", group=name, **changes
            )
        )
    return out


def _selection(data: dict, names: set[str]) -> Selection:
    table = get_table(
        data, "selection", {"require", "minimize", "then", "baseline", "air_budget_factor"}
    )
    require = {}
    rules = table.get("require", {})
    if not isinstance(rules, dict):
        raise ConfigError(
            "selection.require",
            f'expected a table {{ metric = [">=" or "<=", number], ... }}, got {show(rules)}',
        )
    for metric, rule in rules.items():
        full = f"selection.require.{metric}"
        if metric not in METRICS:
            raise ConfigError(full, f"not a computed metric; metrics: {METRICS}")
        if not (
            isinstance(rule, list)
            and len(rule) == 2
            and isinstance(rule[0], str)
            and rule[0] in (">=", "<=")
        ):
            raise ConfigError(full, f'expected [">=" or "<=", number], got {show(rule)}')
        require[metric] = (rule[0], check_number(full, rule[1]))
    if "minimize" not in table:
        raise ConfigError("selection.minimize", f"missing; give one of {METRICS}")
    chosen = {"minimize": table["minimize"], "then": table.get("then", table["minimize"])}
    for key, metric in chosen.items():
        if not isinstance(metric, str) or metric not in METRICS:
            raise ConfigError(
                f"selection.{key}", f"{show(metric)} is not a computed metric; metrics: {METRICS}"
            )
    baseline = table.get("baseline")
    if not isinstance(baseline, str) or baseline not in names:
        raise ConfigError("selection.baseline", f"{show(baseline)} is not a candidate")
    return Selection(
        require=require,
        minimize=chosen["minimize"],
        then=chosen["then"],
        baseline=table["baseline"],
        air_budget_factor=get_number(
            table, "selection", "air_budget_factor", lo=0.1, hi=100.0, default=1.0
        ),
    )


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
    extra = set(data) - {"study", "scenarios", "candidate", "sweep", "tuning", "selection"}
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
        },
    )
    duration = get_quantity(st, "study", "duration", "s", lo=1.0, hi=120.0)
    times = get_quantity_list(
        sc, "scenarios", "disturbance_times", "s", lo=0.0, hi=duration - 1.0, default=()
    )
    uncertainty = sc.get("uncertainty", {})
    if not isinstance(uncertainty, dict):
        raise ConfigError(
            "scenarios.uncertainty",
            f'expected a table {{ "group.key" = 0.2 }}, got {show(uncertainty)}',
        )
    known = plant.as_dict()
    for k in uncertainty:
        if k not in known:
            raise ConfigError(f"scenarios.uncertainty.{k}", "unknown plant parameter")
        get_number(uncertainty, "scenarios.uncertainty", k, lo=0.0, hi=0.9)
    scenarios = Scenarios(
        beta0=get_quantity(
            sc, "scenarios", "beta0", "rad", lo=-0.5, hi=0.5, default=math.radians(5.0)
        ),
        disturbance_times=times,
        kick=get_quantity(sc, "scenarios", "kick", "rad/s", lo=0.0, hi=10.0, default=0.5),
        train_seeds=get_integer(sc, "scenarios", "train_seeds", lo=1, hi=64, default=4),
        heldout_seeds=get_integer(sc, "scenarios", "heldout_seeds", lo=1, hi=64, default=4),
        train_draws=get_integer(sc, "scenarios", "train_draws", lo=0, hi=64, default=2),
        heldout_draws=get_integer(sc, "scenarios", "heldout_draws", lo=0, hi=64, default=2),
        uncertainty={k: float(v) for k, v in uncertainty.items()},
    )
    entries = data.get("candidate", [])
    if not isinstance(entries, list) or not entries:
        raise ConfigError("candidate", "a study needs at least one [[candidate]]")
    candidates = [_candidate(e, f"candidate[{i}]", p0) for i, e in enumerate(entries)]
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
    study = Study(
        name=name,
        plant=plant,
        duration=duration,
        substeps=get_integer(st, "study", "substeps", lo=1, hi=100, default=10),
        pwm=get_choice(st, "study", "pwm", ("averaged", "resolved"), default="resolved"),
        seed=get_integer(st, "study", "seed", lo=0, hi=2**31 - 1, default=0),
        scenarios=scenarios,
        candidates=tuple(candidates),
        tuning=_tuning(data, names),
        selection=_selection(data, names),
        source=base_dir,
    )
    return shrink(study) if quick else study


def shrink(study: Study) -> Study:
    """The ``--quick`` study: 2 held-out seeds, no draws, every 3rd sweep point, no train
    runs and no tuning (its compilation alone takes most of a minute)."""
    import dataclasses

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
