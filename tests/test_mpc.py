"""Pressure-limited MPC: runtime OSQP problem, cvxpy/CLARABEL reference, jax QP, benchmark.

The runtime's default solver, DAQP, has its own tests in tests/test_daqp.py; here the
runtime problem is OSQP's unless a test says otherwise.

Paper anchors: the model is eq. (7) (normalisation Sec. III-C), the weights
Q = diag(20, 0.5, 100, 0.5), R = 10 are from Sec. V-B, the 3 bar source from Sec. V, the
set-point mapping from eq. (15), the pressure-loop time constant tau_p = 1/50 s from
Sec. V (eq. (9)).
"""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
from dataclasses import replace

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from runtime.control.mpc import MpcParams, MpcSolver, OsqpSettings
from runtime.errors import ConfigError
from runtime.physics.params import reference_params
from runtime.units import BAR, P_ATM
from synthesis import cli
from synthesis import mpc as M
from synthesis.linearize import PAPER_A, PAPER_B

PAPER_Q = np.diag([20.0, 0.5, 100.0, 0.5])  # Sec. V-B
PAPER_R = 10.0  # Sec. V-B
P_SRC = P_ATM + 3 * BAR  # 3 bar source, read as gauge (Sec. V)
TIGHT_OSQP = OsqpSettings(
    eps_abs=1e-7, eps_rel=1e-7, polishing=True, max_iter=50_000, time_limit=10.0
)
TIGHT_CLARABEL = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}
STATE_STD = np.array([0.04, 0.05, 0.015, 0.03])  # random states: alpha ~ 7 deg, beta ~ 2.7 deg
ACTIVE_TOL = 1e-6
N_CASES = 1000  # random states of the solver comparisons (about 10 s on 2 loaded cores)
# Required accuracy of the jax input against an independent solve (issue 13: jax QP vs DAQP
# within 1e-6), normalised u = Delta p / p_bar, i.e. 0.1 Pa.
JAX_INPUT_TOL = 1e-6


def _design(a_d, b_d, **overrides) -> MpcParams:
    u_min, u_max = M.input_bounds("eq15", p0=P_ATM, p_src=P_SRC)
    options = {
        "Q": PAPER_Q,
        "R": PAPER_R,
        "u_min": u_min,
        "u_max": u_max,
        "du_max": 0.5,
        "alpha_max": 0.5,
    }
    return M.design_mpc(a_d, b_d, **{**options, **overrides})


@pytest.fixture(scope="module")
def params() -> MpcParams:
    return _design(*M.mpc_model(PAPER_A, PAPER_B))


def _random_cases(params: MpcParams, count: int, seed: int = 1):
    """States around the LQR's operating range, u_prev off the LQR input: many active sets."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(count, 4)) * STATE_STD
    u_prev = np.clip(-x @ params.K[0] + 0.5 * rng.normal(size=count), params.u_min, params.u_max)
    return x, u_prev


def _active(params: MpcParams, ref: M.CvxpyMpc, u_prev: float) -> bool:
    """Any input, rate or alpha bound active in the reference plan."""
    u = ref.u.value
    du = np.diff(np.concatenate([[u_prev], u]))
    at_input = np.abs(np.abs(u) - params.u_max) < ACTIVE_TOL
    at_rate = np.abs(np.abs(du) - params.du_max) < ACTIVE_TOL
    at_alpha = np.abs(ref.x.value[0, 1:]) > params.x1_max - ACTIVE_TOL
    return bool(at_input.any() or at_rate.any() or at_alpha.any())


@pytest.fixture(scope="module")
def cases(params):
    """Random cases solved by CLARABEL (tight) and by the runtime OSQP problem (tight, cold)."""
    x, u_prev = _random_cases(params, N_CASES)
    ref = M.CvxpyMpc(params)
    u_ref, active = [], []
    for xi, ui in zip(x, u_prev, strict=True):
        u_ref.append(ref.solve(xi, ui, **TIGHT_CLARABEL)[0])
        active.append(_active(params, ref, ui))
    solver = MpcSolver(params, settings=TIGHT_OSQP)
    osqp = []
    for xi, ui in zip(x, u_prev, strict=True):
        solver.reset()
        osqp.append(solver.solve(xi, ui))
    return {
        "x": x,
        "u_prev": u_prev,
        "u_ref": np.array(u_ref),
        "active": np.array(active),
        "u_osqp": np.array([o[0] for o in osqp]),
        "ok": np.array([o[1] for o in osqp]),
    }


# ------------------------------------------------------------------ pressure range


def test_eq15_input_range_is_the_source_gauge_pressure():
    """Paper eq. (15) with a 3 bar source (Sec. V): |u| <= (p_src - p0) / p_bar = 3."""
    assert M.input_bounds("eq15", p0=P_ATM, p_src=P_SRC) == pytest.approx((-3.0, 3.0))
    params = reference_params()
    u_min, u_max = M.input_bounds("eq15", p0=params.gas.p0, p_src=params.supply.p_src)
    assert u_max == pytest.approx((params.supply.p_src - params.gas.p0) / 1e5)
    assert u_min == -u_max


@pytest.mark.parametrize(("bias_bar", "bound"), [(1.0, 2.0), (1.5, 3.0), (2.5, 1.0)])
def test_bias_input_range(bias_bar, bound):
    """p_A,B = p_m +- p_bar u / 2 stays in [p0, p_src]: |u| <= 2 min(p_m - p0, p_src - p_m)."""
    u_min, u_max = M.input_bounds("bias", p0=P_ATM, p_src=P_SRC, p_m=P_ATM + bias_bar * BAR)
    assert (u_min, u_max) == pytest.approx((-bound, bound))


@pytest.mark.parametrize(
    ("options", "key"),
    [
        ({"mapping": "vacuum"}, "mapping"),
        ({"p_src": P_ATM}, "p_src"),
        ({"p_m": P_ATM}, "p_m"),
        ({"p_m": P_SRC + 1.0}, "p_m"),
        ({"mapping": "eq15", "p_m": P_ATM + BAR}, "p_m"),
        ({"p0": float("nan")}, "p0"),
    ],
)
def test_input_range_rejects(options, key):
    call = {"mapping": "bias", "p0": P_ATM, "p_src": P_SRC, "p_m": P_ATM + BAR, **options}
    with pytest.raises(ConfigError) as err:
        M.input_bounds(call.pop("mapping"), **call)
    assert err.value.key == key


# --------------------------------------------------------------------------- models


def test_discretize_matches_python_control():
    a_d, b_d = M.discretize(PAPER_A, PAPER_B, dt=0.02)
    ref = control.c2d(control.ss(PAPER_A, PAPER_B, np.eye(4), 0), 0.02, method="zoh")
    np.testing.assert_allclose(a_d, ref.A, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b_d, ref.B, rtol=0, atol=1e-12)


def test_pressure_loop_augmentation():
    """Last state is Delta p / p_bar with d/dt = (u - x5) / tau_p, tau_p = 1/50 s (Sec. V)."""
    a, b = M.augment_pressure_loop(PAPER_A, PAPER_B, tau_p=0.02)
    assert a.shape == (5, 5) and b.shape == (5, 1)
    np.testing.assert_array_equal(a[:4, :4], PAPER_A)
    np.testing.assert_array_equal(a[:4, 4:], PAPER_B)
    assert a[4, 4] == -50.0 and b[4, 0] == 50.0 and not b[:4].any()
    a_d, b_d = M.mpc_model(PAPER_A, PAPER_B, pressure_loop=True)
    # one outer tick of a constant set point: the lag reaches 1 - exp(-dt / tau_p)
    assert b_d[4, 0] == pytest.approx(1 - np.exp(-1.0))


# ------------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    ("overrides", "key", "shown"),
    [
        ({"Q": np.diag([20.0, -0.5, 100.0, 0.5])}, "Q", "smallest eigenvalue"),
        ({"Q": np.diag([20.0, np.inf, 100.0, 0.5])}, "Q", "non-finite"),
        ({"Q": np.eye(3)}, "Q", "(4, 4)"),
        ({"R": 0.0}, "R", "positive definite"),
        ({"R": -1.0}, "R", "-1.0"),
        ({"horizon": 0}, "mpc.horizon", "0"),
        ({"horizon": 2.5}, "mpc.horizon", "2.5"),
        ({"u_min": 3.0, "u_max": -3.0}, "mpc.u_min", "3.0"),
        ({"u_min": 2.0, "u_max": 2.0}, "mpc.u_min", "empty input range"),
        ({"du_max": 0.0}, "mpc.du_max", "0.0"),
        ({"du_max": float("nan")}, "mpc.du_max", "nan"),
        ({"alpha_max": 0.0}, "alpha_max", "0.0"),
        ({"alpha_max": -0.1}, "alpha_max", "-0.1"),
        ({"slack_linear": 0.0}, "mpc.slack_linear", "0.0"),
        ({"slack_quadratic": -1.0}, "mpc.slack_quadratic", "-1.0"),
    ],
)
def test_design_rejects_bad_input(params, overrides, key, shown):
    with pytest.raises(ConfigError) as err:
        _design(params.A_d, params.B_d, **overrides)
    assert err.value.key == key
    assert shown in str(err.value)


def test_design_rejects_non_finite_model(params):
    a_d = params.A_d.copy()
    a_d[1, 1] = np.nan
    with pytest.raises(ConfigError) as err:
        _design(a_d, params.B_d)
    assert err.value.key == "A"


def test_design_rejects_unstabilisable_model(params):
    """An input that moves nothing cannot stabilise the unstable pendulum."""
    with pytest.raises(ConfigError) as err:
        _design(params.A_d, np.zeros((4, 1)))
    assert err.value.key == "Q"


def test_params_round_trip_through_npz(params):
    """The runtime problem loads from plain arrays (as stored in a controller artifact)."""
    buffer = io.BytesIO()
    np.savez(buffer, **params.to_arrays())
    buffer.seek(0)
    with np.load(buffer) as stored:
        loaded = MpcParams.from_arrays(dict(stored))
    for name, value in params.to_arrays().items():
        assert np.array_equal(loaded.to_arrays()[name], value), name
    x, u_prev = _random_cases(params, 5)
    a, b = MpcSolver(params, settings=TIGHT_OSQP), MpcSolver(loaded, settings=TIGHT_OSQP)
    for xi, ui in zip(x, u_prev, strict=True):
        assert a.solve(xi, ui)[0] == pytest.approx(b.solve(xi, ui)[0], abs=1e-8)


@pytest.mark.parametrize(
    ("change", "key"),
    [
        (lambda a: {**a, "P": a["P"] * 1.01}, "mpc.P"),
        (lambda a: {**a, "K": a["K"] * 1.01}, "mpc.P"),
        (lambda a: {**a, "Q": a["Q"] * 2.0}, "mpc.P"),
        (lambda a: {**a, "R": np.array([["ten"]])}, "mpc.R"),
        (lambda a: {**a, "B_d": a["B_d"][:3]}, "mpc.B_d"),
        (lambda a: {**a, "horizon": np.array(25.0)}, "mpc.horizon"),
        (lambda a: {**a, "x1_max": np.array(-1.0)}, "mpc.x1_max"),
        (lambda a: {k: v for k, v in a.items() if k != "R"}, "mpc"),
        (lambda a: {**a, "extra": np.zeros(1)}, "mpc"),
    ],
)
def test_from_arrays_rejects(params, change, key):
    with pytest.raises(ConfigError) as err:
        MpcParams.from_arrays(change(params.to_arrays()))
    assert err.value.key == key


def test_settings_reject_unknown_and_bad_values():
    with pytest.raises(ConfigError) as err:
        OsqpSettings.from_dict({"eps_abs": 1e-5, "warm": True})
    assert err.value.key == "mpc.osqp"
    with pytest.raises(ConfigError) as err:
        OsqpSettings.from_dict({"check_termination": 0})
    assert err.value.key == "mpc.osqp.check_termination"
    assert OsqpSettings.from_dict(OsqpSettings().to_dict()) == OsqpSettings()


# ------------------------------------------------------------------- three faces


@pytest.mark.slow
@pytest.mark.parametrize("pressure_loop", [False, True], ids=["eq7", "eq7+pressure-loop"])
def test_unconstrained_mpc_is_the_lqr(pressure_loop):
    """No active constraint: the runtime on DAQP (its default) and on OSQP, cvxpy and jax
    all give u = -K x with K = control.dlqr (1e-6)."""
    a_d, b_d = M.mpc_model(PAPER_A, PAPER_B, pressure_loop=pressure_loop)
    n = a_d.shape[0]
    q = np.zeros((n, n))
    q[:4, :4] = PAPER_Q
    params = _design(a_d, b_d, Q=q)
    k, _, _ = control.dlqr(a_d, b_d, q, np.array([[PAPER_R]]))
    rng = np.random.default_rng(3)
    x = rng.normal(size=(20, n)) * 1e-3
    u_lqr = -x @ k[0]
    ref, qp = M.CvxpyMpc(params), M.jax_qp(params)
    for solver in (MpcSolver(params), MpcSolver(params, settings=OsqpSettings())):
        u_runtime = [solver.solve(xi, ui) for xi, ui in zip(x, u_lqr, strict=True)]
        assert all(ok for _, ok, _ in u_runtime)
        np.testing.assert_allclose([u for u, _, _ in u_runtime], u_lqr, rtol=0, atol=1e-6)
    u_cvxpy = [ref.solve(xi, ui)[0] for xi, ui in zip(x, u_lqr, strict=True)]
    u_jax = jax.vmap(lambda xi, ui: M.jax_solve(qp, xi, ui).u0)(x, u_lqr)
    np.testing.assert_allclose(u_cvxpy, u_lqr, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(u_jax), u_lqr, rtol=0, atol=1e-6)


@pytest.mark.slow
def test_osqp_matches_clarabel(cases):
    """Runtime OSQP problem (condensed, tight settings) vs cvxpy/CLARABEL: |du0| <= 1e-5.

    OSQP may instead report failure (not ok) on a rare state: measured 1 of 1000 (maximum
    iterations, 50 000, with a residual stalled near 1e-4).
    """
    ok = cases["ok"]
    assert ok.mean() >= 0.995
    assert cases["active"].mean() >= 0.4  # measured 0.57: constraints matter in most cases
    np.testing.assert_allclose(cases["u_osqp"][ok], cases["u_ref"][ok], rtol=0, atol=1e-5)


@pytest.fixture(scope="module")
def jax_cases(params, cases):
    """The jax QP, jitted and vmapped over the states of ``cases``: default tolerances, and
    tolerance 0 (every state runs to the cap: its smallest error is the residual floor)."""
    qp = M.jax_qp(params)
    x, u_prev = cases["x"], cases["u_prev"]
    solve = jax.jit(jax.vmap(lambda xi, ui: M.jax_solve(qp, xi, ui)))
    floor = jax.jit(jax.vmap(lambda xi, ui: M.jax_solve(qp, xi, ui, tolerance=0.0)))
    return solve(x, u_prev), floor(x, u_prev)


def test_jax_converges_on_every_state_with_margin(cases, jax_cases):
    """Every one of the 1000 random states converges (57 % with an active constraint), with
    margins that another CPU's rounding cannot use up.

    Iterations: measured median 11, worst 16, against the cap of 50; the check asks for
    half the cap. Residual floor (the smallest scaled KKT error reached within the cap):
    measured worst 2e-10, 50 times below the tolerance; the check asks for 10 times.
    Before the iterative refinement of the Newton systems the floor was 2e-9 to 9e-8 and
    2 to 5 of 250 states missed the tolerance, depending on the CPU.
    """
    result, floor = jax_cases
    assert cases["active"].sum() >= 400  # measured 573 of 1000
    assert np.all(np.asarray(result.converged))
    assert np.all(np.asarray(result.kkt_error) <= M.JAX_TOLERANCE)
    assert int(np.max(np.asarray(result.iterations))) <= M.JAX_ITERATIONS // 2
    assert float(np.max(np.asarray(floor.kkt_error))) <= M.JAX_TOLERANCE / 10


def test_jax_matches_osqp_and_clarabel(cases, jax_cases):
    """The converged jax inputs match the runtime OSQP problem (tight, polished) and
    cvxpy/CLARABEL (tight) to JAX_INPUT_TOL = 1e-6 on all 1000 states.

    Where the tolerance comes from: each solver's stated tolerances bound its scaled
    residuals and duality gap; a rigorous bound on the input error from them (strong
    convexity in v, curvature 2 h, with weak duality: |du0| <= sqrt(gap / h)) holds but is
    about 1e-4, because complementarity enters under a square root. The comparison uses
    the project's requirement instead, which must hold for the three solvers pairwise:
    measured worst jax-OSQP 2e-8, OSQP-CLARABEL 1.4e-7 and jax-CLARABEL 1.3e-7 (CLARABEL's
    own deviation), 7 times below it. States where OSQP reported failure are compared with
    CLARABEL only.
    """
    result, _ = jax_cases
    u_jax, ok = np.asarray(result.u0), cases["ok"]
    np.testing.assert_allclose(u_jax[ok], cases["u_osqp"][ok], rtol=0, atol=JAX_INPUT_TOL)
    np.testing.assert_allclose(u_jax, cases["u_ref"], rtol=0, atol=JAX_INPUT_TOL)
    np.testing.assert_allclose(cases["u_osqp"][ok], cases["u_ref"][ok], rtol=0, atol=JAX_INPUT_TOL)


@pytest.mark.slow
def test_jax_vmaps_over_problem_data(params):
    """A stacked JaxQp of two designs (R = 10 and 40) vmaps like two separate solves.

    Batched and single solves may round differently (batched kernels), and the interior
    point turns rounding into differences up to its accuracy, not the ulp: measured 0.0
    here, required JAX_INPUT_TOL; the designs differ by more than 1e-3.
    """
    other = _design(params.A_d, params.B_d, R=4 * PAPER_R)
    qps = [M.jax_qp(params), M.jax_qp(other)]
    stacked = jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *qps)
    x, u_prev = _random_cases(params, 2, seed=5)
    u0 = jax.jit(lambda qp, xi, ui: M.jax_solve(qp, xi, ui).u0)
    batch = jax.vmap(u0)(stacked, x, u_prev)
    single = [float(u0(qp, xi, ui)) for qp, xi, ui in zip(qps, x, u_prev, strict=True)]
    np.testing.assert_allclose(np.asarray(batch), single, rtol=0, atol=JAX_INPUT_TOL)
    assert abs(float(u0(qps[1], x[0], u_prev[0])) - single[0]) > 1e-3


def _closed_loop_states(params: MpcParams, ticks: int, seed: int = 2):
    """LTI closed loop under the MPC with pushes on the arm and pendulum every 0.4 s."""
    rng = np.random.default_rng(seed)
    solver = MpcSolver(params, settings=TIGHT_OSQP)
    x, u_prev, states = np.zeros(4), 0.0, []
    for tick in range(ticks):
        states.append((x.copy(), u_prev))
        u0, ok, _ = solver.solve(x, u_prev)
        assert ok
        x = params.A_d @ x + params.B_d[:, 0] * u0
        if tick % 20 == 5:
            x[1] += 0.05 * rng.normal()
            x[3] += 0.02 * rng.normal()
        u_prev = u0
    return states


def test_warm_start_reproduces_cold(params):
    """Warm-started ticks along a closed loop equal fresh (cold) solvers, state by state."""
    states = _closed_loop_states(params, 60)
    warm = MpcSolver(params, settings=TIGHT_OSQP)
    ref = M.CvxpyMpc(params)
    active = 0
    for x, u_prev in states:
        u_warm, ok_warm, _ = warm.solve(x, u_prev)
        u_cold, ok_cold, _ = MpcSolver(params, settings=TIGHT_OSQP).solve(x, u_prev)
        assert ok_warm and ok_cold
        assert u_warm == pytest.approx(u_cold, abs=1e-6)
        ref.solve(x, u_prev, **TIGHT_CLARABEL)
        active += _active(params, ref, u_prev)
    assert active >= 5  # the pushes make the rate and alpha bounds active on some ticks


def test_runtime_tolerances_are_accurate_on_a_closed_loop(params):
    """Default tolerances, warm-started: |u0 - u_exact| <= 1e-3 u_max on every tick.

    The time limit is lifted so that the speed of the test machine cannot decide the test.
    """
    states = _closed_loop_states(params, 60)
    solver = MpcSolver(params, settings=replace(OsqpSettings(), time_limit=10.0))
    ref = M.CvxpyMpc(params)
    for x, u_prev in states:
        u0, ok, _ = solver.solve(x, u_prev)
        assert ok
        assert abs(u0 - ref.solve(x, u_prev, **TIGHT_CLARABEL)[0]) <= 1e-3 * params.u_max


# --------------------------------------------------------------------- tick safety


def test_tick_never_raises(params):
    solver = MpcSolver(params, settings=OsqpSettings())
    x = np.array([0.01, 0.0, 0.005, 0.0])
    u0, ok, info = solver.solve(np.array([np.nan, 0.0, 0.0, 0.0]), 0.7)
    assert (u0, ok, info["status"]) == (0.7, False, "non-finite input")
    u0, ok, info = solver.solve(np.zeros(3), 0.0)
    assert not ok and np.isnan(u0) and info["status"] == "malformed input"
    u0, ok, _ = solver.solve(x, 0.0)
    assert ok and u0 == pytest.approx(float(-params.K[0] @ x), abs=1e-6)


def test_overrun_falls_back_to_rate_limited_lqr(params):
    """A solve cut by the time limit is not ok and returns sat(-K x), rate limited."""
    solver = MpcSolver(params, settings=OsqpSettings(time_limit=1e-9))
    x, u_prev = np.array([0.1, 0.2, -0.05, 0.1]), 0.0
    u0, ok, info = solver.solve(x, u_prev)
    lqr = float(-params.K[0] @ x)
    assert not ok and info["status"] == "run time limit reached"
    assert abs(lqr - u_prev) > params.du_max
    assert u0 == pytest.approx(u_prev + np.sign(lqr - u_prev) * params.du_max)


def test_runtime_mpc_imports_no_synthesis_dependencies():
    code = (
        "import sys, runtime.control.mpc; "
        "print(sorted(m for m in ('jax', 'cvxpy', 'control', 'casadi') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# ------------------------------------------------------------------------ benchmark


def test_bench_json(capsys):
    """`synthesize bench mpc --json` on a short run prints the documented keys, DAQP's
    beside OSQP's and cvxpy's; DAQP's error covers the 5 re-solved states and the ticks
    where OSQP failed (time limit: their number depends on the machine's load)."""
    code = cli.main(["bench", "mpc", "--json", "--solves", "200", "--cvxpy-solves", "5"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    for key in ("osqp_p50_us", "osqp_p99_us", "cvxpy_p50_us", "speedup_vs_cvxpy"):
        assert summary[key] > 0
    for key in ("daqp_p50_us", "daqp_p99_us", "daqp_alone_p99_us", "daqp_speedup_vs_cvxpy"):
        assert summary[key] > 0
    assert 0 <= summary["max_input_error_rel"] <= 1e-3
    assert 0 <= summary["daqp_max_input_error_rel"] <= 1e-6
    assert summary["daqp_error_states"] == 5 + summary["osqp_failed_states_checked"]
    for solver in ("osqp", "daqp"):  # the failures by status
        assert sum(summary[f"{solver}_failure_statuses"].values()) == summary[f"{solver}_failures"]
    assert summary["daqp_settings"] == {"iter_limit": 1000, "time_limit": 2e-3}
    assert summary["solves"] == 200


def test_bench_scenario_uses_the_eq15_range():
    from synthesis.bench import mpc as bench

    params = bench.bench_params()
    assert (params.u_min, params.u_max) == pytest.approx((-3.0, 3.0))  # eq. (15), Sec. V
    assert params.horizon == 25  # 0.5 s at 50 Hz


def test_the_slack_unit_of_a_linear_only_slack_matches_its_slope(params):
    """With no quadratic slack weight (w2 = 0) the slack's unit makes its cost slope, 2 h
    over w1, match the input's curvature h (runtime.control.mpc.osqp_data); with w2 > 0
    its curvature: sqrt(h / w2)."""
    from runtime.control.mpc import hessian_scale, osqp_data

    for w2 in (0.0, 40.0):
        design = _design(params.A_d, params.B_d, slack_quadratic=w2)
        h = hessian_scale(design)
        expect = math.sqrt(h / w2) if w2 > 0 else 2 * h / design.slack_linear
        assert osqp_data(design).slack_unit == pytest.approx(expect, rel=1e-15)
