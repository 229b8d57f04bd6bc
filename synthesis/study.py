"""Study files (TOML): plant, scenarios, candidates, sweeps, tuning and the selection rule.

Everything is validated before any simulation: an unknown candidate design, metric or
parameter, a sweep with an empty range, or a selection rule over a metric that is not
computed raises :class:`~runtime.errors.ConfigError` naming the key (exit code 2).
See ``studies/paper.toml`` for the annotated default.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from runtime.errors import ConfigError
from runtime.physics.params import PlantParams, load_params
from synthesis.config import get_integer, get_number, get_quantity, get_table

DESIGNS = ("lqg-paper", "lqg-aware", "mpc")
EMITTABLE = ("lqg-paper", "lqg-aware")  # artifact kinds the runtime loads
MAPPINGS = {"eq15": 0.0, "bias": 1.0}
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
# candidate settings a sweep may vary, with their SI unit (values in the file use the
# file unit named in SWEEP_UNITS)
SWEEPABLE = {
    "jitter_bar": ("jitter_amp", 1e5),
    "jitter_flips": ("jitter_flips", 1.0),
    "c_bypass_lsbar": ("c_bypass", 1e-8),
    "p_bias_bar": ("p_bias_offset", 1e5),
    "q_scale": ("q_scale", 1.0),
    "r_scale": ("r_scale", 1.0),
    "tau_p_ms": ("tau_p", 1e-3),
}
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
    p_bias_offset: float = 1e5
    tau_p: float = 0.02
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
        raise ConfigError(key, "expected a table")
    extra = set(entry) - CANDIDATE_KEYS
    if extra:
        raise ConfigError(
            f"{key}.{sorted(extra)[0]}", f"unknown key; allowed: {sorted(CANDIDATE_KEYS)}"
        )
    name = entry.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{key}.name", "missing or empty")
    design = entry.get("design")
    if design not in DESIGNS:
        raise ConfigError(f"{key}.design", f"{design!r} is not one of {DESIGNS}")
    mapping = entry.get("mapping", "eq15")
    if mapping not in MAPPINGS:
        raise ConfigError(f"{key}.mapping", f"{mapping!r} is not one of {sorted(MAPPINGS)}")
    bypass = entry.get("bypass", False)
    if not isinstance(bypass, bool):
        raise ConfigError(f"{key}.bypass", f"{bypass!r} is not true or false")
    p_bias = get_quantity(entry, key, "p_bias", "Pa", lo=p0, hi=6e5, default=p0 + 1e5)
    return Candidate(
        name=name,
        design=design,
        jitter_amp=get_quantity(entry, key, "jitter", "Pa", lo=0.0, hi=0.5e5, default=0.0),
        jitter_flips=get_number(entry, key, "jitter_flips", lo=0.0, hi=200.0, default=60.0),
        bypass=bypass,
        c_bypass=get_quantity(entry, key, "c_bypass", "m3/(s*Pa)", lo=0.0, hi=2e-8, default=3e-9),
        mapping=mapping,
        p_bias_offset=p_bias - p0,
        tau_p=get_quantity(entry, key, "tau_p", "s", lo=1e-3, hi=0.2, default=0.02),
        q_scale=get_number(entry, key, "q_scale", lo=1e-3, hi=1e3, default=1.0),
        r_scale=get_number(entry, key, "r_scale", lo=1e-3, hi=1e3, default=1.0),
    )


def _sweep_candidates(entry: dict, key: str, by_name: dict[str, Candidate]) -> list[Candidate]:
    import dataclasses
    import itertools

    if not isinstance(entry, dict):
        raise ConfigError(key, "expected a table")
    allowed = {"name", "base", *SWEEPABLE}
    extra = set(entry) - allowed
    if extra:
        raise ConfigError(f"{key}.{sorted(extra)[0]}", f"unknown key; allowed: {sorted(allowed)}")
    name, base = entry.get("name"), entry.get("base")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{key}.name", "missing or empty")
    if base not in by_name:
        raise ConfigError(
            f"{key}.base", f"{base!r} is not a candidate; candidates: {sorted(by_name)}"
        )
    axes = []
    for axis in (k for k in entry if k in SWEEPABLE):
        values = entry[axis]
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{key}.{axis}", "a sweep range must be a non-empty list of numbers")
        for v in values:
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not math.isfinite(v)
                or v < 0
            ):
                raise ConfigError(f"{key}.{axis}", f"{v!r} is not a finite number >= 0")
        axes.append((axis, values))
    if not axes:
        raise ConfigError(key, f"a sweep needs at least one axis of {sorted(SWEEPABLE)}")
    out = []
    for combo in itertools.product(*(values for _, values in axes)):
        changes, label = {}, []
        for (axis, _), v in zip(axes, combo, strict=True):
            attr, factor = SWEEPABLE[axis]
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
    for metric, rule in table.get("require", {}).items():
        if metric not in METRICS:
            raise ConfigError(
                f"selection.require.{metric}", f"not a computed metric; metrics: {METRICS}"
            )
        if not (isinstance(rule, list) and len(rule) == 2 and rule[0] in (">=", "<=")):
            raise ConfigError(
                f"selection.require.{metric}", f'expected [">=" or "<=", number], got {rule!r}'
            )
        require[metric] = (rule[0], get_number({"v": rule[1]}, f"selection.require.{metric}", "v"))
    for key in ("minimize", "then"):
        if table.get(key) not in METRICS:
            raise ConfigError(
                f"selection.{key}",
                f"{table.get(key)!r} is not a computed metric; metrics: {METRICS}",
            )
    if table.get("baseline") not in names:
        raise ConfigError("selection.baseline", f"{table.get('baseline')!r} is not a candidate")
    return Selection(
        require=require,
        minimize=table["minimize"],
        then=table["then"],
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
        raise ConfigError("tuning.enabled", f"{enabled!r} is not true or false")
    if not enabled:
        return Tuning(False, "", (), 0, 0.0, 0.0, 0)
    if table.get("base") not in names:
        raise ConfigError("tuning.base", f"{table.get('base')!r} is not a candidate")
    params = table.get("parameters", list(TUNABLE))
    if not isinstance(params, list) or not params or any(p not in TUNABLE for p in params):
        raise ConfigError(
            "tuning.parameters", f"{params!r}: choose a non-empty subset of {TUNABLE}"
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
        raise ConfigError("study.kind", f"{st.get('kind')!r}: expected 'compare' or 'figure'")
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
    times = sc.get("disturbance_times", [])
    if not isinstance(times, list) or any(not isinstance(t, int | float) or t < 0 for t in times):
        raise ConfigError(
            "scenarios.disturbance_times", f"{times!r} is not a list of times [s] >= 0"
        )
    uncertainty = sc.get("uncertainty", {})
    known = plant.as_dict()
    for k in uncertainty:
        if k not in known:
            raise ConfigError(f"scenarios.uncertainty.{k}", "unknown plant parameter")
        get_number(uncertainty, "scenarios.uncertainty", k, lo=0.0, hi=0.9)
    duration = get_quantity(st, "study", "duration", "s", lo=1.0, hi=120.0)
    if times and max(times) >= duration - 1.0:
        raise ConfigError(
            "scenarios.disturbance_times", "every disturbance must come >= 1 s before the end"
        )
    scenarios = Scenarios(
        beta0=get_quantity(
            sc, "scenarios", "beta0", "rad", lo=-0.5, hi=0.5, default=math.radians(5.0)
        ),
        disturbance_times=tuple(float(t) for t in times),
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
    by_name = {c.name: c for c in candidates}
    if len(by_name) != len(candidates):
        raise ConfigError("candidate", "candidate names must be unique")
    sweeps = data.get("sweep", [])
    if not isinstance(sweeps, list):
        raise ConfigError("sweep", "expected [[sweep]] tables")
    for i, s in enumerate(sweeps):
        candidates += _sweep_candidates(s, f"sweep[{i}]", by_name)
    names = {c.name for c in candidates}
    study = Study(
        name=str(st.get("name", "study")),
        plant=plant,
        duration=duration,
        substeps=get_integer(st, "study", "substeps", lo=1, hi=100, default=10),
        pwm=st.get("pwm", "resolved")
        if st.get("pwm", "resolved") in ("averaged", "resolved")
        else _bad_pwm(st),
        seed=get_integer(st, "study", "seed", lo=0, hi=2**31 - 1, default=0),
        scenarios=scenarios,
        candidates=tuple(candidates),
        tuning=_tuning(data, names),
        selection=_selection(data, names),
        source=base_dir,
    )
    return shrink(study) if quick else study


def _bad_pwm(st: dict):
    raise ConfigError("study.pwm", f"{st.get('pwm')!r} is not one of ['averaged', 'resolved']")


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
    """Parse a study file; a missing or malformed file is a ConfigError naming it."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(str(path), "study file not found")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from None


def load_study(path: str | Path, *, quick: bool = False) -> Study:
    """Read and validate a comparison study (``[study] kind = "compare"``, the default)."""
    return study_from_mapping(read_toml(path), base_dir=Path(path).parent, quick=quick)
