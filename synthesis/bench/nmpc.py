"""``synthesize bench nmpc``: the NMPC tick, casadi in Python vs the generated C, and the
linear MPC (DAQP) on the same states, one run.

The states come from a closed loop: the NMPC's own model (``synthesis.nmpc.step_function``:
eq. (5) with the Pade delay, eq. (6) unlinearised, the pressure lag) driven by the
generated C through ctypes (``runtime.control.nmpc.NmpcSolver``, warm-started as at run
time), with the process noise and the random pushes on the arm and the pendulum of
``synthesis.bench.mpc`` (paper Fig. 9's manual disturbances); a run whose pendulum leaves
+-90 deg or whose arm reaches its end stops restarts from rest. On every tick the casadi
Function in Python takes the same (state, previous input) from its own plan through the
same per-tick arithmetic (``runtime.control.nmpc.nmpc_step``), and the linear MPC of the
same candidate (runtime DAQP, on the LQG's model) solves it too. Each face is timed around
its call, Python included; the C face runs with its time limit lifted (a tick over the 2 ms
of issue 14 is counted as an overrun here, a fallback at run time).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from runtime.cliutil import add_json_flag, integer, print_json, seed
from runtime.control.mpc import DaqpSettings, MpcSolver
from runtime.control.nmpc import NmpcSolver, cold_plan, nmpc_step
from runtime.physics.params import reference_params
from synthesis.bench.mpc import ALPHA_RESET, BETA_RESET, NOISE_STD, PUSH_PROBABILITY, PUSH_STD

TARGETS = {"nmpc_c_p99_us": 2000.0, "max_input_error_rel": 1e-8}  # issue 14
TIME_LIMIT_S = 2e-3  # the runtime's per-tick limit (runtime.control.nmpc.NmpcParams)
UNTIMED_S = 10.0  # the C face's limit here: overruns are counted, not fallen back on


def add_arguments(parser) -> None:
    parser.add_argument(
        "--solves", type=integer(1, 10**6), default=2000, help="closed-loop ticks (2000)"
    )
    parser.add_argument(
        "--horizon", type=integer(1, 200), default=20, help="NMPC horizon N (20)"
    )  # fmt: skip
    parser.add_argument("--seed", type=seed, default=0, help="disturbance seed")
    add_json_flag(parser)


class Faces(NamedTuple):
    """Per tick (S,): u0 and wall time [s] of the C, Python and DAQP faces, ok of each."""

    u_c: np.ndarray
    u_py: np.ndarray
    u_daqp: np.ndarray
    t_c: np.ndarray
    t_py: np.ndarray
    t_daqp: np.ndarray
    ok_c: np.ndarray
    ok_py: np.ndarray
    ok_daqp: np.ndarray
    restarts: int


def casadi_tick(nmpc):
    """The casadi Function as a ``tick(x0, u_prev, X, U) -> (code, X+, U+, u0)``."""

    def tick(x0, u_prev, plan_x, plan_u):
        x_next, u_next, _, u0 = nmpc.solve(x0, u_prev, plan_x, plan_u)
        return 0, x_next, u_next, u0

    return tick


def closed_loop(nmpc, c_solver, daqp: MpcSolver, *, solves: int, seed: int) -> Faces:
    """Run the NMPC model's closed loop on the C face for ``solves`` ticks; the Python
    and DAQP faces solve every tick's state too, their inputs not applied."""
    from synthesis.nmpc import step_function

    rng = np.random.default_rng(seed)
    f, params = step_function(nmpc.plant, nmpc.config), c_solver.params
    n = params.n_states
    tick_py, plan_py = casadi_tick(nmpc), cold_plan(params)
    out = {k: np.zeros(solves) for k in ("u_c", "u_py", "u_daqp", "t_c", "t_py", "t_daqp")}
    oks = {k: np.zeros(solves, bool) for k in ("ok_c", "ok_py", "ok_daqp")}
    x, u_prev, restarts = np.zeros(n), 0.0, 0
    for i in range(solves):
        start = time.perf_counter()
        out["u_c"][i], oks["ok_c"][i], _ = c_solver.solve(x, u_prev)
        out["t_c"][i] = time.perf_counter() - start
        start = time.perf_counter()
        out["u_py"][i], oks["ok_py"][i], _, plan_py = nmpc_step(tick_py, params, x, u_prev, plan_py)
        out["t_py"][i] = time.perf_counter() - start
        start = time.perf_counter()
        out["u_daqp"][i], oks["ok_daqp"][i], _ = daqp.solve(x, u_prev)
        out["t_daqp"][i] = time.perf_counter() - start
        u = out["u_c"][i] if oks["ok_c"][i] else 0.0
        x = np.asarray(f(x, u)).ravel()
        x[:4] += rng.normal(size=4) * NOISE_STD
        if rng.random() < PUSH_PROBABILITY:
            x[:4] += rng.normal(size=4) * PUSH_STD
        u_prev = u
        if abs(x[2]) > BETA_RESET or abs(x[0]) > ALPHA_RESET:
            x, u_prev, restarts = np.zeros(n), 0.0, restarts + 1
            c_solver.reset()
            plan_py = cold_plan(params)
    return Faces(**out, **oks, restarts=restarts)


def _percentiles(prefix: str, seconds: np.ndarray) -> dict:
    micro = seconds * 1e6
    return {
        f"{prefix}_p50_us": float(np.percentile(micro, 50)),
        f"{prefix}_p99_us": float(np.percentile(micro, 99)),
        f"{prefix}_max_us": float(micro.max()),
    }


def time_faces(nmpc, code, daqp_params, *, solves: int, seed: int) -> dict:
    """The timing and agreement figures of :func:`closed_loop` (keys as ``--json``):
    ``code`` the generated library (synthesis.nmpc.generate), ``daqp_params`` the linear
    MPC (runtime.control.mpc.MpcParams) on the same 6 normalised states."""
    from synthesis.nmpc import runtime_params

    params = runtime_params(nmpc, time_limit=UNTIMED_S)
    with tempfile.TemporaryDirectory(prefix="nmpc-bench-") as tmp:
        path = Path(tmp) / "nmpc_tick.so"
        path.write_bytes(code.library)
        c_solver = NmpcSolver(path, code.sha256, code.symbol, params)  # stays loaded
    daqp = MpcSolver(daqp_params, settings=DaqpSettings())
    faces = closed_loop(nmpc, c_solver, daqp, solves=solves, seed=seed)
    both = faces.ok_c & faces.ok_py
    u_scale = max(abs(params.u_min), abs(params.u_max))
    error = np.abs(faces.u_c[both] - faces.u_py[both]) / u_scale
    return {
        "solves": solves,
        "seed": seed,
        "horizon": params.horizon,
        **_percentiles("nmpc_python", faces.t_py),
        **_percentiles("nmpc_c", faces.t_c),
        **_percentiles("mpc_daqp", faces.t_daqp),
        "nmpc_c_overruns_over_2ms": int(np.sum(faces.t_c > TIME_LIMIT_S)),
        "nmpc_c_failures": int(np.sum(~faces.ok_c)),
        "nmpc_python_failures": int(np.sum(~faces.ok_py)),
        "mpc_daqp_failures": int(np.sum(~faces.ok_daqp)),
        "max_input_error_rel": float(np.max(error)) if error.size else None,
        "compared_ticks": int(both.sum()),
        "restarts": faces.restarts,
        "python_over_c_p50": float(np.median(faces.t_py) / np.median(faces.t_c)),
        "c_over_daqp_p50": float(np.median(faces.t_c) / np.median(faces.t_daqp)),
    }


def build_parts(horizon: int, *, tau_p: float | None = None):
    """(Nmpc, GeneratedLibrary, linear MpcParams) of the default ``nmpc`` candidate on
    the reference plant (its law: the pressure-aware LQG; ``tau_p`` [s]: the candidate's,
    default eq. (9)'s), built once per process (``synthesis.nmpc.for_candidate``)."""
    from synthesis.candidates import mpc_params, outer_design
    from synthesis.nmpc import for_candidate
    from synthesis.study import Candidate

    plant = reference_params()
    extra = {} if tau_p is None else {"tau_p": tau_p}
    candidate = Candidate(name="nmpc", design="nmpc", **extra)
    law = outer_design(candidate).law
    nmpc, code = for_candidate(candidate, plant, law, horizon=horizon)
    linear = mpc_params(Candidate(name="mpc", design="mpc", **extra), plant, law)
    return nmpc, code, linear


def run_benchmark(*, solves: int, horizon: int, seed: int) -> dict:
    """The benchmark summary (module docstring) with its targets and whether each is met."""
    nmpc, code, linear = build_parts(horizon)
    summary = time_faces(nmpc, code, linear, solves=solves, seed=seed)
    error = summary["max_input_error_rel"]
    summary["targets"] = TARGETS
    summary["targets_met"] = {
        "nmpc_c_p99_us": summary["nmpc_c_p99_us"] <= TARGETS["nmpc_c_p99_us"],
        "max_input_error_rel": error is not None and error <= TARGETS["max_input_error_rel"],
    }
    return summary


def _table(summary: dict) -> str:
    met, error = summary["targets_met"], summary["max_input_error_rel"]
    rows = [
        ("NMPC C (ctypes) p50 / p99 / max", "nmpc_c", "<= 2000 us p99", met["nmpc_c_p99_us"]),
        ("NMPC casadi Python p50 / p99 / max", "nmpc_python", "", None),
        ("linear MPC DAQP p50 / p99 / max", "mpc_daqp", "", None),
    ]
    lines = [
        f"NMPC benchmark: {summary['solves']} closed-loop ticks, horizon {summary['horizon']}, "
        f"seed {summary['seed']} ({summary['restarts']} restarts)"
    ]
    for name, key, target, ok in rows:
        value = " / ".join(f"{summary[f'{key}_{q}_us']:.0f}" for q in ("p50", "p99", "max"))
        status = "" if ok is None else ("ok" if ok else "MISSED")
        lines.append(f"  {name:<36} {value + ' us':>20}  {target:>15}  {status}")
    lines.append(
        f"  {'max |u_c - u_python| / u_max':<36} {'-' if error is None else f'{error:.2e}':>20}  "
        f"{'<= 1e-8':>15}  {'ok' if met['max_input_error_rel'] else 'MISSED'}"
    )
    for key in ("nmpc_c_overruns_over_2ms", "nmpc_c_failures", "mpc_daqp_failures"):
        lines.append(f"  {key:<36} {summary[key]:>20}")
    return "\n".join(lines)


def run(args) -> int:
    summary = run_benchmark(solves=args.solves, horizon=args.horizon, seed=args.seed)
    if args.json:
        print_json(summary)
    else:
        print(_table(summary))
    return 0
