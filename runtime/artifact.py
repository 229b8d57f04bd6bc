"""The controller artifact: one directory with ``controller.json`` and ``controller.npz``.

``controller.json`` holds the schema version, kind, rates, timing, signal labels with
units, limits, the pressure-loop settings (with the controller's valve, gas and bladder
models), the plant-parameter digest, provenance and evaluation metrics.
``controller.npz`` holds the matrices of the outer law and known-answer vectors (a
measurement sequence and the inputs the law must return for it). :func:`load` validates
everything and raises :class:`~runtime.errors.ArtifactError` naming the field; an
artifact that fails validation is never armed. Loadable with numpy alone.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.control.lqg import LqgParams, LqgState, lqg_init, lqg_update, validate_lqg_params
from runtime.control.mpc import MpcParams, OsqpSettings
from runtime.control.nmpc import SYMBOL as NMPC_SYMBOL
from runtime.control.nmpc import NmpcArtifact, NmpcParams, open_library, sha256_file
from runtime.control.pressure import PressureLoopParams
from runtime.errors import ArtifactError, ConfigError
from runtime.fileio import dumps_json, parse_json, read_text
from runtime.physics.params import (
    BladderParams,
    GasParams,
    ValveParams,
    check_field,
    check_laminar_band,
    params_from_si,
)
from runtime.physics.plant import PWM_MODES

SCHEMA_VERSION = 1
KINDS = ("lqg", "mpc", "nmpc")  # (n)mpc: on the LQG estimate, LQG as its fallback
SOLVERS = ("daqp", "osqp")  # QP solvers of an mpc artifact; without the field: osqp (older)
LQG_FIELDS = ("A_d", "B_d", "C", "K", "L", "u_max", "y_scale", "u_scale")
NESTED = {"gas": GasParams, "valve": ValveParams, "bladder": BladderParams}
# admissible ranges of the scalar pressure-loop settings (SI units)
PRESSURE_RANGES = {
    "rate": (1.0, 10_000.0),
    "tau_p": (1e-4, 1.0),
    "kappa": (1.0, 1.4),
    "filter_hz": (0.1, 5_000.0),
    "mapping": (0.0, 1.0),
    "p_bias": (0.0, 10e5),
    "p_max": (0.5e5, 10e5),
    "bypass_on": (0.0, 1.0),
    "c_bypass": (0.0, 1e-7),
    "jitter_amp": (0.0, 1e5),
    "jitter_flips": (0.0, 1e4),
}
# the fields of controller.json, and the arrays of controller.npz with their ranks
TOP_KEYS = {
    "schema_version", "kind", "name", "rates", "timing", "signals", "limits", "pressure_loop",
    "meta", "solver", "osqp", "nmpc",
}  # fmt: skip
# kind "nmpc": the "nmpc" table's keys; the library and source files sit beside the json
NMPC_KEYS = {
    "library", "source", "sha256", "source_sha256", "symbol", "horizon", "u_min", "u_max",
    "du_max", "time_limit", "startup_iterations",
}  # fmt: skip
NMPC_LIBRARY, NMPC_SOURCE = "nmpc_tick.so", "nmpc_tick.c"
ARRAY_RANKS = {
    "A_d": 2, "B_d": 2, "C": 2, "K": 2, "L": 2, "u_max": 1, "y_scale": 1, "u_scale": 1,
    "known_y": 2, "known_u": 1,
}  # fmt: skip
STRING_ARRAYS = ("mpc_slew",)  # read by MpcParams.from_arrays, not as numbers
SIGNALS_Y = [["alpha", "rad"], ["beta", "rad"], ["delta_p", "Pa"]]
SIGNAL_U = ["delta_p_des", "Pa"]
MAX_STATES, MAX_KNOWN, MAX_HORIZON = 64, 10_000, 500
SCALE_PA_MAX = 1e6  # Pa, largest pressure size of one normalised unit
SLACK_MAX = 1e9  # largest slack weight of an MPC artifact (cost units)
SUPPLY_MAX = 2e6  # Pa, largest supply pressure of an MPC's flow slew (as SupplyParams.p_src)
# supervisor limits every artifact must carry, with their admissible ranges (SI units)
LIMIT_RANGES = {
    "p_trip": (1.02e5, 5.5e5),  # below the 4.5 bar (gauge) bladder rating, paper Sec. II
    "alpha_max": (0.0, 1.6),
    "beta_max": (0.0, 1.6),
    "u_max": (0.0, 10.0),
}


@dataclass(frozen=True)
class Controller:
    """A validated controller, ready for the runtime loop.

    Attributes:
        name: design name; kind: ``"lqg"``, or ``"mpc"`` (MPC on the LQG's estimate, with
            the LQG's own input as the fallback when a solve fails or overruns).
        law: parameters of the outer law (normalised units, see runtime.control.lqg).
        pressure: the 200 Hz inner loop settings.
        inner_hz, outer_hz: loop rates [Hz]; compute_delay_ticks: inner ticks between an
            outer measurement and the application of its input.
        limits: supervisor limits in SI (e.g. ``p_trip`` [Pa], ``alpha_max`` [rad]).
        meta: provenance (plant digest, study, source commit) and evaluation metrics.
        mpc: the MPC problem (kind ``"mpc"`` only).
        solver: its QP solver, ``"daqp"`` or ``"osqp"`` (kind ``"mpc"`` only; an artifact
            without the field is ``"osqp"``). DAQP runs with the runtime's own limits
            (``runtime.control.mpc.DaqpSettings``), so ``osqp`` is None for it and
            ``MpcSolver(mpc, settings=osqp)`` picks the artifact's solver.
        osqp: the OSQP settings (solver ``"osqp"`` only).
        nmpc: the generated NMPC library and its limits (kind ``"nmpc"`` only).
    """

    name: str
    kind: str
    law: LqgParams
    pressure: PressureLoopParams
    inner_hz: float
    outer_hz: float
    compute_delay_ticks: int
    limits: dict[str, float]
    meta: dict[str, Any]
    mpc: MpcParams | None = None
    solver: str | None = None
    osqp: OsqpSettings | None = None
    nmpc: NmpcArtifact | None = None

    @property
    def outer_every(self) -> int:
        return int(round(self.inner_hz / self.outer_hz))


def known_answer(law: LqgParams, y: np.ndarray) -> np.ndarray:
    """Inputs (n,) the law returns for the measurement sequence ``y`` (n, p) from rest."""
    state: LqgState = lqg_init(law, xp=np)
    out = []
    for y_k in y:
        state, u = lqg_update(law, state, y_k, xp=np)
        out.append(float(u[0]))
    return np.asarray(out)


def closed_loop_radius(law: LqgParams) -> float:
    """Spectral radius of the law closed around its own design model (A_d, B_d, C)."""
    a, b, c, k, gain = law.A_d, law.B_d, law.C, law.K, law.L
    # x+ = A x - B K xh;  xh+ = (I - L C)(A - B K) xh + L C (A x - B K xh)
    #                         = L C A x + ((I - L C) A - B K) xh
    top = np.hstack([a, -b @ k])
    bottom = np.hstack([gain @ c @ a, (np.eye(a.shape[0]) - gain @ c) @ a - b @ k])
    return float(np.max(np.abs(np.linalg.eigvals(np.vstack([top, bottom])))))


def _pressure_to_json(p: PressureLoopParams) -> dict:
    out = {}
    for f in dataclasses.fields(p):
        value = getattr(p, f.name)
        out[f.name] = dataclasses.asdict(value) if f.name in NESTED else float(value)
    return out


def save(
    directory: str | Path,
    *,
    name: str,
    law: LqgParams,
    pressure: PressureLoopParams,
    limits: dict[str, float],
    compute_delay_ticks: int,
    meta: dict[str, Any],
    known_y: np.ndarray,
    mpc: MpcParams | None = None,
    solver: str | None = None,
    osqp: OsqpSettings | None = None,
    nmpc: NmpcParams | None = None,
    nmpc_code: tuple[str, bytes] | None = None,
) -> Path:
    """Write ``controller.json`` and ``controller.npz`` into ``directory`` (created if
    absent). It never overwrites: an existing artifact there is refused. Commands write
    into a stage (:func:`runtime.outdir.staged_output`), which is what makes the whole
    output appear at once or not at all.

    The known-answer inputs are computed here from ``known_y`` (n, p) with the law itself
    and stored, so :func:`load` can check that whoever loads it reproduces them.

    With ``mpc``, ``solver`` names its QP solver: ``"daqp"`` (written as ``"solver":
    "daqp"``), or ``"osqp"`` with ``osqp`` settings (defaults if None), written as the
    ``"osqp"`` table alone, the form older artifacts have, in which the table names the
    solver (so every field an artifact holds is one :func:`load` requires). ``solver``
    None means ``"osqp"`` when ``osqp`` is given, else ``"daqp"``.

    With ``nmpc`` (kind ``"nmpc"``), ``nmpc_code`` is the generated (C source, shared
    library bytes) (``synthesis.nmpc.generate``): both are written beside the json, which
    records their SHA-256 and the exported symbol.

    Raises:
        ArtifactError: ``solver`` unknown, given without ``mpc``, or ``osqp`` settings
            given for DAQP; ``nmpc`` with ``mpc`` or without ``nmpc_code``.
    """
    directory = Path(directory)
    if solver is None and mpc is not None:
        solver = "osqp" if osqp is not None else "daqp"
    if mpc is None and (solver is not None or osqp is not None):
        raise ArtifactError("solver", "a solver and its settings belong to an MPC only")
    if solver is not None and solver not in SOLVERS:
        raise ArtifactError("solver", f"{_short(solver)} is not one of {SOLVERS}")
    if solver == "daqp" and osqp is not None:
        raise ArtifactError("osqp", "OSQP settings given for solver 'daqp'")
    if nmpc is not None and (mpc is not None or nmpc_code is None):
        raise ArtifactError("nmpc", "an NMPC needs its generated code and excludes an MPC")
    doc = {
        "schema_version": SCHEMA_VERSION,
        "kind": "nmpc" if nmpc is not None else ("lqg" if mpc is None else "mpc"),
        "name": name,
        "rates": {"inner_hz": float(pressure.rate), "outer_hz": float(1.0 / law.dt)},
        "timing": {"compute_delay_ticks": int(compute_delay_ticks)},
        "signals": {
            "y": [["alpha", "rad"], ["beta", "rad"], ["delta_p", "Pa"]][: law.C.shape[0]],
            "u": ["delta_p_des", "Pa"],
        },
        "limits": {k: float(v) for k, v in limits.items()},
        "pressure_loop": _pressure_to_json(pressure),
        "meta": meta,
    }
    if nmpc is not None:
        source, library = nmpc_code
        doc["nmpc"] = {
            "library": NMPC_LIBRARY,
            "source": NMPC_SOURCE,
            "sha256": hashlib.sha256(library).hexdigest(),
            "source_sha256": hashlib.sha256(source.encode()).hexdigest(),
            "symbol": NMPC_SYMBOL,
            "horizon": int(nmpc.horizon),
            "startup_iterations": int(nmpc.startup_iterations),
            **{k: float(getattr(nmpc, k)) for k in ("u_min", "u_max", "du_max", "time_limit")},
        }
    if solver == "daqp":
        doc["solver"] = solver
    elif solver == "osqp":
        doc["osqp"] = (osqp or OsqpSettings()).to_dict()
    arrays = {f: np.asarray(getattr(law, f), dtype=float) for f in LQG_FIELDS}
    if mpc is not None:
        arrays.update({f"mpc_{k}": v for k, v in mpc.to_arrays().items()})
    arrays["known_y"] = np.asarray(known_y, dtype=float)
    arrays["known_u"] = known_answer(law, arrays["known_y"])
    json_path, npz_path = directory / "controller.json", directory / "controller.npz"
    if json_path.exists() or npz_path.exists():
        raise ArtifactError(str(directory), "already holds an artifact: save into a new directory")
    directory.mkdir(parents=True, exist_ok=True)
    json_path.write_text(dumps_json(doc))  # an undefined metric: null with its reason
    np.savez(npz_path, **arrays)
    if nmpc is not None:
        (directory / NMPC_SOURCE).write_text(nmpc_code[0])
        (directory / NMPC_LIBRARY).write_bytes(nmpc_code[1])
    return directory


def _short(value: Any, limit: int = 60) -> str:
    try:
        text = repr(value)
    except ValueError:  # an integer beyond Python's digit limit for str()
        return "an integer with too many digits"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _get(doc: dict, path: str, kind: type | tuple[type, ...]) -> Any:
    node: Any = doc
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ArtifactError(path, "missing")
        node = node[part]
    if isinstance(node, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise ArtifactError(path, f"expected {_kind_name(kind)}, got bool {node!r}")
    if not isinstance(node, kind):
        raise ArtifactError(
            path, f"expected {_kind_name(kind)}, got {type(node).__name__} {_short(node)}"
        )
    return node


def _kind_name(kind: type | tuple[type, ...]) -> str:
    names = {dict: "an object", str: "a string", int: "an integer", float: "a number"}
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join(dict.fromkeys(names.get(k, k.__name__) for k in kinds))


def _finite_number(doc: dict, path: str, *, lo: float = -math.inf, hi: float = math.inf) -> float:
    raw = _get(doc, path, (int, float))
    try:
        value = float(raw)
    except OverflowError:  # a 400-digit integer
        value = math.inf
    if not (math.isfinite(value) and lo <= value <= hi):
        raise ArtifactError(path, f"{_short(raw)} is not a finite number in [{lo:g}, {hi:g}]")
    return value


def _integer(doc: dict, path: str, *, lo: int, hi: int) -> int:
    value = _get(doc, path, int)
    if not lo <= value <= hi:
        raise ArtifactError(path, f"{_short(value)} is not an integer in [{lo}, {hi}]")
    return value


def _nested_params(doc: dict, key: str, cls: type) -> Any:
    """A controller model (gas, valve, bladder): exactly its fields, each finite and inside
    the interval the plant parameter files allow (``runtime.physics.params``)."""
    table = _get(doc, f"pressure_loop.{key}", dict)
    names = [f.name for f in dataclasses.fields(cls)]
    if set(table) != set(names):
        raise ArtifactError(f"pressure_loop.{key}", f"expected exactly the fields {names}")
    values = {}
    for name in names:
        path = f"pressure_loop.{key}.{name}"
        values[name] = _finite_number(doc, path)
        try:
            check_field(path, cls, name, values[name])
        except ConfigError as exc:
            raise ArtifactError(exc.key, exc.message) from None
    return cls(**values)


def _pressure_from_json(doc: dict) -> PressureLoopParams:
    table = _get(doc, "pressure_loop", dict)
    names = [f.name for f in dataclasses.fields(PressureLoopParams)]
    if set(table) != set(names):
        raise ArtifactError("pressure_loop", f"expected exactly the fields {names}")
    values = {
        n: _finite_number(doc, f"pressure_loop.{n}", lo=lo, hi=hi)
        for n, (lo, hi) in PRESSURE_RANGES.items()
    }
    for n in ("mapping", "bypass_on"):
        if values[n] not in (0.0, 1.0):
            raise ArtifactError(f"pressure_loop.{n}", f"{values[n]!r} must be 0 or 1")
    if values["filter_hz"] >= values["rate"] / 2:
        raise ArtifactError("pressure_loop.filter_hz", "must lie below the Nyquist frequency")
    values.update({n: _nested_params(doc, n, cls) for n, cls in NESTED.items()})
    try:
        check_laminar_band("pressure_loop.valve", values["valve"])
    except ConfigError as exc:
        raise ArtifactError(exc.key, exc.message) from None
    return PressureLoopParams(**values)


def _load_arrays(path: Path, kind: str) -> dict[str, np.ndarray]:
    """Every array of the npz: real numbers only, finite, of the rank its field has; the
    law's names, the known answers and (kind ``mpc`` only) ``mpc_*``, nothing else. The
    one string, ``mpc_slew`` (the MPC's slew mode), is checked by ``MpcParams``."""
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as data:
            raw = {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError, TypeError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise ArtifactError("controller.npz", f"unreadable: {exc}") from None
    for key in (*LQG_FIELDS, "known_y", "known_u"):
        if key not in raw:
            raise ArtifactError(f"controller.npz:{key}", "missing array")
    allowed = set(ARRAY_RANKS)
    for key in raw:
        if key not in allowed and not (kind == "mpc" and key.startswith("mpc_")):
            raise ArtifactError(
                f"controller.npz:{key}",
                f"unknown array in a {kind!r} artifact; allowed: {sorted(allowed)}",
            )
    arrays = {}
    for key, value in raw.items():
        if key in STRING_ARRAYS and kind == "mpc":
            continue
        if value.dtype.kind not in "fiu":  # bool, complex, strings, bytes, dates
            raise ArtifactError(
                f"controller.npz:{key}", f"dtype {value.dtype} is not real numbers; give float64"
            )
        if key in ARRAY_RANKS and value.ndim != ARRAY_RANKS[key]:
            raise ArtifactError(
                f"controller.npz:{key}",
                f"expected a {ARRAY_RANKS[key]}-D array, got shape {value.shape}",
            )
        arrays[key] = value.astype(float)
        if not np.all(np.isfinite(arrays[key])):
            raise ArtifactError(f"controller.npz:{key}", "contains NaN or Inf")
    n, p = arrays["A_d"].shape[0], arrays["C"].shape[0]
    if not 1 <= n <= MAX_STATES:
        raise ArtifactError("controller.npz:A_d", f"{n} states; allowed 1 to {MAX_STATES}")
    if p not in (2, 3):
        raise ArtifactError(
            "controller.npz:C", f"{p} outputs; the loop measures (alpha, beta[, delta_p]): 2 or 3"
        )
    if arrays["B_d"].shape[1:] != (1,):
        raise ArtifactError(
            "controller.npz:B_d", f"shape {arrays['B_d'].shape}: the law has one input (n, 1)"
        )
    if not 1 <= arrays["known_y"].shape[0] <= MAX_KNOWN:
        raise ArtifactError(
            "controller.npz:known_y", f"{arrays['known_y'].shape[0]} rows; allowed 1 to {MAX_KNOWN}"
        )
    return arrays


def _check_scales(law: LqgParams) -> None:
    """The runtime converts at its edges (y = y_phys / y_scale, Delta p_des = u * u_scale),
    outside what the known answers check: each scale > 0 and of a physical size (an angle
    unit up to 2 pi rad, a pressure unit up to SCALE_PA_MAX)."""
    limits = {
        "y_scale": [2 * math.pi, 2 * math.pi, SCALE_PA_MAX][: law.C.shape[0]],
        "u_scale": [SCALE_PA_MAX],
    }
    for name, his in limits.items():
        value = getattr(law, name)
        if not np.all((value > 0) & (value <= np.asarray(his))):
            raise ArtifactError(
                f"controller.npz:{name}",
                f"{value.tolist()}: each scale must lie in (0, {his}] (rad, rad, Pa)",
            )


def _numeric(key: str, fn, *args):
    """``fn(*args)`` with floating-point overflow and invalid operations raised: a law whose
    arithmetic overflows (entries near 1e300) is refused, naming ``key``."""
    try:
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            return fn(*args)
    except (FloatingPointError, np.linalg.LinAlgError) as exc:
        raise ArtifactError(
            key, f"numerically unusable ({exc}); give moderate finite values"
        ) from None


def _signals(doc: dict, p: int) -> None:
    """The signal labels must describe the law's inputs and outputs exactly."""
    expected = {"y": SIGNALS_Y[:p], "u": SIGNAL_U}
    got = _get(doc, "signals", dict)
    if set(got) != set(expected):
        raise ArtifactError("signals", f"expected exactly the keys {sorted(expected)}")
    for key, want in expected.items():
        if got[key] != want:
            raise ArtifactError(f"signals.{key}", f"{_short(got[key])}; expected {want}")


def _meta(doc: dict) -> dict[str, Any]:
    """The provenance deploy relies on: the plant (SI, every parameter in its range) and
    its digest, the evaluation's integration settings, the source commit and metrics."""
    meta = _get(doc, "meta", dict)
    try:
        plant = params_from_si(_get(doc, "meta.plant", dict), "meta.plant")
    except ArtifactError:
        raise
    except ConfigError as exc:
        raise ArtifactError(exc.key, exc.message) from None
    digest = _get(doc, "meta.plant_digest", str)
    if digest != plant.digest():
        raise ArtifactError(
            "meta.plant_digest",
            f"{_short(digest)} is not the digest of meta.plant ({plant.digest()})",
        )
    commit = _get(doc, "meta.source_commit", str)
    if not (0 < len(commit) <= 100 and commit.isprintable()):
        raise ArtifactError(
            "meta.source_commit", f"{_short(commit)}: a commit id (or 'unknown'), 1-100 characters"
        )
    _get(doc, "meta.metrics", dict)
    _get(doc, "meta.evaluation", dict)
    _integer(doc, "meta.evaluation.seed", lo=0, hi=2**63 - 1)
    duration = _finite_number(doc, "meta.evaluation.duration_s", lo=0.0, hi=3600.0)
    if not duration > 0:
        raise ArtifactError("meta.evaluation.duration_s", "must be > 0 s")
    _integer(doc, "meta.evaluation.substeps", lo=1, hi=1000)
    pwm = _get(doc, "meta.evaluation.pwm", str)
    if pwm not in PWM_MODES:
        raise ArtifactError("meta.evaluation.pwm", f"{_short(pwm)} is not one of {PWM_MODES}")
    return meta


def _osqp_settings(doc: dict) -> OsqpSettings:
    """OSQP settings with every value in a range a 200 Hz loop can use."""
    table = _get(doc, "osqp", dict)
    names = [f.name for f in dataclasses.fields(OsqpSettings)]
    if set(table) != set(names):
        raise ArtifactError("osqp", f"expected exactly the keys {names}")
    for name in ("eps_abs", "eps_rel"):
        _finite_number(doc, f"osqp.{name}", lo=0.0, hi=1.0)
    if not _finite_number(doc, "osqp.time_limit", lo=0.0, hi=1.0) > 0:
        raise ArtifactError("osqp.time_limit", "must be > 0 s")
    max_iter = _integer(doc, "osqp.max_iter", lo=1, hi=1_000_000)
    _integer(doc, "osqp.check_termination", lo=1, hi=max_iter)
    _get(doc, "osqp.polishing", bool)
    try:
        return OsqpSettings.from_dict(table)
    except ConfigError as exc:
        raise ArtifactError(exc.key, exc.message) from None


def _mpc_ranges(mpc: MpcParams, u_max: float) -> None:
    """The MPC's bounds inside the law's own (normalised units): input bounds within
    +-u_max, a rate bound no wider than the input range, |alpha| <= pi (x1 <= 1), slack
    weights up to SLACK_MAX (larger ones only make the QP ill-conditioned)."""
    checks = {
        "u_min": (-u_max <= mpc.u_min, f"must be >= -u_max = {-u_max:g}"),
        "u_max": (mpc.u_max <= u_max, f"must be <= the law's u_max = {u_max:g}"),
        "du_max": (mpc.du_max <= mpc.u_max - mpc.u_min, "must be <= u_max - u_min"),
        "x1_max": (mpc.x1_max <= 1.0, "must be <= 1 (|alpha| <= pi)"),
        "slack_linear": (mpc.slack_linear <= SLACK_MAX, f"must be <= {SLACK_MAX:g}"),
        "slack_quadratic": (mpc.slack_quadratic <= SLACK_MAX, f"must be <= {SLACK_MAX:g}"),
        "slew_p_src": (
            mpc.slew != "flow" or mpc.slew_p_src <= SUPPLY_MAX,
            f"must be <= {SUPPLY_MAX:g} Pa (the supply pressure of the flow slew)",
        ),
    }
    for name, (ok, rule) in checks.items():
        if not ok:
            raise ArtifactError(f"controller.npz:mpc_{name}", f"{getattr(mpc, name)!r} {rule}")


def _solver(doc: dict, kind: str) -> str | None:
    """The QP solver of an mpc artifact (None for lqg): ``doc["solver"]``, or ``"osqp"``
    where the field is absent (artifacts older than DAQP); ``"osqp"`` settings go with the
    OSQP solver and nothing else."""
    if kind != "mpc":
        for key in ("solver", "osqp"):
            if key in doc:
                raise ArtifactError(key, f"belongs to kind 'mpc' only (kind is {kind!r})")
        return None
    solver = _get(doc, "solver", str) if "solver" in doc else "osqp"
    if solver not in SOLVERS:
        raise ArtifactError("solver", f"{_short(solver)} is not one of {SOLVERS}")
    if (solver == "osqp") != ("osqp" in doc):
        raise ArtifactError(
            "osqp", f"required for solver 'osqp' only (solver is {solver!r}; without a "
            "solver field an artifact is 'osqp')",
        )  # fmt: skip
    return solver


def _load_mpc(
    doc: dict, path: Path, law: LqgParams, solver: str
) -> tuple[MpcParams, OsqpSettings | None]:
    """The MPC problem (from ``mpc_*`` arrays, integers kept) and its OSQP settings (None
    for DAQP)."""
    with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as data:
        raw = {k[4:]: np.asarray(data[k]) for k in data.files if k.startswith("mpc_")}
    horizon = raw.get("horizon")
    if horizon is not None and not (
        horizon.shape == ()
        and np.issubdtype(horizon.dtype, np.integer)
        and 1 <= int(horizon) <= MAX_HORIZON
    ):
        raise ArtifactError(
            "controller.npz:mpc_horizon", f"{_short(horizon)}: an integer in [1, {MAX_HORIZON}]"
        )
    model = raw.get("A_d")
    if (
        model is None
        or model.shape != law.A_d.shape
        or not np.allclose(model, law.A_d, rtol=1e-12, atol=0)
    ):
        raise ArtifactError("controller.npz:mpc_A_d", "the MPC model differs from the estimator's")
    try:
        mpc = _numeric("controller.npz:mpc", MpcParams.from_arrays, raw)
    except ArtifactError:
        raise
    except ConfigError as exc:
        raise ArtifactError(exc.key, str(exc)) from None
    _mpc_ranges(mpc, float(np.max(law.u_max)))
    settings = _osqp_settings(doc) if solver == "osqp" else None
    if mpc.A_d.shape != law.A_d.shape or not np.allclose(mpc.A_d, law.A_d, rtol=1e-12, atol=0):
        raise ArtifactError("controller.npz:mpc_A_d", "the MPC model differs from the estimator's")
    return mpc, settings


def _load_nmpc(doc: dict, directory: Path, law: LqgParams) -> NmpcArtifact:
    """The NMPC table: exactly NMPC_KEYS, files inside the artifact with the recorded
    SHA-256 (library and source), the library's symbols and signature (opened only after
    its hash matched), input limits inside the law's."""
    table = _get(doc, "nmpc", dict)
    if set(table) != NMPC_KEYS:
        raise ArtifactError("nmpc", f"expected exactly the keys {sorted(NMPC_KEYS)}")
    names = {}
    for key, fixed in (("library", NMPC_LIBRARY), ("source", NMPC_SOURCE)):
        names[key] = _get(doc, f"nmpc.{key}", str)
        if names[key] != fixed:
            raise ArtifactError(f"nmpc.{key}", f"{_short(names[key])}; expected {fixed!r}")
    for key in ("sha256", "source_sha256"):
        value = _get(doc, f"nmpc.{key}", str)
        if len(value) != 64 or any(ch not in "0123456789abcdef" for ch in value):
            raise ArtifactError(f"nmpc.{key}", f"{_short(value)} is not a hex SHA-256")
    symbol = _get(doc, "nmpc.symbol", str)
    if symbol != NMPC_SYMBOL:
        raise ArtifactError("nmpc.symbol", f"{_short(symbol)}; expected {NMPC_SYMBOL!r}")
    u_lim = float(np.max(law.u_max))
    params = NmpcParams(
        n_states=law.A_d.shape[0],
        horizon=_integer(doc, "nmpc.horizon", lo=1, hi=MAX_HORIZON),
        u_min=_finite_number(doc, "nmpc.u_min", lo=-u_lim, hi=0.0),
        u_max=_finite_number(doc, "nmpc.u_max", lo=0.0, hi=u_lim),
        du_max=_finite_number(doc, "nmpc.du_max", lo=0.0, hi=2 * u_lim),
        time_limit=_finite_number(doc, "nmpc.time_limit", lo=0.0, hi=1.0),
        startup_iterations=_integer(doc, "nmpc.startup_iterations", lo=1, hi=10),
    )
    if not (params.du_max > 0 and params.time_limit > 0 and params.u_min < params.u_max):
        raise ArtifactError("nmpc.du_max", "du_max, time_limit > 0 and u_min < u_max required")
    source = directory / NMPC_SOURCE
    if not source.is_file():
        raise ArtifactError("nmpc.source", f"{NMPC_SOURCE} is missing from the artifact")
    if sha256_file(source) != table["source_sha256"]:
        raise ArtifactError("nmpc.source_sha256", f"{NMPC_SOURCE} differs from the record")
    library = directory / NMPC_LIBRARY
    open_library(library, table["sha256"], symbol, params)  # raises naming the field
    return NmpcArtifact(params, library, table["sha256"], symbol, source)


def load(directory: str | Path) -> Controller:
    """Read and validate an artifact; raise :class:`ArtifactError` naming the bad field."""
    directory = Path(directory)
    json_path, npz_path = directory / "controller.json", directory / "controller.npz"
    if not json_path.is_file() or not npz_path.is_file():
        raise ArtifactError(str(directory), "not an artifact (controller.json/.npz missing)")
    try:  # strict: UTF-8, no duplicate keys (a second "alpha_max" must not relax a limit)
        doc = parse_json(read_text(json_path, what="controller.json"), "controller.json")
    except ConfigError as exc:
        raise ArtifactError(exc.key, exc.message) from None
    except ValueError as exc:  # an integer beyond Python's digit limit
        raise ArtifactError("controller.json", f"not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ArtifactError("controller.json", "top level must be an object")
    if _get(doc, "schema_version", int) != SCHEMA_VERSION:
        raise ArtifactError(
            "schema_version", f"{_short(doc['schema_version'])}; supported: {SCHEMA_VERSION}"
        )
    unknown = set(doc) - TOP_KEYS
    if unknown:
        raise ArtifactError(sorted(unknown)[0], f"unknown field; allowed: {sorted(TOP_KEYS)}")
    name = _get(doc, "name", str)
    if not (0 < len(name) <= 200 and name.isprintable()):
        raise ArtifactError("name", f"{_short(name)}: 1 to 200 printable characters")
    kind = _get(doc, "kind", str)
    if kind not in KINDS:
        raise ArtifactError("kind", f"{_short(kind)} is not one of {KINDS}")
    solver = _solver(doc, kind)
    inner = _finite_number(doc, "rates.inner_hz", lo=1.0, hi=10_000.0)
    outer = _finite_number(doc, "rates.outer_hz", lo=1.0, hi=inner)
    ratio = inner / outer
    if abs(ratio - round(ratio)) > 1e-9:
        raise ArtifactError("rates.outer_hz", f"{outer:g} Hz does not divide {inner:g} Hz")
    delay = _integer(doc, "timing.compute_delay_ticks", lo=0, hi=round(ratio))
    if set(_get(doc, "timing", dict)) != {"compute_delay_ticks"}:
        raise ArtifactError("timing", "expected exactly the key compute_delay_ticks")
    if set(_get(doc, "rates", dict)) != {"inner_hz", "outer_hz"}:
        raise ArtifactError("rates", "expected exactly the keys inner_hz, outer_hz")
    if set(_get(doc, "limits", dict)) != set(LIMIT_RANGES):
        raise ArtifactError("limits", f"expected exactly the keys {sorted(LIMIT_RANGES)}")
    limits = {
        k: _finite_number(doc, f"limits.{k}", lo=lo, hi=hi) for k, (lo, hi) in LIMIT_RANGES.items()
    }
    pressure = _pressure_from_json(doc)
    if abs(pressure.rate - inner) > 1e-9:
        raise ArtifactError("pressure_loop.rate", "must equal rates.inner_hz")
    if not pressure.gas.p0 < pressure.p_max <= limits["p_trip"]:
        raise ArtifactError(
            "pressure_loop.p_max",
            f"{pressure.p_max:g} Pa must lie above the ambient pressure_loop.gas.p0 "
            f"({pressure.gas.p0:g} Pa) and at most limits.p_trip ({limits['p_trip']:g} Pa)",
        )
    if pressure.mapping == 1.0 and not pressure.p_bias > pressure.gas.p0:
        raise ArtifactError(
            "pressure_loop.p_bias", f"{pressure.p_bias:g} Pa: the bias must lie above ambient"
        )
    meta = _meta(doc)
    arrays = _load_arrays(npz_path, kind)
    law = LqgParams(**{f: arrays[f] for f in LQG_FIELDS}, dt=1.0 / outer)
    try:
        validate_lqg_params(law)
    except ConfigError as exc:
        raise ArtifactError(exc.key, str(exc)) from None
    _check_scales(law)
    if not np.max(law.u_max) <= limits["u_max"]:
        raise ArtifactError(
            "controller.npz:u_max",
            f"{law.u_max.tolist()} exceeds the supervisor's limits.u_max ({limits['u_max']:g})",
        )
    _signals(doc, law.C.shape[0])
    radius = _numeric("controller.npz:K", closed_loop_radius, law)
    if not radius < 1.0:
        raise ArtifactError(
            "controller.npz:K", f"closed loop on the design model unstable (radius {radius:.4f})"
        )
    known_y, known_u = arrays["known_y"], arrays["known_u"]
    if (
        known_y.ndim != 2
        or known_y.shape[1] != law.C.shape[0]
        or known_u.shape != (known_y.shape[0],)
    ):
        raise ArtifactError("controller.npz:known_y", "shapes do not match the law")
    replay = _numeric("controller.npz:known_y", known_answer, law, known_y)
    if not np.allclose(replay, known_u, rtol=1e-9, atol=1e-12):
        raise ArtifactError(
            "controller.npz:known_u", "the law does not reproduce its known answers"
        )
    mpc, osqp_settings = _load_mpc(doc, npz_path, law, solver) if kind == "mpc" else (None, None)
    if kind != "nmpc" and "nmpc" in doc:
        raise ArtifactError("nmpc", f"belongs to kind 'nmpc' only (kind is {kind!r})")
    nmpc = _load_nmpc(doc, directory, law) if kind == "nmpc" else None
    return Controller(
        name=name,
        kind=kind,
        law=law,
        pressure=pressure,
        inner_hz=inner,
        outer_hz=outer,
        compute_delay_ticks=delay,
        limits=limits,
        meta=meta,
        mpc=mpc,
        solver=solver,
        osqp=osqp_settings,
        nmpc=nmpc,
    )
