"""``synthesize bench mpc``: the runtime MPC's two solvers (DAQP, OSQP) vs cvxpy, one run.

The states come from a closed loop: the paper's LTI model (eq. (7), zero-order hold at
50 Hz) driven by the runtime MPC on OSQP, warm-started as at runtime, with process noise
and random pushes on the arm and the pendulum (as the manual disturbances of paper
Sec. V-B, Fig. 9) large enough to activate the rate and alpha constraints; a run whose
pendulum leaves +-90 deg, or whose arm reaches its end stops, restarts from rest. On
every tick the runtime MPC on DAQP solves the same (state, previous input) right after
OSQP, warm-started from its own previous tick, so both faces see the same states under
the same machine load. (OSQP drives because its fallback ticks, which apply the
rate-limited LQR input, make the state sequence harder, not easier, for DAQP.) Each solve
is timed around ``MpcSolver.solve`` (Python overhead included), with the runtime's
default settings (their 2 ms time limits included: a solve cut by one counts as a
failure, the runtime's fallback to LQG). On an evenly spaced subset of the states a
parameterised cvxpy Problem is re-solved with CLARABEL (timed, default tolerances), and a
tight CLARABEL solve gives the reference input for the errors: OSQP's over its ok solves,
DAQP's over the subset and over up to ``OSQP_FAILURES_CHECKED`` ticks where OSQP failed.
"""

from __future__ import annotations

import collections
import dataclasses
import time
from typing import Any, NamedTuple

import numpy as np

from runtime import paper
from runtime.cliutil import add_json_flag, integer, print_json, seed
from runtime.control.mpc import DaqpSettings, MpcParams, MpcSolver, OsqpSettings
from runtime.errors import ConfigError
from runtime.physics.params import reference_params
from synthesis.linearize import PAPER_A, PAPER_B
from synthesis.mpc import CvxpyMpc, design_mpc, input_bounds, mpc_model

DU_MAX = 0.5  # per 20 ms tick; a stand-in for the valve-capacity limit
ALPHA_MAX = 0.5  # rad, soft bound on the arm angle (end stops at +-0.96 rad, PLANT.md)
NOISE_STD = np.array([1e-4, 1e-3, 1e-4, 1e-3])  # process noise per tick, normalised
PUSH_PROBABILITY = 0.02  # per tick: about one push per second
PUSH_STD = np.array([0.0, 0.05, 0.0, 0.02])  # per push, normalised (alpha' 1.6, beta' 0.6 rad/s)
BETA_RESET = 0.5  # |beta| / pi beyond which the run restarts from rest (pendulum fallen)
ALPHA_RESET = 0.96 / np.pi  # |alpha| / pi beyond which the run restarts (end stops, PLANT.md)
ACTIVE_TOL = 1e-3  # a constraint within this distance of its bound counts as active
TIGHT = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}
OSQP_FAILURES_CHECKED = 200  # ticks where OSQP failed on which DAQP's input is checked
TARGETS = {
    "osqp_p99_us": 100.0,
    "speedup_vs_cvxpy": 50.0,
    "max_input_error_rel": 1e-3,
    "daqp_p99_us": 100.0,  # issue 13
    "daqp_failures": 0,
    "daqp_max_input_error_rel": 1e-6,
}


def add_arguments(parser) -> None:
    parser.add_argument(
        "--solves", type=integer(1, 10**7), default=10_000, help="closed-loop ticks"
    )
    parser.add_argument(
        "--cvxpy-solves", type=integer(0, 10**6), default=300, help="states re-solved with cvxpy"
    )
    parser.add_argument("--seed", type=seed, default=0, help="disturbance seed")
    add_json_flag(parser)


def bench_params() -> MpcParams:
    """The benchmark MPC: paper model and weights, eq. (15) input range (3 bar source)."""
    a_d, b_d = mpc_model(PAPER_A, PAPER_B)
    gas, supply = reference_params().gas, reference_params().supply
    u_min, u_max = input_bounds("eq15", p0=gas.p0, p_src=supply.p_src)
    return design_mpc(
        a_d,
        b_d,
        Q=paper.Q,
        R=float(paper.R[0, 0]),
        u_min=u_min,
        u_max=u_max,
        du_max=DU_MAX,
        alpha_max=ALPHA_MAX,
    )


class Solves(NamedTuple):
    """Per solve of one solver: u0 (S,), ok (S,), wall time [s] (S,), iterations (S,);
    the statuses of its failed solves, counted."""

    u0: np.ndarray
    ok: np.ndarray
    seconds: np.ndarray
    iterations: np.ndarray
    failures: collections.Counter


class ClosedLoop(NamedTuple):
    """Per solve: state x (S, n), u_prev (S,), u0 (S,), ok (S,), wall time [s] (S,),
    iterations (S,) of the driving solver, any constraint active in its plan (S,), the
    statuses of its failed solves (counted); the shadow solver's :class:`Solves` on the
    same states (None without one)."""

    x: np.ndarray
    u_prev: np.ndarray
    u0: np.ndarray
    ok: np.ndarray
    seconds: np.ndarray
    iterations: np.ndarray
    active: np.ndarray
    restarts: int
    failures: collections.Counter
    shadow: Solves | None


def _active(solver: MpcSolver) -> bool:
    params, plan = solver.params, solver.plan()
    u_prev = np.concatenate([[np.nan], plan.u[:-1]])
    near_limit = np.abs(plan.u - params.u_max) < ACTIVE_TOL
    near_limit |= np.abs(plan.u - params.u_min) < ACTIVE_TOL
    rate = np.abs(np.abs(plan.u - u_prev) - params.du_max) < ACTIVE_TOL
    return bool(
        near_limit.any() or rate.any() or (np.abs(plan.x1) > params.x1_max - ACTIVE_TOL).any()
    )


def closed_loop(
    solver: MpcSolver, *, solves: int, seed: int, shadow: MpcSolver | None = None
) -> ClosedLoop:
    """Run the LTI closed loop for ``solves`` ticks, timing every ``solver.solve``; with
    ``shadow``, it solves each tick's state too, timed alike, its input not applied."""
    rng = np.random.default_rng(seed)
    a, b = solver.params.A_d, solver.params.B_d[:, 0]
    n = a.shape[0]
    out = {k: np.zeros(solves) for k in ("u_prev", "u0", "seconds", "iterations")}
    xs, ok, active = np.zeros((solves, n)), np.zeros(solves, bool), np.zeros(solves, bool)
    other = Solves(
        np.zeros(solves), np.zeros(solves, bool), np.zeros(solves), np.zeros(solves),
        collections.Counter(),
    )  # fmt: skip
    failures = collections.Counter()
    x, u_prev, restarts = np.zeros(n), 0.0, 0
    for i in range(solves):
        xs[i], out["u_prev"][i] = x, u_prev
        start = time.perf_counter()
        u0, ok[i], info = solver.solve(x, u_prev)
        out["seconds"][i] = time.perf_counter() - start
        out["u0"][i], out["iterations"][i] = u0, info["iterations"]
        failures[info["status"]] += not ok[i]
        active[i] = _active(solver)
        if shadow is not None:
            start = time.perf_counter()
            other.u0[i], other.ok[i], info = shadow.solve(x, u_prev)
            other.seconds[i] = time.perf_counter() - start
            other.iterations[i] = info["iterations"]
            other.failures[info["status"]] += not other.ok[i]
        x = a @ x + b * u0 + rng.normal(size=n) * NOISE_STD[:n]
        if rng.random() < PUSH_PROBABILITY:
            x += rng.normal(size=n) * PUSH_STD[:n]
        u_prev = u0
        if abs(x[2]) > BETA_RESET or abs(x[0]) > ALPHA_RESET:
            x, u_prev, restarts = np.zeros(n), 0.0, restarts + 1
    return ClosedLoop(
        x=xs, ok=ok, active=active, restarts=restarts, failures=+failures,
        shadow=other._replace(failures=+other.failures) if shadow else None, **out,
    )  # fmt: skip


def cvxpy_compare(params: MpcParams, loop: ClosedLoop, *, count: int) -> dict[str, Any]:
    """Time cvxpy/CLARABEL re-solves on ``count`` evenly spaced states; errors of OSQP (its
    ok solves) and DAQP (all of them, ``loop.shadow``) vs tight solves, relative to u_max;
    DAQP's also on the first OSQP_FAILURES_CHECKED ticks where OSQP failed."""
    ref = CvxpyMpc(params)
    u_scale = max(abs(params.u_min), abs(params.u_max))
    daqp = loop.shadow
    index = np.linspace(0, loop.u0.size - 1, count).astype(int)
    ref.solve(loop.x[index[0]], loop.u_prev[index[0]])  # canonicalise once, untimed
    seconds, errors, daqp_errors = [], [], []
    for i in index:
        start = time.perf_counter()
        ref.solve(loop.x[i], loop.u_prev[i])
        seconds.append(time.perf_counter() - start)
        u_ref = ref.solve(loop.x[i], loop.u_prev[i], **TIGHT)[0]
        if loop.ok[i]:
            errors.append(abs(loop.u0[i] - u_ref) / u_scale)
        if daqp.ok[i]:
            daqp_errors.append(abs(daqp.u0[i] - u_ref) / u_scale)
    failed = np.flatnonzero(~loop.ok & daqp.ok)[:OSQP_FAILURES_CHECKED]
    on_failed = [
        abs(daqp.u0[i] - ref.solve(loop.x[i], loop.u_prev[i], **TIGHT)[0]) / u_scale for i in failed
    ]
    return {
        "cvxpy_p50_us": float(np.median(seconds) * 1e6),
        "cvxpy_solves": int(index.size),
        "max_input_error_rel": float(np.max(errors)) if errors else None,
        "daqp_max_input_error_rel": float(np.max(daqp_errors + on_failed)),
        "daqp_error_states": len(daqp_errors) + len(on_failed),
        "daqp_max_input_error_rel_where_osqp_failed": float(np.max(on_failed))
        if on_failed
        else None,
        "osqp_failed_states_checked": int(failed.size),
    }


def replay_alone(params: MpcParams, loop: ClosedLoop) -> np.ndarray:
    """Wall time [s] of each solve (S,) when a fresh DAQP MPC solves the loop's states in
    order with nothing in between: the runtime's situation, where no OSQP solve evicts
    DAQP's data from the caches between its ticks (the shadow solves follow one each)."""
    solver = MpcSolver(params, settings=DaqpSettings())
    seconds = np.zeros(loop.u0.size)
    for i, (x, u_prev) in enumerate(zip(loop.x, loop.u_prev, strict=True)):
        start = time.perf_counter()
        solver.solve(x, u_prev)
        seconds[i] = time.perf_counter() - start
    return seconds


def run_benchmark(*, solves: int, cvxpy_solves: int, seed: int) -> dict:
    """The benchmark summary (see the module docstring); keys as printed by ``--json``."""
    params = bench_params()
    settings, daqp_settings = OsqpSettings(), DaqpSettings()
    loop = closed_loop(
        MpcSolver(params, settings=settings),
        solves=solves,
        seed=seed,
        shadow=MpcSolver(params, settings=daqp_settings),
    )
    micro, daqp = loop.seconds * 1e6, loop.shadow
    daqp_micro = daqp.seconds * 1e6
    alone_micro = replay_alone(params, loop) * 1e6
    summary = {
        "solves": solves,
        "seed": seed,
        "osqp_p50_us": float(np.percentile(micro, 50)),
        "osqp_p99_us": float(np.percentile(micro, 99)),
        "osqp_max_us": float(micro.max()),
        "osqp_p99_quiet_us": float(np.percentile(micro[loop.ok & ~loop.active], 99)),
        "osqp_iterations_p50": float(np.percentile(loop.iterations, 50)),
        "osqp_iterations_p99": float(np.percentile(loop.iterations, 99)),
        "osqp_failures": int(np.sum(~loop.ok)),
        "osqp_failure_statuses": dict(loop.failures),
        "active_fraction": float(np.mean(loop.active)),
        "restarts": loop.restarts,
        "osqp_settings": settings.to_dict(),
        "daqp_p50_us": float(np.percentile(daqp_micro, 50)),
        "daqp_p99_us": float(np.percentile(daqp_micro, 99)),
        "daqp_max_us": float(daqp_micro.max()),
        "daqp_alone_p50_us": float(np.percentile(alone_micro, 50)),
        "daqp_alone_p99_us": float(np.percentile(alone_micro, 99)),
        "daqp_iterations_p50": float(np.percentile(daqp.iterations, 50)),
        "daqp_iterations_p99": float(np.percentile(daqp.iterations, 99)),
        "daqp_iterations_max": float(daqp.iterations.max()),
        "daqp_failures": int(np.sum(~daqp.ok)),
        "daqp_failure_statuses": dict(daqp.failures),
        "daqp_settings": dataclasses.asdict(daqp_settings),
        "osqp_over_daqp_p50": float(np.median(micro) / np.median(daqp_micro)),
        "osqp_over_daqp_p99": float(np.percentile(micro, 99) / np.percentile(daqp_micro, 99)),
    }
    summary.update(cvxpy_compare(params, loop, count=cvxpy_solves))
    summary["speedup_vs_cvxpy"] = summary["cvxpy_p50_us"] / summary["osqp_p50_us"]
    summary["daqp_speedup_vs_cvxpy"] = summary["cvxpy_p50_us"] / summary["daqp_p50_us"]
    error = summary["max_input_error_rel"]
    summary["targets"] = TARGETS
    summary["targets_met"] = {
        "osqp_p99_us": summary["osqp_p99_us"] <= TARGETS["osqp_p99_us"],
        "speedup_vs_cvxpy": summary["speedup_vs_cvxpy"] >= TARGETS["speedup_vs_cvxpy"],
        "max_input_error_rel": error is not None and error <= TARGETS["max_input_error_rel"],
        "daqp_p99_us": summary["daqp_p99_us"] <= TARGETS["daqp_p99_us"],
        "daqp_failures": summary["daqp_failures"] <= TARGETS["daqp_failures"],
        "daqp_max_input_error_rel": summary["daqp_max_input_error_rel"]
        <= TARGETS["daqp_max_input_error_rel"],
    }
    return summary


def _table(summary: dict) -> str:
    met = summary["targets_met"]
    error = summary["max_input_error_rel"]
    where_failed = summary["daqp_max_input_error_rel_where_osqp_failed"]
    rows = [
        ("DAQP p50 per solve", f"{summary['daqp_p50_us']:.1f} us", ""),
        ("DAQP p99 per solve", f"{summary['daqp_p99_us']:.1f} us", "<= 100 us", met["daqp_p99_us"]),
        ("DAQP max per solve", f"{summary['daqp_max_us']:.1f} us", ""),
        (
            "DAQP alone p50 / p99 (same states)",
            f"{summary['daqp_alone_p50_us']:.1f} / {summary['daqp_alone_p99_us']:.1f} us",
            "",
        ),
        (
            "DAQP iterations p50 / p99 / max",
            f"{summary['daqp_iterations_p50']:.0f} / {summary['daqp_iterations_p99']:.0f} / "
            f"{summary['daqp_iterations_max']:.0f}",
            "",
        ),
        (
            "DAQP failures (fallback)",
            f"{summary['daqp_failures']} of {summary['solves']}",
            "0",
            met["daqp_failures"],
        ),
        (
            "max |u_daqp - u_ref| / u_max",
            f"{summary['daqp_max_input_error_rel']:.2e}",
            "<= 1e-6",
            met["daqp_max_input_error_rel"],
        ),
        (
            f"  of which where OSQP failed ({summary['osqp_failed_states_checked']})",
            "-" if where_failed is None else f"{where_failed:.2e}",
            "",
        ),
        ("OSQP p50 per solve", f"{summary['osqp_p50_us']:.1f} us", ""),
        ("OSQP p99 per solve", f"{summary['osqp_p99_us']:.1f} us", "<= 100 us", met["osqp_p99_us"]),
        ("OSQP max per solve", f"{summary['osqp_max_us']:.1f} us", ""),
        ("OSQP p99, no active constraint", f"{summary['osqp_p99_quiet_us']:.1f} us", ""),
        (
            "OSQP iterations p50 / p99",
            f"{summary['osqp_iterations_p50']:.0f} / {summary['osqp_iterations_p99']:.0f}",
            "",
        ),
        ("OSQP failures (fallback)", f"{summary['osqp_failures']} of {summary['solves']}", ""),
        ("solves with an active constraint", f"{100 * summary['active_fraction']:.1f} %", ""),
        ("cvxpy/CLARABEL p50 per re-solve", f"{summary['cvxpy_p50_us']:.0f} us", ""),
        (
            "OSQP / DAQP time, p50 and p99",
            f"{summary['osqp_over_daqp_p50']:.2f} / {summary['osqp_over_daqp_p99']:.1f}",
            "",
        ),
        (
            "speedup vs cvxpy (p50)",
            f"{summary['speedup_vs_cvxpy']:.0f}x",
            ">= 50x",
            met["speedup_vs_cvxpy"],
        ),
        (
            "max |u_osqp - u_ref| / u_max",
            "-" if error is None else f"{error:.2e}",
            "<= 1e-3",
            met["max_input_error_rel"],
        ),
    ]
    lines = [
        f"MPC benchmark: {summary['solves']} closed-loop solves, seed {summary['seed']}, "
        f"{summary['cvxpy_solves']} cvxpy re-solves"
    ]
    for name, value, target, *flag in rows:
        status = ("ok" if flag[0] else "MISSED") if flag else ""
        lines.append(f"  {name:<34} {value:>14}  {target:>10}  {status}")
    return "\n".join(lines)


def run(args) -> int:
    if args.solves < 1:
        raise ConfigError("solves", f"must be >= 1, got {args.solves}")
    if not 1 <= args.cvxpy_solves <= args.solves:
        raise ConfigError(
            "cvxpy-solves", f"must lie in [1, --solves = {args.solves}], got {args.cvxpy_solves}"
        )
    summary = run_benchmark(solves=args.solves, cvxpy_solves=args.cvxpy_solves, seed=args.seed)
    if args.json:
        print_json(summary)
    else:
        print(_table(summary))
    return 0
