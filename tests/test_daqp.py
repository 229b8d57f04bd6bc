"""The runtime MPC on DAQP (issue 13): exactness against CLARABEL and the jax QP, the LQR
without active constraints, warm starts, the LQG fallback, the artifact's solver field and
the gated two-engine replay of an MPC artifact whose alpha bound and rate limit bind.

The problem is the benchmark's (``synthesis.bench.mpc.bench_params``): the paper's model
(eq. (7)), weights Q = diag(20, 0.5, 100, 0.5), R = 10 (Sec. V-B), the eq. (15) input
range of a 3 bar source, du_max 0.5 per tick and a soft 0.5 rad bound on alpha.
"""

from __future__ import annotations

import dataclasses
import json

import control
import jax
import numpy as np
import pytest

import runtime.loop
from runtime import artifact
from runtime.control.mpc import DaqpMpc, DaqpSettings, MpcParams, MpcSolver, OsqpMpc, OsqpSettings
from runtime.errors import ArtifactError, ConfigError
from runtime.loop import RunOptions, noise_rows, run_simulated
from runtime.physics.params import reference_params
from runtime.physics.plant import StepConfig
from synthesis import mpc as M
from synthesis.bench.mpc import bench_params
from synthesis.candidates import extended_weights, mpc_params, outer_design, pressure_loop
from synthesis.emit import EQUIVALENCE_TOL, emit
from synthesis.study import Candidate

PLANT = reference_params()
# CLARABEL tight enough for a 1e-7 reference: at 1e-10 (tests/test_mpc.py) it was off by
# 4.1e-7 on one state of 1000 (DAQP's input there matched OSQP at eps 1e-10 to 1e-14).
TIGHT_CLARABEL = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12}
STATE_STD = np.array([0.04, 0.05, 0.015, 0.03])  # as tests/test_mpc.py: alpha ~ 7 deg (1 sigma)
ACTIVE_TOL = 1e-6
N_CASES = 1000  # random states, each with an active constraint in the CLARABEL plan
CLARABEL_TOL = 1e-7  # issue 13: DAQP vs CLARABEL (tight), normalised u = Delta p / p_bar
JAX_TOL = 1e-6  # issue 13: jax QP vs DAQP
# The runtime's 2 ms time limit, lifted where a test asks for answers: on a loaded machine
# a 100 us solve is sometimes preempted for milliseconds (measured up to 24 ms with load 6
# on 2 cores), and the speed of the test machine must not decide the test.
UNTIMED = DaqpSettings(time_limit=10.0)


@pytest.fixture(scope="module")
def params() -> MpcParams:
    return bench_params()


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
    """The first N_CASES random states (u_prev off the LQR input) whose CLARABEL plan has an
    active constraint, with the tight CLARABEL input and DAQP's, warm-started along the
    sequence (each state starts from the previous one's active set) and cold."""
    rng = np.random.default_rng(7)
    ref = M.CvxpyMpc(params)
    x, u_prev, u_ref = [], [], []
    while len(x) < N_CASES:
        xi = rng.normal(size=4) * STATE_STD
        ui = float(np.clip(-xi @ params.K[0] + 0.5 * rng.normal(), params.u_min, params.u_max))
        u = ref.solve(xi, ui, **TIGHT_CLARABEL)[0]
        if _active(params, ref, ui):
            x.append(xi), u_prev.append(ui), u_ref.append(u)
    warm, cold = MpcSolver(params, settings=UNTIMED), MpcSolver(params, settings=UNTIMED)
    warm_out, cold_out = [], []
    for xi, ui in zip(x, u_prev, strict=True):
        warm_out.append(warm.solve(xi, ui))
        cold.reset()
        cold_out.append(cold.solve(xi, ui))
    return {
        "x": np.array(x),
        "u_prev": np.array(u_prev),
        "u_ref": np.array(u_ref),
        "warm": np.array([o[0] for o in warm_out]),
        "warm_ok": np.array([o[1] for o in warm_out]),
        "cold": np.array([o[0] for o in cold_out]),
        "cold_ok": np.array([o[1] for o in cold_out]),
        "iterations": np.array([o[2]["iterations"] for o in warm_out]),
    }


def test_default_solver_is_daqp(params):
    assert type(MpcSolver(params)) is DaqpMpc
    assert type(MpcSolver(params, settings=DaqpSettings(iter_limit=50))) is DaqpMpc
    assert type(MpcSolver(params, settings=OsqpSettings())) is OsqpMpc


@pytest.mark.slow
def test_daqp_matches_clarabel(cases):
    """DAQP vs cvxpy/CLARABEL (tight) on 1000 states with active constraints: every solve
    ok, warm-started and cold, and |du0| <= 1e-7 (measured worst 2.9e-10; DAQP's warm and
    cold inputs agree to 1e-11)."""
    assert cases["warm_ok"].all() and cases["cold_ok"].all()
    assert np.median(cases["iterations"]) > 1  # DAQP itself solved them, not the z = 0 path
    np.testing.assert_allclose(cases["warm"], cases["u_ref"], rtol=0, atol=CLARABEL_TOL)
    np.testing.assert_allclose(cases["cold"], cases["u_ref"], rtol=0, atol=CLARABEL_TOL)
    np.testing.assert_allclose(cases["warm"], cases["cold"], rtol=0, atol=1e-11)


def test_jax_qp_matches_daqp(params, cases):
    """The jax interior point (vmapped) converges on the same 1000 states and its input is
    within 1e-6 of DAQP's (measured worst 1.4e-8). On states 1.5 times as large the
    worst was 7.6e-7 to 1.7e-6 depending on the draw (converged flag set: the jax
    stopping rule scales its residuals by the slack cost), reported in issue 13."""
    qp = M.jax_qp(params)
    result = jax.jit(jax.vmap(lambda xi, ui: M.jax_solve(qp, xi, ui)))(cases["x"], cases["u_prev"])
    assert np.all(np.asarray(result.converged))
    np.testing.assert_allclose(np.asarray(result.u0), cases["warm"], rtol=0, atol=JAX_TOL)


def test_unconstrained_mpc_is_the_lqr(params):
    """No active constraint: u = -K x with K = control.dlqr (closed form of the DARE)."""
    k, _, _ = control.dlqr(params.A_d, params.B_d, params.Q, params.R)
    rng = np.random.default_rng(3)
    solver = MpcSolver(params, settings=UNTIMED)
    for x in rng.normal(size=(50, 4)) * 1e-3:
        u_lqr = float(-k[0] @ x)
        u0, ok, info = solver.solve(x, u_lqr)
        assert ok and info["status"] == "solved"
        assert u0 == pytest.approx(u_lqr, abs=1e-12)


def test_warm_start_follows_a_closed_loop(params):
    """Along a pushed closed loop DAQP warm-started equals a fresh solver on every tick, and
    the warm start saves iterations where constraints are active."""
    rng = np.random.default_rng(2)
    warm = MpcSolver(params, settings=UNTIMED)
    x, u_prev, saved, active = np.zeros(4), 0.0, 0, 0
    for tick in range(200):
        u_warm, ok, info = warm.solve(x, u_prev)
        fresh = MpcSolver(params, settings=UNTIMED)
        u_cold, ok_cold, info_cold = fresh.solve(x, u_prev)
        assert ok and ok_cold
        assert u_warm == pytest.approx(u_cold, abs=1e-11)
        if info_cold["iterations"] > 0:
            active += 1
            saved += info_cold["iterations"] - info["iterations"]
        x = params.A_d @ x + params.B_d[:, 0] * u_warm
        if tick % 20 == 5:
            x[1] += 0.05 * rng.normal()
            x[3] += 0.02 * rng.normal()
        u_prev = u_warm
    assert active >= 20 and saved > 0


@pytest.mark.parametrize(
    ("settings", "status"),
    [
        (DaqpSettings(iter_limit=1, time_limit=10.0), "iteration limit reached"),
        (DaqpSettings(time_limit=1e-9), "time limit reached"),
    ],
)
def test_limits_fall_back_to_rate_limited_lqr(params, settings, status):
    """A solve cut by DAQP's iteration or time limit is not ok and returns sat(-K x), rate
    limited; the next solve starts cold and succeeds with the limit lifted."""
    solver = MpcSolver(params, settings=settings)
    x, u_prev = np.array([0.1, 0.2, -0.05, 0.1]), 0.0
    u0, ok, info = solver.solve(x, u_prev)
    lqr = float(-params.K[0] @ x)
    assert not ok and info["status"] == status
    assert abs(lqr - u_prev) > params.du_max
    assert u0 == pytest.approx(u_prev + np.sign(lqr - u_prev) * params.du_max)


def test_bad_input_never_raises(params):
    solver = MpcSolver(params, settings=UNTIMED)
    u0, ok, info = solver.solve(np.array([np.inf, 0.0, 0.0, 0.0]), 0.7)
    assert (u0, ok, info["status"]) == (0.7, False, "non-finite input")
    u0, ok, info = solver.solve("four numbers", 0.0)
    assert not ok and np.isnan(u0) and info["status"] == "malformed input"
    x = np.array([0.1, 0.2, -0.05, 0.1])
    assert solver.solve(x, np.nan)[1] is False  # u_prev NaN: non-finite, held
    u0, ok, _ = solver.solve(x, 0.0)
    assert ok and u0 == pytest.approx(M.CvxpyMpc(params).solve(x, 0.0)[0], abs=1e-6)


@pytest.mark.parametrize(
    ("settings", "key"),
    [
        ({"iter_limit": 0}, "mpc.daqp.iter_limit"),
        ({"iter_limit": 2.5}, "mpc.daqp.iter_limit"),
        ({"time_limit": 0.0}, "mpc.daqp.time_limit"),
        ({"time_limit": float("inf")}, "mpc.daqp.time_limit"),
    ],
)
def test_daqp_settings_reject(settings, key):
    with pytest.raises(ConfigError) as err:
        DaqpSettings(**settings)
    assert err.value.key == key


# ------------------------------------------------------------------------- artifact

CAND = Candidate(name="mpc", design="mpc", jitter_amp=4000.0)


def _bound_mpc(law) -> MpcParams:
    """The candidate's MPC with a 15 deg alpha bound and a 0.3 per tick rate limit, tight
    enough that both bind from a 6 deg initial pendulum angle while it still balances."""
    q, r = extended_weights(CAND, law.A_d.shape[0])
    return M.design_mpc(
        law.A_d, law.B_d, Q=q * law.dt, R=r * law.dt, u_min=-3.0, u_max=3.0,
        du_max=0.3, alpha_max=np.radians(15.0),
    )  # fmt: skip


def _save(out, mpc=None, **solver):
    law = outer_design(CAND).law
    return artifact.save(
        out,
        name="mpc",
        law=law,
        pressure=pressure_loop(CAND, PLANT),
        limits={
            "p_trip": 4.0e5 + PLANT.gas.p0,
            "alpha_max": 0.87,
            "beta_max": 0.52,
            "u_max": float(np.max(law.u_max)),
        },
        compute_delay_ticks=1,
        meta={
            "plant_digest": PLANT.digest(),
            "plant": {k: float(v) for k, v in PLANT.as_dict().items()},
            "source_commit": "0" * 40,
            "evaluation": {"seed": 0, "duration_s": 3.0, "substeps": 5, "pwm": "resolved"},
            "metrics": {},
        },
        known_y=0.01 * np.random.default_rng(0).standard_normal((20, law.C.shape[0])),
        mpc=_bound_mpc(law) if mpc is None else mpc,
        **solver,
    )


def _edit(path, fn):
    doc = json.loads((path / "controller.json").read_text())
    fn(doc)
    (path / "controller.json").write_text(json.dumps(doc))


def test_artifact_solver_round_trip(tmp_path):
    """An MPC artifact is DAQP unless OSQP is asked for; each loads as it was written and
    the loop's call ``MpcSolver(mpc, settings=osqp)`` picks the artifact's solver."""
    daqp_dir = _save(tmp_path / "daqp")
    doc = json.loads((daqp_dir / "controller.json").read_text())
    assert doc["solver"] == "daqp" and "osqp" not in doc
    loaded = artifact.load(daqp_dir)
    assert (loaded.solver, loaded.osqp) == ("daqp", None)
    assert type(MpcSolver(loaded.mpc, settings=loaded.osqp)) is DaqpMpc
    settings = OsqpSettings(eps_abs=1e-6)
    osqp_dir = _save(tmp_path / "osqp", solver="osqp", osqp=settings)
    doc = json.loads((osqp_dir / "controller.json").read_text())
    assert "solver" not in doc and doc["osqp"] == settings.to_dict()  # the older form
    loaded = artifact.load(osqp_dir)
    assert (loaded.solver, loaded.osqp) == ("osqp", settings)
    assert type(MpcSolver(loaded.mpc, settings=loaded.osqp)) is OsqpMpc
    # "solver": "osqp" may be written out; deleting it again leaves an older artifact
    _edit(osqp_dir, lambda d: d.update(solver="osqp"))
    assert artifact.load(osqp_dir).solver == "osqp"
    _edit(osqp_dir, lambda d: d.pop("solver"))
    assert artifact.load(osqp_dir).solver == "osqp"


def test_older_artifacts_load():
    """The stored artifact from before the solver field (LQG) loads, with no solver."""
    loaded = artifact.load("tests/data/lqg-aware-artifact")
    assert loaded.kind == "lqg" and loaded.solver is None and loaded.osqp is None


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda d: d.update(solver="qpoases"), "solver"),
        (lambda d: d.update(solver="DAQP"), "solver"),
        (lambda d: d.update(solver=1), "solver"),
        (lambda d: d.update(solver=None), "solver"),
        (lambda d: d.pop("solver"), "osqp"),  # without the field it is OSQP: no settings
        (lambda d: d.update(solver="osqp"), "osqp"),
        (lambda d: d.update(osqp=OsqpSettings().to_dict()), "osqp"),
    ],
)
def test_bad_solver_fields_are_named(tmp_path, edit, key):
    path = _save(tmp_path / "a")
    _edit(path, edit)
    with pytest.raises(ArtifactError) as info:
        artifact.load(path)
    assert info.value.key == key


def test_artifact_keeps_the_flow_slew_and_names_an_unknown_one(tmp_path):
    """``save``/``load`` keep an MPC's flow slew (a string array beside the numbers of the
    npz); an unknown value is refused naming ``mpc.slew``; a constant-slew artifact stores
    no slew arrays (as before the field existed) and loads as constant."""
    law = outer_design(CAND).law
    cand = dataclasses.replace(CAND, mpc_slew="flow")
    path = _save(tmp_path / "flow", mpc=mpc_params(cand, PLANT, law))
    loaded = artifact.load(path)
    assert (loaded.mpc.slew, loaded.mpc.slew_p_src) == ("flow", PLANT.supply.p_src)
    npz = path / "controller.npz"
    with np.load(npz) as data:
        arrays = dict(data)
    np.savez(npz, **{**arrays, "mpc_slew": np.asarray("fast")})
    with pytest.raises(ArtifactError) as info:
        artifact.load(path)
    assert info.value.key == "mpc.slew"
    constant = _save(tmp_path / "constant")
    with np.load(constant / "controller.npz") as data:
        assert not {"mpc_slew", "mpc_slew_p_src"} & set(data.files)
    assert artifact.load(constant).mpc.slew == "constant"


def test_save_refuses_inconsistent_solver(tmp_path):
    with pytest.raises(ArtifactError) as info:
        _save(tmp_path / "a", solver="qpoases")
    assert info.value.key == "solver"
    with pytest.raises(ArtifactError) as info:
        _save(tmp_path / "b", solver="daqp", osqp=OsqpSettings())
    assert info.value.key == "osqp"


# ------------------------------------------------------------------ replay, fallback


@pytest.fixture(scope="module")
def bound_replay(tmp_path_factory):
    """``emit`` of the bound MPC on DAQP, 3 s from a 6 deg pendulum angle, with every
    runtime solve recorded: (ok, rate limit active in the plan, alpha bound active). The
    loop's solver is replaced by a recording one, time limit lifted (UNTIMED)."""
    records = []

    class Recording(DaqpMpc):
        def solve(self, x0, u_prev):
            out = super().solve(x0, u_prev)
            p, plan = self.params, self.plan()
            u_before = np.concatenate([[np.clip(u_prev, p.u_min, p.u_max)], plan.u[:-1]])
            rate = np.abs(np.abs(plan.u - u_before) - p.du_max) < ACTIVE_TOL
            alpha = np.abs(plan.x1) > p.x1_max - ACTIVE_TOL
            records.append((out[1], bool(rate.any()), bool(alpha.any())))
            return out

    law = outer_design(CAND).law
    step = StepConfig(substeps=5, history=14)
    options = RunOptions(duration=3.0, beta0=float(np.radians(6.0)))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(
            runtime.loop, "MpcSolver", lambda mpc, settings: Recording(mpc, settings=UNTIMED)
        )
        controller, replay = emit(
            tmp_path_factory.mktemp("bound") / "controller",
            name="mpc-bound",
            law=law,
            pressure=pressure_loop(CAND, PLANT),
            plant=PLANT,
            step=step,
            compute_delay_ticks=1,
            seed=0,
            options=options,
            metrics={},
            mpc=_bound_mpc(law),
        )
    return controller, replay, np.array(records), step, options


@pytest.mark.slow
def test_mpc_replay_matches_jax_where_bounds_bind(bound_replay):
    """The DAQP MPC artifact in the runtime's lockstep loop reproduces the jax evaluation
    (jax interior point) within EQUIVALENCE_TOL = 1e-6 rad (measured 1.9e-7) on a run in
    which the alpha bound is active in 33 and the rate limit in 8 of 150 plans (measured)."""
    controller, replay, records, _, _ = bound_replay
    assert controller.solver == "daqp"
    assert replay.summary["balanced"] and replay.summary["mpc_fallbacks"] == 0
    assert records.shape[0] == replay.summary["mpc_solves"] == 150
    assert records[:, 1].sum() >= 3 and records[:, 2].sum() >= 10
    assert replay.max_abs_dbeta <= EQUIVALENCE_TOL  # emit gates it too


@pytest.mark.slow
def test_failed_solves_fall_back_to_the_lqg(bound_replay, monkeypatch):
    """DAQP cut at one iteration (time limit lifted): every tick with an active constraint
    falls back and is counted, the loop does not raise, and the run is the LQG's own (the
    MPC without active constraints is the LQG's state feedback)."""
    controller, _, _, step, options = bound_replay
    noise = noise_rows(0, int(round(options.duration * controller.inner_hz)))
    monkeypatch.setattr(
        runtime.loop,
        "MpcSolver",
        lambda mpc, settings: DaqpMpc(mpc, settings=DaqpSettings(1, 10.0)),
    )
    cols, summary = run_simulated(controller, PLANT, step, noise, options=options)
    lqg = dataclasses.replace(controller, kind="lqg", mpc=None, solver=None)
    cols_lqg, _ = run_simulated(lqg, PLANT, step, noise, options=options)
    assert summary["mpc_solves"] == 150 and summary["mpc_fallbacks"] >= 10
    np.testing.assert_allclose(cols["u"], cols_lqg["u"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(cols["beta_true"], cols_lqg["beta_true"], rtol=0, atol=1e-9)


def test_lockstep_lifts_the_solve_time_limit(bound_replay, monkeypatch):
    """A lockstep replay must not depend on machine load: the solver's 2 ms limit is
    lifted there (runtime.loop.LOCKSTEP_SOLVE_LIMIT_S); fallbacks are logged with status."""
    controller, _, _, step, options = bound_replay
    seen = []

    def recording(mpc, settings):
        seen.append(settings)
        return DaqpMpc(mpc, settings=settings)

    monkeypatch.setattr(runtime.loop, "MpcSolver", recording)
    noise = noise_rows(0, 40)
    run_simulated(
        controller, PLANT, step, noise, options=dataclasses.replace(options, duration=0.2)
    )
    assert seen[0].time_limit == runtime.loop.LOCKSTEP_SOLVE_LIMIT_S > 1.0


def test_emit_cli_solver_flag(tmp_path, capsys):
    """``synthesize emit --solver`` names the artifact's solvers and is refused for an
    LQG, before anything is designed or written."""
    from synthesis import cli
    from synthesis.commands import emit as emit_command

    assert emit_command.SOLVERS == artifact.SOLVERS
    out = tmp_path / "lqg"
    argv = ["emit", "--controller", "lqg-aware", "--out", str(out), "--solver", "osqp"]
    assert cli.main(argv) == 2
    assert "solver" in capsys.readouterr().err and not out.exists()
