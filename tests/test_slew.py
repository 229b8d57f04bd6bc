"""The MPC's flow slew (issue 13: "the valve slew limit from the flow capacity at the
current bladder pressures"): the slew model against the numpy plant's pneumatics, numpy /
floats / jax parity, per-tick asymmetric rate bounds in every QP face (DAQP and OSQP vs
CLARABEL, jax vs DAQP), the constant slew unchanged, the MpcParams fields. The artifact
field is tested in tests/test_daqp.py, the study key and the runtime-vs-jax lockstep
replay of a flow-slew MPC in tests/test_envelope.py.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from runtime import scalarxp
from runtime.control import slew as S
from runtime.control.mpc import DaqpSettings, MpcParams, MpcSolver, OsqpSettings
from runtime.errors import ConfigError
from runtime.paper import U_SCALE_PA
from runtime.physics.params import load_params
from runtime.physics.plant import ALPHA, NX, P_A, P_B, plant_rhs
from synthesis import mpc as M
from synthesis.bench.mpc import bench_params
from synthesis.candidates import mpc_params, outer_design, pressure_loop
from synthesis.study import Candidate

PLANT = load_params(Path(__file__).resolve().parents[1] / "studies" / "calibrated_plant.toml")
DT = 0.02  # s, the outer tick
MODEL = S.FlowSlew(DT, PLANT.supply.p_src, PLANT.gas, PLANT.valve, PLANT.bladder)
# (p_A, p_B) [bar_g] and alpha [rad]: eq. (15) states (one bladder at ambient), a bias
# state, both near the supply, a bladder a little below ambient (sensor noise), the arm
# swung towards either end stop
STATES = [
    (0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (0.0, 0.43, 0.7), (0.43, 0.0, -0.7), (1.0, 1.0, 0.0),
    (2.5, 0.2, 0.5), (3.0, 0.0, 0.0), (-0.002, 0.0, 0.3), (0.2, 2.9, -0.9),
]  # fmt: skip
# error of SLEW_STEPS = 4 RK4 steps on STATES against the tight integration: measured
# 5.5e-5 (normalised u; at B filling from 2.9 bar_g, near the supply); the module's grid,
# down to 0.05 l, gave 8e-3 at worst (a small volume filling close to the supply)
MODEL_TOL = 1e-4
ACTIVE_TOL = 1e-6
TIGHT_CLARABEL = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12}
TIGHT_OSQP = OsqpSettings(
    eps_abs=1e-8, eps_rel=1e-8, polishing=True, max_iter=50_000, time_limit=10.0
)
UNTIMED = DaqpSettings(time_limit=10.0)


def _plant_change(p_a, p_b, alpha, open_fraction):
    """Delta p change [normalised] over one tick of the numpy plant's pneumatics (plant_rhs)
    with the valves held at ``open_fraction`` and the arm at rest at ``alpha``, by solve_ivp
    (DOP853, rtol 1e-12)."""
    x = np.zeros(NX)
    x[ALPHA] = alpha

    def rhs(_t, p):
        x[P_A], x[P_B] = p
        dx = plant_rhs(PLANT, x, np.asarray(open_fraction), 0.0, xp=np, dt=0.0)
        return [dx[P_A], dx[P_B]]

    end = solve_ivp(rhs, (0.0, DT), [p_a, p_b], method="DOP853", rtol=1e-12, atol=1e-6).y[:, -1]
    return ((end[0] - end[1]) - (p_a - p_b)) / U_SCALE_PA


def _plant_bounds(p_a, p_b, alpha):
    """(rise, fall) of the plant: inlet A + exhaust B open, then exhaust A + inlet B."""
    rise = _plant_change(p_a, p_b, alpha, [1.0, 0.0, 0.0, 1.0])
    fall = -_plant_change(p_a, p_b, alpha, [0.0, 1.0, 1.0, 0.0])
    return max(rise, 0.0), max(fall, 0.0)


def _pascal(state):
    p_a, p_b, alpha = state
    return PLANT.gas.p0 + p_a * 1e5, PLANT.gas.p0 + p_b * 1e5, alpha


@pytest.mark.parametrize(("steps", "tol"), [(S.SLEW_STEPS, MODEL_TOL), (200, 1e-8)])
def test_flow_slew_is_the_plants_pneumatics_over_one_tick(monkeypatch, steps, tol):
    """The bounds are the numpy plant's own pneumatics (its right-hand side, valves fully
    open, arm held) integrated over one tick: within the documented error of the 4 RK4
    steps, and to 1e-8 with 200 (the model is the plant, not an approximation of it). The
    fill of a bladder at the supply is 0, so its rise is floored at 0."""
    monkeypatch.setattr(S, "SLEW_STEPS", steps)
    for state in STATES:
        p_a, p_b, alpha = _pascal(state)
        got = S.flow_slew(MODEL, p_a, p_b, alpha, xp=scalarxp)
        np.testing.assert_allclose(got, _plant_bounds(p_a, p_b, alpha), rtol=0, atol=tol)
    assert S.flow_slew(MODEL, *_pascal((3.0, 0.0, 0.0)), xp=scalarxp)[0] == 0.0


def test_flow_slew_shape_of_the_bounds():
    """Both bladders at ambient: rise = fall = one inlet filling V0 (0.796, the constant
    du_max's choked estimate is 0.800); from 0.5 bar_g in A the fall (A vents while B
    fills) exceeds the rise; swinging the arm grows V_A and slows A's fill."""
    up0, down0 = S.flow_slew(MODEL, *_pascal((0.0, 0.0, 0.0)), xp=scalarxp)
    assert up0 == pytest.approx(down0, rel=1e-12) and 0.75 < up0 < 0.8
    up, down = S.flow_slew(MODEL, *_pascal((0.5, 0.0, 0.0)), xp=scalarxp)
    assert down > up0 > up
    swung, _ = S.flow_slew(MODEL, *_pascal((0.5, 0.0, 0.5)), xp=scalarxp)
    assert swung < up


def test_flow_slew_floats_numpy_and_jax_agree():
    """One model, three namespaces: runtime floats (scalarxp), numpy and jitted, vmapped
    jax agree to 1e-14 (normalised)."""
    states = np.array([_pascal(s) for s in STATES])
    floats = np.array([S.flow_slew(MODEL, *s, xp=scalarxp) for s in states])
    numpy = np.array(S.flow_slew(MODEL, *states.T, xp=np)).T
    run = jax.jit(jax.vmap(lambda p_a, p_b, a: jnp.stack(S.flow_slew(MODEL, p_a, p_b, a, xp=jnp))))
    np.testing.assert_allclose(numpy, floats, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(run(*states.T)), floats, rtol=0, atol=1e-14)


def test_a_candidate_wires_its_plant_and_tick():
    """A flow-slew MPC candidate's model: the plant's supply, the pressure loop's models
    (the plant's own), the law's outer tick; a constant one has no model."""
    cand = Candidate(name="m", design="mpc", mpc_slew="flow")
    law = outer_design(cand).law
    mpc = mpc_params(cand, PLANT, law)
    assert (mpc.slew, mpc.slew_p_src) == ("flow", PLANT.supply.p_src)
    assert S.flow_slew_model(mpc, pressure_loop(cand, PLANT), law.dt) == MODEL
    constant = mpc_params(Candidate(name="c", design="mpc"), PLANT, law)
    assert S.flow_slew_model(constant, pressure_loop(cand, PLANT), law.dt) is None


# ------------------------------------------------------------- per-tick rate bounds


@pytest.fixture(scope="module")
def params() -> MpcParams:
    return bench_params()


@pytest.fixture(scope="module")
def cases(params):
    """Random states with random asymmetric rate bounds (du_up, du_down) in [0.3, 1.2]
    (the flow slew gives 0.5-1.5 per tick),
    kept where a rate bound binds in the tight CLARABEL plan, with DAQP's input
    (warm-started along the sequence) and OSQP's (tight, cold)."""
    rng = np.random.default_rng(11)
    ref = M.CvxpyMpc(params)
    rows = []
    while len(rows) < 120:
        x = rng.normal(size=4) * np.array([0.04, 0.05, 0.015, 0.03])
        u_prev = float(np.clip(-x @ params.K[0] + 0.5 * rng.normal(), params.u_min, params.u_max))
        slew = tuple(rng.uniform(0.3, 1.2, size=2))
        plan = ref.solve(x, u_prev, slew=slew, **TIGHT_CLARABEL)
        du = np.diff(np.concatenate([[u_prev], plan]))
        up, down = np.abs(du - slew[0]) < ACTIVE_TOL, np.abs(du + slew[1]) < ACTIVE_TOL
        if up.any() or down.any():
            rows.append((x, u_prev, slew, plan[0], up.any(), down.any()))
    daqp, osqp = MpcSolver(params, settings=UNTIMED), MpcSolver(params, settings=TIGHT_OSQP)
    out_daqp, out_osqp = [], []
    for x, u_prev, slew, *_ in rows:
        out_daqp.append(daqp.solve(x, u_prev, slew=slew))
        osqp.reset()
        out_osqp.append(osqp.solve(x, u_prev, slew=slew))
    return {
        "x": np.array([r[0] for r in rows]),
        "u_prev": np.array([r[1] for r in rows]),
        "slew": np.array([r[2] for r in rows]),
        "u_ref": np.array([r[3] for r in rows]),
        "up": np.array([r[4] for r in rows]),
        "down": np.array([r[5] for r in rows]),
        "daqp": out_daqp,
        "osqp": out_osqp,
    }


def test_runtime_qp_with_per_tick_bounds_matches_clarabel(cases):
    """DAQP (1e-7, issue 13's bound) and OSQP (tight settings, 1e-5 as tests/test_mpc.py)
    against CLARABEL on 120 states whose rate bounds bind (the rise bound in 96 plans, the
    fall bound in 87; measured worst 3.1e-12 for both solvers)."""
    assert cases["up"].sum() >= 10 and cases["down"].sum() >= 10
    assert all(ok for _, ok, _ in cases["daqp"]) and all(ok for _, ok, _ in cases["osqp"])
    daqp = np.array([u for u, _, _ in cases["daqp"]])
    osqp = np.array([u for u, _, _ in cases["osqp"]])
    np.testing.assert_allclose(daqp, cases["u_ref"], rtol=0, atol=1e-7)
    np.testing.assert_allclose(osqp, cases["u_ref"], rtol=0, atol=1e-5)


def _small_states(params, count, seed):
    """States and u_prev = the LQR input small enough that no bound is active, with wide
    random rate bounds (du_up, du_down) in [0.3, 1.2]."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(count, 4)) * 1e-3
    return x, -x @ params.K[0], rng.uniform(0.3, 1.2, size=(count, 2))


def test_jax_qp_with_per_tick_bounds(params, cases):
    """The jax interior point, vmapped with a (du_up, du_down) per state: on the binding
    states it converges and is within 1e-6 of DAQP (issue 13's bound; measured 2.6e-10);
    given (du_max, du_max) it is the constant-slew DAQP (1e-6); without an active bound it
    is the LQR (u = -K x, 1e-8)."""
    qp = M.jax_qp(params)
    small_x, small_u, small_slew = _small_states(params, 20, seed=5)
    constant = np.full((20, 2), params.du_max)
    x = np.concatenate([cases["x"], cases["x"][:20], small_x])
    u_prev = np.concatenate([cases["u_prev"], cases["u_prev"][:20], small_u])
    slew = np.concatenate([cases["slew"], constant, small_slew])
    solve = jax.jit(jax.vmap(lambda x, u, s: M.jax_solve(qp, x, u, 0.0, (s[0], s[1]))))
    result = solve(x, u_prev, slew)
    assert np.all(np.asarray(result.converged))
    u0, n = np.asarray(result.u0), cases["x"].shape[0]
    daqp = np.array([u for u, _, _ in cases["daqp"]])
    np.testing.assert_allclose(u0[:n], daqp, rtol=0, atol=1e-6)
    solver = MpcSolver(params, settings=UNTIMED)
    rows = zip(x[n : n + 20], u_prev[n : n + 20], strict=True)
    u_const = [solver.solve(xi, ui)[0] for xi, ui in rows]
    np.testing.assert_allclose(u0[n : n + 20], u_const, rtol=0, atol=1e-6)
    np.testing.assert_allclose(u0[n + 20 :], small_u, rtol=0, atol=1e-8)


def test_the_constant_slew_is_unchanged(params, cases):
    """Without per-tick bounds the runtime solvers keep +-du_max: passing (du_max, du_max)
    gives the same input to the last bit, and after a tick with other bounds a solve
    without them is a fresh solver's, to the last bit (DAQP and OSQP)."""
    rows = list(zip(cases["x"][:20], cases["u_prev"][:20], cases["slew"][:20], strict=True))
    for settings in (UNTIMED, TIGHT_OSQP):
        fresh, shared = MpcSolver(params, settings=settings), MpcSolver(params, settings=settings)
        for x, u_prev, slew in rows:
            shared.solve(x, u_prev, slew=tuple(slew))
            fresh.reset(), shared.reset()
            assert shared.solve(x, u_prev)[0] == fresh.solve(x, u_prev)[0]
            shared.reset(), fresh.reset()
            same = shared.solve(x, u_prev, slew=(params.du_max, params.du_max))[0]
            assert same == fresh.solve(x, u_prev)[0]


def test_unconstrained_runtime_mpc_with_flow_bounds_is_the_lqr(params):
    """No active constraint under per-tick bounds: DAQP's input is the LQR's, -K x."""
    solver = MpcSolver(params, settings=UNTIMED)
    for x, u_lqr, slew in zip(*_small_states(params, 20, seed=5), strict=True):
        u0, ok, _ = solver.solve(x, u_lqr, slew=tuple(slew))
        assert ok and u0 == pytest.approx(u_lqr, abs=1e-12)


@pytest.mark.parametrize("slew", [(math.nan, 0.5), (-0.1, 0.5), (0.5, math.inf), ("a", 1), (1,)])
def test_bad_per_tick_bounds_fall_back_without_raising(params, slew):
    solver = MpcSolver(params, settings=UNTIMED)
    u0, ok, info = solver.solve(np.full(4, 0.01), 0.0, slew=slew)
    assert not ok and ("slew" in info["status"] or info["status"] == "malformed input")
    assert solver.solve(np.full(4, 0.01), 0.0)[1]  # the next tick solves


# --------------------------------------------------------------- artifact and study


def _flow_params() -> MpcParams:
    cand = Candidate(name="m", design="mpc", mpc_slew="flow")
    return mpc_params(cand, PLANT, outer_design(cand).law)


def _round_trip(arrays: dict) -> MpcParams:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    buffer.seek(0)
    with np.load(buffer, allow_pickle=False) as stored:
        return MpcParams.from_arrays(dict(stored))


def test_params_store_the_slew_and_old_arrays_load_as_constant(params):
    """A flow MPC stores its slew (a string) and supply; a constant one stores exactly the
    arrays it stored before the fields existed, and arrays without them load as constant."""
    flow = _flow_params()
    loaded = _round_trip(flow.to_arrays())
    assert (loaded.slew, loaded.slew_p_src) == ("flow", PLANT.supply.p_src)
    assert set(params.to_arrays()) == set(flow.to_arrays()) - {"slew", "slew_p_src"}
    constant = _round_trip(params.to_arrays())
    assert constant.slew == "constant" and math.isnan(constant.slew_p_src)


@pytest.mark.parametrize(
    ("change", "key"),
    [
        (lambda a: {**a, "slew": np.asarray("fast")}, "mpc.slew"),
        (lambda a: {**a, "slew": np.asarray(1.0)}, "mpc.slew"),
        (lambda a: {k: v for k, v in a.items() if k != "slew_p_src"}, "mpc.slew_p_src"),
        (lambda a: {**a, "slew_p_src": np.asarray(-1.0)}, "mpc.slew_p_src"),
        (lambda a: {**a, "slew": np.asarray("constant")}, "mpc.slew_p_src"),
    ],
)
def test_bad_slew_fields_are_named(change, key):
    with pytest.raises(ConfigError) as err:
        _round_trip(change(_flow_params().to_arrays()))
    assert err.value.key == key
