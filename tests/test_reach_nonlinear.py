"""Valve-level kick reachability (issue 13, item 3): the casadi plant is the numpy plant,
the linear tail is the LP another solver solves alike, and a small problem's optimum is a
valve sequence the numpy plant confirms, at least as good as keeping the valves shut."""

import math
from pathlib import Path

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest

from runtime.physics.params import load_params
from runtime.physics.plant import P_A, P_B, advance_tick_unrolled
from synthesis import casadixp
from synthesis.cli import main
from synthesis.reach_nonlinear import (
    DYNAMIC,
    ReachSettings,
    ReachStart,
    input_range,
    kick_reach,
    mechanical_state,
    relaxed_plant,
    replay,
    rest_state,
    step_config,
    tail_feasible,
    tail_model,
)
from synthesis.reachability import BETA_RATE_STATE, impulse_bound

STUDIES = Path(__file__).resolve().parents[1] / "studies"
PLANT = load_params(STUDIES / "calibrated_plant.toml")


@pytest.mark.parametrize("relaxed", [False, True], ids=["plant", "relaxed"])
def test_casadi_tick_is_the_numpy_plant(relaxed):
    """``runtime.physics`` evaluated on casadi symbols (synthesis.casadixp) and on numpy
    arrays: the same states over 60 ticks of random duties from a kicked, pressurised
    plant (dead band, valve regimes, friction, delay), within 1e-6 relative (measured
    1.5e-14)."""
    from synthesis.reach_nonlinear import tick_function

    plant = relaxed_plant(PLANT) if relaxed else PLANT
    step = step_config(5)
    tick = tick_function(plant, step)
    s = rest_state(plant, step, plant.gas.p0 + 0.6e5, 3.0)
    s.x[P_B] -= 0.4e5
    x, h = s.x[:DYNAMIC], s.dp_history
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(60):
        duty = rng.uniform(0.0, 1.0, 4) * (rng.uniform(size=4) < 0.7)
        s = advance_tick_unrolled(plant, s, duty, step, xp=np)
        out = tick(x, h, duty)
        x, h = np.asarray(out[0]).ravel(), np.asarray(out[1]).ravel()
        scale = np.abs(s.x[:DYNAMIC]) + 1e-3
        worst = max(worst, float(np.max(np.abs(x - s.x[:DYNAMIC]) / scale)))
        assert np.allclose(h, s.dp_history, rtol=1e-6, atol=1e-3)
    assert worst <= 1e-6
    assert abs(s.x[P_A] - s.x[P_B]) > 1e3  # the duties moved the pressures


def test_casadixp_where_and_comparisons_are_symbolic():
    """A comparison of symbols is a symbol (not a bool) and ``where`` branches on it."""
    x, xs = casadixp.symbols("x", 2)
    f = ca.Function("f", [x], [casadixp.column(casadixp.where(xs > 1.0, xs * 2.0, -xs))])
    assert np.asarray(f([0.5, 3.0])).ravel().tolist() == [-0.5, 6.0]


def _tail_feasible_cvxpy(plant, settings, x0) -> bool:
    """The tail with explicit states, solved by CLARABEL (cvxpy)."""
    a_d, b_d, w, reach = tail_model(plant, settings.tail_dt)
    m, stop = settings.tail_steps, plant.arm.alpha_stop / math.pi
    x, u = cp.Variable((4, m + 1)), cp.Variable(m)
    cons = [x[:, 0] == x0, cp.abs(u) <= input_range(plant), cp.abs(x[0, 1:]) <= stop]
    cons += [x[:, 1:] == a_d @ x[:, :-1] + np.outer(b_d, np.ones(m)) @ cp.diag(u)]
    cons += [cp.abs(w @ x[:, m]) <= reach]
    problem = cp.Problem(cp.Minimize(0), cons)
    problem.solve(solver=cp.CLARABEL)
    return problem.status == cp.OPTIMAL


def test_tail_is_the_lp_clarabel_solves_alike():
    """From a pure kick, the tail's largest kick over 0.5 s (HiGHS, impulse_bound on the
    tail model) separates what CLARABEL finds feasible (0.2 % below) from what
    it does not (0.2 % above), and tail_feasible agrees on both."""
    settings = ReachSettings(held_ticks=5, tail_steps=100)
    a_d, b_d, _, _ = tail_model(PLANT, settings.tail_dt)
    bound = impulse_bound(
        a_d, b_d[:, None], state=BETA_RATE_STATE, u_max=input_range(PLANT), du_max=math.inf,
        alpha_max=PLANT.arm.alpha_stop, steps=settings.tail_steps,
    )  # fmt: skip
    for factor, expected in ((0.998, True), (1.002, False)):
        x0 = np.array([0.0, 0.0, 0.0, factor * bound / (10 * math.pi)])
        assert _tail_feasible_cvxpy(PLANT, settings, x0) is expected
        assert tail_feasible(PLANT, PLANT.arm.alpha_stop, settings, x0) is expected


def _shut_valves_kick(settings) -> float:
    """The largest kick recovered by keeping every valve shut over the nonlinear phase and
    then the tail (bisection on the numpy plant): a feasible point of the problem."""
    plant, step = relaxed_plant(PLANT), settings.step
    lo, hi = 0.0, 10.0
    for _ in range(20):
        kick = 0.5 * (lo + hi)
        s = rest_state(plant, step, plant.gas.p0, kick)
        for _ in range(settings.horizon_ticks):
            s = advance_tick_unrolled(plant, s, np.zeros(4), step, xp=np)
        end = np.array(mechanical_state(s.x))
        if tail_feasible(plant, PLANT.arm.alpha_stop, settings, end):
            lo = kick
        else:
            hi = kick
    return math.degrees(lo)


def test_small_problem_optimum_replays_and_beats_shut_valves():
    """12 ticks (5 of them blind), a 0.5 s tail: IPOPT's optimum is a valve sequence the numpy
    plant follows with the arm inside its stops at every tick and a feasible tail, and it
    recovers a larger kick than the shut valves do (a feasible point it must beat)."""
    settings = ReachSettings(held_ticks=5, horizon_ticks=12, substeps=2, tail_steps=100)
    (result,) = kick_reach(PLANT, settings, [ReachStart(150.0, 0.5, 0.0)])
    assert result.status == "Solve_Succeeded"
    check = replay(PLANT, settings, result)
    assert check["tail_feasible"]
    assert check["beta_max_deg"] < 90.0
    assert result.kick_deg_s > _shut_valves_kick(settings) + 1.0
    assert result.duties.shape == (7, 4) and np.all(result.duties >= -1e-7)


def test_reach_refuses_a_study_that_is_not_an_envelope(tmp_path, capsys):
    """Not an envelope study: exit 2 naming the missing table, nothing written (its numeric
    flags are in tests/test_hostile_flags.py)."""
    out = tmp_path / "out"
    assert main(["reach", str(STUDIES / "paper.toml"), "--out", str(out)]) == 2
    assert "envelope" in capsys.readouterr().err
    assert not out.exists()
