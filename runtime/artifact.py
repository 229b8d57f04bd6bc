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
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.control.lqg import LqgParams, LqgState, lqg_init, lqg_update, validate_lqg_params
from runtime.control.mpc import MpcParams, OsqpSettings
from runtime.control.pressure import PressureLoopParams
from runtime.errors import ArtifactError, ConfigError
from runtime.physics.params import (
    BladderParams,
    GasParams,
    ValveParams,
    check_field,
    check_laminar_band,
)

SCHEMA_VERSION = 1
KINDS = ("lqg", "mpc")  # mpc: the MPC on the LQG estimate, LQG as its fallback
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
        mpc, osqp: the MPC problem and OSQP settings (kind ``"mpc"`` only).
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
    osqp: OsqpSettings | None = None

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
    osqp: OsqpSettings | None = None,
) -> Path:
    """Write ``controller.json`` and ``controller.npz`` into ``directory`` (created if
    absent). It never overwrites: an existing artifact there is refused. Commands write
    into a stage (:func:`runtime.outdir.staged_output`), which is what makes the whole
    output appear at once or not at all.

    The known-answer inputs are computed here from ``known_y`` (n, p) with the law itself
    and stored, so :func:`load` can check that whoever loads it reproduces them.
    """
    directory = Path(directory)
    doc = {
        "schema_version": SCHEMA_VERSION,
        "kind": "lqg" if mpc is None else "mpc",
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
    if mpc is not None:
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
    json_path.write_text(json.dumps(doc, indent=2, allow_nan=False))
    np.savez(npz_path, **arrays)
    return directory


def _reject_constant(token: str):
    raise ArtifactError("controller.json", f"non-finite number {token} is not allowed")


def _get(doc: dict, path: str, kind: type | tuple[type, ...]) -> Any:
    node: Any = doc
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ArtifactError(path, "missing")
        node = node[part]
    if isinstance(node, bool) or not isinstance(node, kind):
        raise ArtifactError(path, f"expected {kind}, got {type(node).__name__} {node!r}")
    return node


def _finite_number(doc: dict, path: str, *, lo: float = -math.inf, hi: float = math.inf) -> float:
    value = float(_get(doc, path, (int, float)))
    if not (math.isfinite(value) and lo <= value <= hi):
        raise ArtifactError(path, f"{value!r} is not a finite number in [{lo:g}, {hi:g}]")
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


def _load_arrays(path: Path) -> dict[str, np.ndarray]:
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as data:
            arrays = {k: np.asarray(data[k], dtype=float) for k in data.files}
    except (OSError, ValueError, TypeError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise ArtifactError("controller.npz", f"unreadable: {exc}") from None
    for key in (*LQG_FIELDS, "known_y", "known_u"):
        if key not in arrays:
            raise ArtifactError(f"controller.npz:{key}", "missing array")
    for key, value in arrays.items():
        if not np.all(np.isfinite(value)):
            raise ArtifactError(f"controller.npz:{key}", "contains NaN or Inf")
    return arrays


def _load_mpc(doc: dict, path: Path, law: LqgParams) -> tuple[MpcParams, OsqpSettings]:
    """The MPC problem (from ``mpc_*`` arrays, integers kept) and its OSQP settings."""
    with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as data:
        raw = {k[4:]: np.asarray(data[k]) for k in data.files if k.startswith("mpc_")}
    try:
        mpc = MpcParams.from_arrays(raw)
        settings = OsqpSettings.from_dict(_get(doc, "osqp", dict))
    except ConfigError as exc:
        raise ArtifactError(exc.key, str(exc)) from None
    if mpc.A_d.shape != law.A_d.shape or not np.allclose(mpc.A_d, law.A_d, rtol=1e-12, atol=0):
        raise ArtifactError("controller.npz:mpc_A_d", "the MPC model differs from the estimator's")
    return mpc, settings


def load(directory: str | Path) -> Controller:
    """Read and validate an artifact; raise :class:`ArtifactError` naming the bad field."""
    directory = Path(directory)
    json_path, npz_path = directory / "controller.json", directory / "controller.npz"
    if not json_path.is_file() or not npz_path.is_file():
        raise ArtifactError(str(directory), "not an artifact (controller.json/.npz missing)")
    try:
        doc = json.loads(json_path.read_text(), parse_constant=_reject_constant)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArtifactError("controller.json", f"not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ArtifactError("controller.json", "top level must be an object")
    if _get(doc, "schema_version", int) != SCHEMA_VERSION:
        raise ArtifactError(
            "schema_version", f"{doc['schema_version']!r}; supported: {SCHEMA_VERSION}"
        )
    kind = _get(doc, "kind", str)
    if kind not in KINDS:
        raise ArtifactError("kind", f"{kind!r} is not one of {KINDS}")
    inner = _finite_number(doc, "rates.inner_hz", lo=1.0, hi=10_000.0)
    outer = _finite_number(doc, "rates.outer_hz", lo=1.0, hi=inner)
    ratio = inner / outer
    if abs(ratio - round(ratio)) > 1e-9:
        raise ArtifactError("rates.outer_hz", f"{outer:g} Hz does not divide {inner:g} Hz")
    delay = _get(doc, "timing.compute_delay_ticks", int)
    if not 0 <= delay <= round(ratio):
        raise ArtifactError("timing.compute_delay_ticks", f"{delay} is not in [0, {round(ratio)}]")
    if set(_get(doc, "limits", dict)) != set(LIMIT_RANGES):
        raise ArtifactError("limits", f"expected exactly the keys {sorted(LIMIT_RANGES)}")
    limits = {
        k: _finite_number(doc, f"limits.{k}", lo=lo, hi=hi) for k, (lo, hi) in LIMIT_RANGES.items()
    }
    pressure = _pressure_from_json(doc)
    if abs(pressure.rate - inner) > 1e-9:
        raise ArtifactError("pressure_loop.rate", "must equal rates.inner_hz")
    arrays = _load_arrays(npz_path)
    law = LqgParams(**{f: arrays[f] for f in LQG_FIELDS}, dt=1.0 / outer)
    try:
        validate_lqg_params(law)
    except ConfigError as exc:
        raise ArtifactError(exc.key, str(exc)) from None
    radius = closed_loop_radius(law)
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
    replay = known_answer(law, known_y)
    if not np.allclose(replay, known_u, rtol=1e-9, atol=1e-12):
        raise ArtifactError(
            "controller.npz:known_u", "the law does not reproduce its known answers"
        )
    meta = doc.get("meta", {})
    if not isinstance(meta, dict):
        raise ArtifactError("meta", "must be an object")
    mpc, osqp_settings = _load_mpc(doc, npz_path, law) if kind == "mpc" else (None, None)
    return Controller(
        name=_get(doc, "name", str),
        kind=kind,
        law=law,
        pressure=pressure,
        inner_hz=inner,
        outer_hz=outer,
        compute_delay_ticks=delay,
        limits=limits,
        meta=meta,
        mpc=mpc,
        osqp=osqp_settings,
    )
