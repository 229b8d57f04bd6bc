"""Arm set-point moves while balancing (issue 13, item 3): the operating point of the design
model, the laws that regulate to it (LQG, linear MPC against its cvxpy and jax faces), the
tracking metrics against hand counts, the runtime loop against the jax evaluation on a move,
the study grammar, and the study in a short quick form."""

import dataclasses
import json
import math
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

import runtime.loop
from runtime import artifact
from runtime.cliutil import EXIT_NO_CANDIDATE
from runtime.control.lqg import (
    lqg_init,
    lqg_update,
    reference_point,
    reference_unit,
    steady_state,
)
from runtime.control.mpc import DaqpMpc, DaqpSettings
from runtime.errors import ConfigError
from runtime.loop import RunOptions, noise_rows, run_simulated
from runtime.physics.params import load_params
from runtime.physics.plant import ALPHA, BETA, NX, StepConfig
from synthesis import mpc as M
from synthesis.candidates import (
    du_max,
    extended_weights,
    mpc_params,
    outer_design,
    pressure_loop,
)
from synthesis.cli import main
from synthesis.emit import EQUIVALENCE_TOL, emit
from synthesis.linearize import PAPER_A, PAPER_B
from synthesis.metrics import (
    SETTLE_BAND,
    SETTLE_HOLD,
    MetricWindows,
    run_metrics,
    tracking_metrics,
)
from synthesis.study import TRACKING, Candidate, load_study

STUDIES = Path(__file__).resolve().parents[1] / "studies"
SETPOINT = STUDIES / "setpoint.toml"
PLANT = load_params(STUDIES / "calibrated_plant.toml")
TIGHT_CLARABEL = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12}
DEG30 = math.radians(30.0)


def _law(design="lqg-aware"):
    return outer_design(Candidate(name="c", design=design)).law


# ------------------------------------------------------------------ the operating point


@pytest.mark.parametrize("design", ["lqg-aware", "lqg-paper"])
def test_steady_state_is_the_continuous_models_equilibrium(design):
    """The discrete steady state at alpha / pi = 1 solves (A_d - I) x + B_d u = 0 and equals
    the equilibrium of the continuous eq. (7) solved on its own (a zero-order hold keeps
    equilibria): A x + B u = 0 with x_1 = 1, three equations in (x_3, u) (x_2 = x_4 = 0)."""
    law = _law(design)
    ss = steady_state(law.A_d, law.B_d, xp=np)
    n = law.A_d.shape[0]
    assert ss.x[0] == 1.0
    np.testing.assert_allclose((law.A_d - np.eye(n)) @ ss.x + law.B_d @ ss.u, 0.0, atol=1e-12)
    rows = [1, 3]  # alpha'' = 0 and beta'' = 0 at rest: A[r, 0] + A[r, 2] x3 + B[r] u = 0
    lhs = np.array([[PAPER_A[r, 2], PAPER_B[r, 0]] for r in rows])
    x3, u = np.linalg.solve(lhs, -PAPER_A[rows, 0])
    assert ss.x[2] == pytest.approx(x3, rel=1e-9) and ss.u[0] == pytest.approx(u, rel=1e-9)
    assert abs(ss.x[2]) < 1e-3  # the printed rounding of eq. (7): upright within 0.1 %
    np.testing.assert_allclose(ss.x[[1, 3]], 0.0, atol=1e-12)
    if n > 4:  # the pressure-aware model: the Delta p state and the delayed input hold u
        np.testing.assert_allclose(ss.x[4:], ss.u[0], rtol=1e-12)


def test_singular_model_is_refused_naming_the_field():
    """A model with a second pure integrator (x_2+ = x_2 + 0.02 u) leaves x_2 undetermined
    at rest: no unique steady state with alpha held, refused naming the model."""
    with pytest.raises(ConfigError) as err:
        steady_state(np.eye(2), np.array([[0.0], [0.02]]), xp=np)
    assert err.value.key == "lqg.A_d"


def test_lqg_brings_its_design_model_to_the_reference():
    """On its own (noise-free, linear) design model the LQG with the 30 deg operating point
    comes to rest at it: alpha within 1e-9 rad of 30 deg; with a zero reference it is the
    regulator, bit for bit."""
    law = _law()
    unit = reference_unit(law)
    ref = reference_point(unit, DEG30)
    x = np.zeros(law.A_d.shape[0])
    state = lqg_init(law, xp=np)
    for _ in range(1500):
        state, u = lqg_update(law, state, law.C @ x, xp=np, ref=ref)
        x = law.A_d @ x + law.B_d @ u
    assert x[0] * law.y_scale[0] == pytest.approx(DEG30, abs=1e-9)
    np.testing.assert_allclose(state.x_hat, ref.x, atol=1e-9)
    y = law.C @ np.full(law.A_d.shape[0], 0.01)
    free = lqg_update(law, lqg_init(law, xp=np), y, xp=np)
    zero = lqg_update(law, lqg_init(law, xp=np), y, xp=np, ref=reference_point(unit, 0.0))
    assert np.array_equal(free[1], zero[1])


# ------------------------------------------------------------ the MPC and its three faces


@pytest.fixture(scope="module")
def tight_mpc():
    """The aware MPC with |u| <= 0.5 (the 30 deg operating point needs 0.28), soft
    |alpha| <= 35 deg: both bounds bind near the reference, asymmetrically about it."""
    law = _law()
    q, r = extended_weights(Candidate(name="c", design="mpc"), law.A_d.shape[0])
    return M.design_mpc(
        law.A_d, law.B_d, Q=q * law.dt, R=r * law.dt, u_min=-0.5, u_max=0.5,
        du_max=du_max(PLANT, law.dt), alpha_max=math.radians(35.0), horizon=15,
    )  # fmt: skip


def _states(params, n, seed):
    """States about the reference r (alpha_ref / pi, uniform in +-30 deg) and inputs."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(-1.0, 1.0, n) * DEG30 / math.pi
    ss = steady_state(params.A_d, params.B_d, xp=np)
    spread = np.array([0.03, 0.3, 0.02, 0.1, 0.3, 0.3])
    x = r[:, None] * ss.x[None, :] + rng.standard_normal((n, params.A_d.shape[0])) * spread
    return x, rng.uniform(-0.5, 0.5, n), r


def test_mpc_with_a_reference_matches_cvxpy_and_jax(tight_mpc):
    """DAQP on the condensed QP with the reference column equals the plain cvxpy problem
    (deviation cost, bounds on the absolute u and alpha; CLARABEL, tight) within 1e-7 of
    u_max, and the jax interior point equals DAQP within 1e-6, on 40 states about +-30 deg
    operating points; the input bound binds on the absolute input (plans reach u_max but
    never u_ss + u_max) in some, the alpha bound in others."""
    p = tight_mpc
    x, u_prev, r = _states(p, 40, seed=3)
    solver = DaqpMpc(p, settings=DaqpSettings(time_limit=10.0))
    ref = M.CvxpyMpc(p)
    u_jax = jax.jit(jax.vmap(lambda a, b, c: M.jax_solve(M.jax_qp(p), a, b, c).u0))(x, u_prev, r)
    at_u_max = at_alpha = 0
    for i in range(x.shape[0]):
        u0, ok, _ = solver.solve(x[i], u_prev[i], r[i])
        plan = solver.plan()
        u_cvx = ref.solve(x[i], u_prev[i], ref=r[i], **TIGHT_CLARABEL)
        assert ok and abs(u0 - u_cvx[0]) <= 1e-7 * p.u_max
        assert abs(float(u_jax[i]) - u0) <= 1e-6 * p.u_max
        np.testing.assert_allclose(plan.u, u_cvx, atol=1e-6)
        assert np.all(np.abs(plan.u) <= p.u_max + 1e-9)
        at_u_max += bool(np.any(np.abs(np.abs(plan.u) - p.u_max) < 1e-9))
        at_alpha += bool(np.any(np.abs(plan.x1) > p.x1_max - 1e-9))
    assert at_u_max >= 10 and at_alpha >= 10


def test_unconstrained_mpc_with_a_reference_is_the_lqr(tight_mpc):
    """Near the operating point no bound binds: the MPC input is u_ss - K (x - x_ss)."""
    p = tight_mpc
    solver = DaqpMpc(p)
    ss = steady_state(p.A_d, p.B_d, xp=np)
    for r in (-0.1, 0.05, 0.15):
        x = r * ss.x + 1e-4
        u0, ok, info = solver.solve(x, r * ss.u[0], r)
        assert ok and info["iterations"] == 0
        assert u0 == pytest.approx(r * ss.u[0] - p.K[0] @ (x - r * ss.x), abs=1e-12)


# ------------------------------------------------------------------------- the metrics


def test_tracking_metrics_against_hand_counts():
    """A made-up alpha trace at 100 Hz: a move to +30 deg at tick 100 that overshoots to
    33 deg, enters the 2 deg band at tick 180 for good; a move back to 0 at tick 400 that
    ends 3 deg off (never settles). Beta peaks at 4 deg after the first move."""
    rate, n = 100.0, 700
    alpha = np.zeros(n)
    alpha[100:150] = np.radians(33.0)
    alpha[150:180] = np.radians(27.0)
    alpha[180:400] = np.radians(31.0)
    alpha[400:] = np.radians(3.0)
    beta = np.zeros(n)
    beta[120] = np.radians(4.0)
    m = tracking_metrics(alpha, beta, MetricWindows(rate, n, (), moves=((100, DEG30), (400, 0.0))))
    assert float(m["settled_rate"]) == 0.5
    assert math.isnan(float(m["settling_s"]))  # the second move never settles
    assert float(m["overshoot_deg"]) == pytest.approx(3.0)  # 33 over 30; 3 over 0 is the wrong way
    assert float(m["tracking_error_deg"]) == pytest.approx((1.0 + 3.0) / 2)  # last 1 s of each
    assert float(m["move_beta_peak_deg"]) == pytest.approx(4.0)
    assert SETTLE_BAND == pytest.approx(math.radians(2.0)) and SETTLE_HOLD == 1.0
    m1 = tracking_metrics(alpha[:400], beta[:400], MetricWindows(rate, 400, (), ((100, DEG30),)))
    assert float(m1["settled_rate"]) == 1.0 and float(m1["settling_s"]) == pytest.approx(0.8)
    x = np.zeros((n, NX))
    x[:, ALPHA], x[:, BETA] = alpha, beta
    x[650:, BETA] = np.radians(100.0)  # the run falls: every set-point metric is NaN
    windows = MetricWindows(rate, n, (), ((100, DEG30), (400, 0.0)))
    fell = run_metrics(x, np.zeros((n, 4)), np.zeros((n, 2)), windows, p0=1e5, alpha_limit=1.0,
                       p_limit=1e9)  # fmt: skip
    assert float(fell["balanced_rate"]) == 0.0
    assert all(math.isnan(float(fell[k])) for k in TRACKING)  # finite had it stayed up (above)


# -------------------------------------------------------- the runtime against the jax loop


N_MOVE = 300  # ticks of the move replays


@pytest.fixture(scope="module")
def move_replays(tmp_path_factory):
    """The aware LQG and the DAQP MPC (soft |alpha| <= 30 deg, the reference itself)
    emitted with a 1.5 s replay of a move 0 -> 30 deg at 0.25 s and back at 1 s and a
    30 deg/s kick at 0.6 s; per MPC plan: whether the (shifted) alpha bound is active."""
    t = np.arange(N_MOVE) / 200.0
    reference = np.where((t >= 0.25) & (t < 1.0), DEG30, 0.0)
    kicks = np.zeros(N_MOVE)
    kicks[120] = math.radians(30.0)
    step, options = StepConfig(substeps=5, history=14), RunOptions(duration=1.5, beta0=0.0)
    active = []

    class Recording(DaqpMpc):
        def solve(self, x0, u_prev, ref=0.0):
            out = super().solve(x0, u_prev, ref)
            active.append(bool(np.any(np.abs(self.plan().x1) > self.params.x1_max - 1e-6)))
            return out

    untimed = DaqpSettings(time_limit=10.0)  # a loaded machine must not decide the test
    out = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(runtime.loop, "MpcSolver", lambda m, settings: Recording(m, settings=untimed))
        for cand in (
            Candidate(name="lqg", design="lqg-aware"),
            Candidate(name="mpc30", design="mpc", mpc_alpha_bound=DEG30),
        ):
            law = outer_design(cand).law
            mpc = mpc_params(cand, PLANT, law) if cand.design == "mpc" else None
            out[cand.name] = emit(
                tmp_path_factory.mktemp(cand.name) / "c", name=cand.name, law=law,
                pressure=pressure_loop(cand, PLANT), plant=PLANT, step=step,
                compute_delay_ticks=1, seed=0, options=options, metrics={}, mpc=mpc,
                scenario={"kicks": kicks, "reference": reference},
            )  # fmt: skip
    return out, step, options, kicks, reference, np.array(active)


@pytest.mark.slow
def test_runtime_tracks_the_move_as_the_jax_loop(move_replays):
    """``deploy --lockstep``'s loop on a set-point move reproduces the jax evaluation within
    EQUIVALENCE_TOL (1e-6 rad; measured 1.9e-9 for the MPC) for the LQG and the DAQP MPC,
    with no MPC fallback, the MPC's alpha bound about the absolute angle active in some
    plans (5 of 75 measured); the reference changes the run: without it the runtime's
    pendulum differs by more than 1e-3 rad and the arm stays within 15 deg; with it the arm
    passes 25 deg and the default MPC, whose bounds never bind here, gives the LQG's input
    within 1e-9."""
    replays, step, options, kicks, reference, active = move_replays
    for name, (_, replay) in replays.items():
        assert replay.max_abs_dbeta <= EQUIVALENCE_TOL, name  # emit gates it too
        assert replay.summary["balanced"], name
        assert replay.summary.get("mpc_fallbacks", 0) == 0
    assert replays["mpc30"][1].summary["mpc_solves"] == active.size == N_MOVE // 4
    assert active.sum() >= 3
    controller, replay = replays["lqg"]
    noise = noise_rows(0, N_MOVE)
    free, _ = run_simulated(controller, PLANT, step, noise, options=options, kicks=kicks)
    assert np.max(np.abs(free["beta_true"] - replay.beta_numpy)) > 1e-3
    assert np.max(np.abs(free["alpha_true"])) < math.radians(15.0)
    # the default MPC (soft |alpha| <= 50 deg) on the same move: no bound binds, so it is
    # the LQG's state feedback about the operating point (the set-point study's finding)
    mpc50 = dataclasses.replace(
        controller, kind="mpc", solver="daqp",
        mpc=mpc_params(Candidate(name="m", design="mpc"), PLANT, controller.law),
    )  # fmt: skip
    lqg, _ = run_simulated(controller, PLANT, step, noise, options=options, kicks=kicks,
                           reference=reference)  # fmt: skip
    mpc, summary = run_simulated(mpc50, PLANT, step, noise, options=options, kicks=kicks,
                                 reference=reference)  # fmt: skip
    assert summary["mpc_fallbacks"] == 0 and np.max(lqg["alpha_true"]) > math.radians(25.0)
    np.testing.assert_allclose(mpc["u"], lqg["u"], rtol=0, atol=1e-9)


def test_runtime_refuses_a_malformed_reference():
    """A reference of the wrong length or with a NaN is refused before arming."""
    cand = Candidate(name="lqg", design="lqg-aware")
    law = outer_design(cand).law
    controller = artifact.Controller(
        name="lqg", kind="lqg", law=law, pressure=pressure_loop(cand, PLANT), inner_hz=200.0,
        outer_hz=50.0, compute_delay_ticks=1, meta={},
        limits={"p_trip": 4e5 + PLANT.gas.p0, "alpha_max": 0.87, "beta_max": 0.52},
    )  # fmt: skip
    n = 40
    step, options = StepConfig(substeps=2, history=14), RunOptions(duration=0.2)
    for bad in (np.zeros(n - 1), np.where(np.arange(n) == 7, np.nan, 0.0)):
        with pytest.raises(ConfigError) as err:
            run_simulated(controller, PLANT, step, noise_rows(0, n), options=options,
                          reference=bad)  # fmt: skip
        assert err.value.key == "reference"
    cols, _ = run_simulated(controller, PLANT, step, noise_rows(0, n), options=options,
                            reference=np.zeros(n))  # fmt: skip
    free, _ = run_simulated(controller, PLANT, step, noise_rows(0, n), options=options)
    assert np.array_equal(cols["u"], free["u"])  # a zero reference is the regulator


# ------------------------------------------------------------------ the study and grammar


def _study(tmp_path, *edits) -> Path:
    text = SETPOINT.read_text()
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new, 1)
    shutil.copy(STUDIES / "calibrated_plant.toml", tmp_path)
    path = tmp_path / "setpoint.toml"
    path.write_text(text)
    return path


def test_setpoint_study_validates():
    study = load_study(SETPOINT)
    sp = study.scenarios.setpoint
    assert sp.times == (1.0, 4.0, 7.0, 10.0)
    np.testing.assert_allclose(np.degrees(sp.alpha), [30.0, 0.0, -30.0, 0.0])
    assert sp.moves() == tuple(zip(sp.times, sp.alpha, strict=True))
    np.testing.assert_allclose(np.degrees(sp.at(np.array([0.5, 1.0, 5.0, 9.99, 12.0]))),
                               [0.0, 30.0, 0.0, -30.0, 0.0])  # fmt: skip


TIMES = 'times = { value = [1.0, 4.0, 7.0, 10.0], unit = "s" }'
ALPHAS = 'alpha = { value = [30.0, 0.0, -30.0, 0.0], unit = "deg" }'


@pytest.mark.parametrize(
    "edits, key",
    [
        ([(TIMES, 'times = { value = [1.0, 4.0, 4.0, 10.0], unit = "s" }')],
         "scenarios.setpoint.times[2]"),
        ([(ALPHAS, 'alpha = { value = [30.0, 0.0], unit = "deg" }')],
         "scenarios.setpoint.alpha.value"),
        ([(ALPHAS, 'alpha = { value = [60.0, 0.0, -30.0, 0.0], unit = "deg" }')],
         "scenarios.setpoint.alpha[0]"),
        ([(ALPHAS, "alpha = { value = [30.0, 0.0, -30.0, 0.0] }")], "scenarios.setpoint.alpha"),
        ([(TIMES, 'times = { value = [1.0, 4.0, 7.0, 99.0], unit = "s" }')],
         "scenarios.setpoint.times[3]"),
        ([(", " + ALPHAS, "")], "scenarios.setpoint"),
        ([('design = "mpc"', 'design = "nmpc"')], "candidate[1].design"),
        ([("[selection]", '[tuning]\nenabled = true\nbase = "aware-lqg"\n\n[selection]')],
         "tuning.enabled"),
    ],
)  # fmt: skip
def test_bad_setpoint_study_exits_2_naming_the_key(tmp_path, capsys, edits, key):
    out = tmp_path / "out"
    assert main(["run", str(_study(tmp_path, *edits)), "--out", str(out)]) == 2
    assert key in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_setpoint_study_quick(tmp_path, capsys):
    """A 3 s cut of the study with its baseline alone (one move to +30 deg at 0.5 s and
    back at 2 s, one kick at 1.2 s; --quick: 2 held-out runs; a requirement no run meets,
    settled_rate >= 1, so that nothing is emitted and replayed: the runtime's side is
    test_runtime_tracks_the_move_as_the_jax_loop): the LQG balances through it, the
    tracking metrics are defined (none settles: the limit cycle is wider than the band,
    docs/studies.md) and the report tabulates them."""
    path = _study(
        tmp_path,
        ('value = 13.0, unit = "s"', 'value = 3.0, unit = "s"'),
        ("value = [2.0, 4.7, 8.0]", "value = [1.2]"),
        (TIMES, 'times = { value = [0.5, 2.0], unit = "s" }'),
        (ALPHAS, 'alpha = { value = [30.0, 0.0], unit = "deg" }'),
        ('[[candidate]]\nname = "mpc-aware"', '[[skipped]]\nname = "mpc-aware"'),
        ("[selection]", '[selection]\nrequire = { settled_rate = [">=", 1.0] }'),
    )
    text = path.read_text()
    path.write_text(text[: text.index("[[skipped]]")] + text[text.index("[selection]") :])
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--quick", "--json"]) == EXIT_NO_CANDIDATE
    summary = json.loads(capsys.readouterr().out)
    (row,) = summary["candidates"]
    m = row["metrics"]
    assert row["name"] == "aware-lqg" and summary["chosen"] is None
    assert row["balanced_runs"] == 2 and not row["qualified"]
    assert m["settled_rate"] == 0.0 and m["settling_s"] is None and "settling_s_reason" in m
    assert m["tracking_error_deg"] > 1.0 and m["overshoot_deg"] >= 0.0
    assert 0.0 < m["move_beta_peak_deg"] < 30.0
    html = (out / "report.html").read_text()
    assert all(k in html for k in TRACKING) and (out / "traces.png").stat().st_size > 0
