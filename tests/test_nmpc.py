"""The nonlinear MPC (issue 14): model against the plant's mechanics, agreement with the
linear MPC at small states and with IPOPT at a large angle, generated C against casadi,
the daqp plugin against a tight reference, the cold start, failed ticks, bad configs, the
commands (design, bench), and (slow) a study with an NMPC candidate: 20 s balanced, the
artifact it emits, its lockstep replay and its refusals.

One NMPC is built for the module (horizon 10, the linear MPC's data through
``synthesis.nmpc.candidate_config``: paper Q, R of Sec. V-B, +-3 bar of eq. (15), the
valve-capacity slew) and generated once (about 2 s of gcc); the study runs once.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from runtime import artifact
from runtime.cli import main as deploy_main
from runtime.control.mpc import DaqpMpc, DaqpSettings
from runtime.control.nmpc import NmpcSolver, cold_plan, nmpc_step
from runtime.errors import ArtifactError, ConfigError
from runtime.physics.params import reference_params
from synthesis import nmpc as N
from synthesis.bench.nmpc import casadi_tick
from synthesis.candidates import outer_design
from synthesis.cli import main
from synthesis.emit import EQUIVALENCE_TOL
from synthesis.linearize import STATE_SCALE, arm_pendulum_rhs
from synthesis.mpc import design_mpc
from synthesis.study import Candidate

PLANT = reference_params()
CAND = Candidate(name="nmpc", design="mpc")
LAW = outer_design(CAND).law
HORIZON = 10
UNTIMED = 10.0  # s: the time limit lifted where a test asks for answers, not timing


@pytest.fixture(scope="module")
def built():
    """The NMPC and its library, as the design and bench commands build them (one build
    per process: synthesis.nmpc.for_candidate)."""
    return N.for_candidate(Candidate(name="nmpc", design="nmpc"), PLANT, LAW, horizon=HORIZON)


def _converged(nmpc, x0, u_prev=0.0, iterations=30):
    """The SQP iterated at a fixed state from a cold start: the converged plan's u0."""
    xs, us = np.tile(x0, HORIZON + 1), np.zeros(HORIZON)
    for _ in range(iterations):
        xs, us, _, u0 = nmpc.solve(x0, u_prev, xs, us)
    return u0


def test_model_matches_plant_mechanics_at_large_angles(built):
    """eq. (5)/(6) in casadi against runtime.physics.mechanics (via arm_pendulum_rhs) at
    beta up to 80 deg and fast arm motion, the Pade state at rest (q = p)."""
    nmpc, _ = built
    rng = np.random.default_rng(1)
    for beta in np.radians([30.0, 60.0, 80.0, -70.0]):
        s = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-6, 6), beta, rng.uniform(-5, 5)])
        p = rng.uniform(-2, 2)
        x = np.concatenate([s / STATE_SCALE, [p, p]])
        ours = np.asarray(N.continuous_rhs(PLANT, nmpc.config, x, 0.0)).ravel()[:4] * STATE_SCALE
        plant = np.asarray(arm_pendulum_rhs(PLANT, s, p * 1e5))
        np.testing.assert_allclose(ours, plant, rtol=1e-12, atol=1e-12)


def test_small_state_first_input_is_the_linear_mpcs(built):
    """Near upright, constraints inactive: the NMPC's u0 is the linear MPC's (DAQP) on the
    NMPC's own linearisation with the same weights and limits, to 1e-4 relative."""
    nmpc, _ = built
    c = nmpc.config
    a, b = N.linearization(PLANT, c)
    mpc = design_mpc(
        a, b, Q=c.Q, R=c.R, u_min=c.u_min, u_max=c.u_max, du_max=c.du_max,
        alpha_max=c.alpha_max, horizon=HORIZON, slack_linear=c.slack_linear,
        slack_quadratic=c.slack_quadratic,
    )  # fmt: skip
    linear = DaqpMpc(mpc, settings=DaqpSettings(time_limit=UNTIMED))
    rng = np.random.default_rng(2)
    for _ in range(5):
        x0 = 2e-4 * rng.standard_normal(6)
        u_lin, ok, _ = linear.solve(x0, 0.0)
        assert ok
        assert abs(_converged(nmpc, x0, iterations=4) - u_lin) <= 1e-4 * abs(u_lin)


def test_large_angle_input_differs_as_the_nonlinearity_demands(built):
    """At beta = 9 deg (inactive constraints) the converged NMPC matches IPOPT on the full
    NLP to 1e-6 and asks for less input than the linear law: gravity's sin(beta) < beta
    makes the pendulum fall slower than the linearisation predicts."""
    nmpc, _ = built
    x0 = np.array([0.0, 0.0, np.radians(9.0) / np.pi, 0.0, 0.0, 0.0])
    u_nl = _converged(nmpc, x0)
    u_ref = N.ipopt_reference(nmpc, x0, 0.0)[0]
    assert abs(u_nl - u_ref) <= 1e-6
    u_lin = -float((nmpc.K @ x0)[0])
    assert abs(u_nl) < abs(u_lin) - 1e-3 and np.sign(u_nl) == np.sign(u_lin)


def test_generated_c_equals_casadi(built, tmp_path):
    """The library through ctypes returns casadi's u0 to 1e-10 on 1,000 warm-started
    ticks (issue 14's test), both through the runtime's per-tick arithmetic (nmpc_step:
    shift, cold-start iterations, checks)."""
    nmpc, code = built
    path = tmp_path / "lib.so"
    path.write_bytes(code.library)
    params = N.runtime_params(nmpc, time_limit=1.0)
    solver = NmpcSolver(path, code.sha256, code.symbol, params)
    tick, plan = casadi_tick(nmpc), cold_plan(params)
    rng = np.random.default_rng(3)
    worst = 0.0
    x0 = np.zeros(6)
    for _ in range(1000):
        x0 = 0.9 * x0 + rng.standard_normal(6) * np.array([0.01, 0.02, 0.01, 0.02, 0.05, 0.05])
        u_c, ok, _ = solver.solve(x0, 0.0)
        u_py, ok_py, _, plan = nmpc_step(tick, params, x0, 0.0, plan)
        assert ok and ok_py
        worst = max(worst, abs(u_c - u_py))
    assert worst <= 1e-10


NMPC_STUDY = """
[study]
name = "nmpc-20s"
params = "calibrated_plant.toml"
duration = { value = 20.0, unit = "s" }
substeps = 2
pwm = "averaged"

[scenarios]
beta0 = { value = 5.0, unit = "deg" }
heldout_seeds = 2
train_draws = 0
heldout_draws = 0

[[candidate]]
name = "nmpc-aware"
design = "nmpc"

[selection]
require = { balanced_rate = [">=", 1.0] }
minimize = "alpha_p2p_deg"
baseline = "nmpc-aware"
"""


@pytest.fixture(scope="module")
def studied(tmp_path_factory):
    """``synthesize run --quick`` on a one-candidate study (an ``nmpc`` design, 20 s from
    beta0 = 5 deg, 2 held-out runs on the calibrated plant): (summary, artifact dir)."""
    root = tmp_path_factory.mktemp("nmpc-study")
    shutil.copy(Path(__file__).resolve().parents[1] / "studies" / "calibrated_plant.toml", root)
    (root / "study.toml").write_text(NMPC_STUDY)
    out = root / "out"
    assert main(["run", str(root / "study.toml"), "--out", str(out), "--quick"]) == 0
    return json.loads((out / "summary.json").read_text()), out / "controller"


@pytest.mark.slow
def test_study_nmpc_candidate_balances_20s_and_is_emitted(studied):
    """Issue 14, item 2 and its test list: a study candidate ``design = "nmpc"`` runs in
    the jax closed loop (vmapped over the held-out runs, the generated C through
    jax.pure_callback), balances the nonlinear plant from beta0 = 5 deg for 20 s in every
    held-out run, and, ranked first, is what the study emits: an NMPC artifact (kind
    nmpc) whose lockstep replay in the runtime loop (``deploy --lockstep``'s loop,
    ``synthesis.emit.replay``) matches the jax trace within 1e-6 rad."""
    summary, controller_dir = studied
    (first,) = summary["candidates"]
    assert first["qualified"] and first["balanced_runs"] == first["held_out_runs"] == 2
    assert first["metrics"]["fell_time_s"] >= 20.0 - 1 / 200  # the last tick: never fell
    assert summary["chosen"] == "nmpc-aware"
    controller = artifact.load(controller_dir)
    assert (controller.name, controller.kind) == ("nmpc-aware", "nmpc")
    assert controller.nmpc.params.startup_iterations == 3
    assert summary["replay_max_abs_dbeta_rad"] <= EQUIVALENCE_TOL


@pytest.mark.slow
def test_deploy_lockstep_runs_the_emitted_nmpc(studied, capsys):
    """``deploy ARTIFACT --lockstep`` on the study's NMPC artifact (the plant it records,
    the calibrated one; 2 s from 5 deg): every NMPC tick solved, none fell back to the
    LQG, no trip."""
    assert deploy_main([str(studied[1]), "--lockstep", "--duration", "2", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["completed"] and s["balanced"] and s["trip"] is None
    assert s["mpc_solves"] == 100 and s["mpc_fallbacks"] == 0


def _copy(studied, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(studied[1], out)
    return out


@pytest.mark.slow
def test_tampered_library_is_refused(studied, tmp_path):
    out = _copy(studied, tmp_path)
    data = bytearray((out / artifact.NMPC_LIBRARY).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (out / artifact.NMPC_LIBRARY).write_bytes(bytes(data))
    with pytest.raises(ArtifactError) as info:
        artifact.load(out)
    assert info.value.key == "nmpc.sha256"


@pytest.mark.slow
def test_missing_library_is_refused(studied, tmp_path):
    out = _copy(studied, tmp_path)
    (out / artifact.NMPC_LIBRARY).unlink()
    with pytest.raises(ArtifactError) as info:
        artifact.load(out)
    assert info.value.key == "nmpc.library"


@pytest.mark.slow
def test_wrong_symbol_is_refused(studied, tmp_path):
    """A library with a matching recorded hash but no nmpc_tick is refused, never armed."""
    out = _copy(studied, tmp_path)
    src = tmp_path / "other.c"
    src.write_text("int other_tick(void) { return 0; }\n")
    lib = out / artifact.NMPC_LIBRARY
    subprocess.run(["gcc", "-shared", "-fPIC", str(src), "-o", str(lib)], check=True)
    doc = json.loads((out / "controller.json").read_text())
    doc["nmpc"]["sha256"] = hashlib.sha256(lib.read_bytes()).hexdigest()
    (out / "controller.json").write_text(json.dumps(doc))
    with pytest.raises(ArtifactError) as info:
        artifact.load(out)
    assert info.value.key == "nmpc.symbol"


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ({"horizon": 0}, "nmpc.horizon"),
        ({"Q": -np.eye(6)}, "nmpc.Q"),
        ({"dt": 0.0225}, "nmpc.dt"),
        ({"u_min": 1.0, "u_max": 0.5}, "nmpc.u_min"),
        ({"du_max": 0.0}, "nmpc.du_max"),
        ({"u_min": 0.5}, "nmpc.u_min"),  # no feasible trim: the range excludes u = 0
        ({"R": np.zeros((1, 1))}, "nmpc.R"),
        ({"alpha_max": 0.0}, "nmpc.alpha_max"),
        ({"startup_iterations": 0}, "nmpc.startup_iterations"),
    ],
)
def test_bad_config_is_refused_naming_the_field(override, key):
    with pytest.raises(ConfigError) as info:
        N.candidate_config(PLANT, LAW, **override)
    assert info.value.key == key


def test_design_cli_prints_the_nmpc_and_its_tick_times(built, capsys):
    """``synthesize design --controller nmpc --json``: the design (its terminal LQR is the
    DARE gain of the model's linearisation, recomputed here) and the solve-time figures
    of both faces, the generated C agreeing with casadi in Python within 1e-8 of u_max."""
    assert main(["design", "--controller", "nmpc", "--horizon", str(HORIZON), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["horizon"] == HORIZON and s["library_sha256"] and s["c_source_chars"] > 0
    a, b = N.linearization(PLANT, built[0].config)  # the DARE gain, recomputed
    c = built[0].config
    p = scipy.linalg.solve_discrete_are(a, b, c.Q, c.R)
    k = np.linalg.solve(c.R + b.T @ p @ b, b.T @ p @ a)
    np.testing.assert_allclose(s["K_terminal_lqr"], k, rtol=1e-10)
    t = s["timing"]
    assert t["nmpc_c_failures"] == 0 and t["compared_ticks"] == t["solves"]
    assert t["max_input_error_rel"] <= 1e-8
    for face in ("nmpc_c", "nmpc_python", "mpc_daqp"):
        assert 0 < t[f"{face}_p50_us"] <= t[f"{face}_p99_us"]


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["design", "--controller", "nmpc", "--rate", "25"], "--rate"),
        (["design", "--controller", "nmpc", "--model", "ours"], "--model"),
        (["design", "--controller", "lqg-aware", "--horizon", "5"], "--horizon"),
    ],
)
def test_design_cli_refuses_flags_of_the_other_designs(argv, flag, capsys):
    assert main(argv) == 2
    assert flag in capsys.readouterr().err


def test_bench_nmpc_reports_the_issues_keys(built, capsys):
    """``synthesize bench nmpc --json`` (issue 14, item 4): both faces and the linear MPC
    timed on the same ticks, their agreement, the targets and verdicts from the numbers."""
    assert main(["bench", "nmpc", "--json", "--solves", "40", "--horizon", str(HORIZON)]) == 0
    s = json.loads(capsys.readouterr().out)
    for key in ("nmpc_python_p50_us", "nmpc_python_p99_us", "nmpc_c_p50_us", "nmpc_c_p99_us",
                "mpc_daqp_p50_us", "mpc_daqp_p99_us", "max_input_error_rel"):  # fmt: skip
        assert isinstance(s[key], float), key
    assert s["targets_met"]["max_input_error_rel"] == (s["max_input_error_rel"] <= 1e-8)
    assert s["targets_met"]["nmpc_c_p99_us"] == (s["nmpc_c_p99_us"] <= 2000.0)


def _tight_reference(h, g, a, lba, uba, lbx, ubx):
    """The QP min 1/2 z'Hz + g'z, lba <= Az <= uba, lbx <= z <= ubx (infinite bounds
    dropped) by CLARABEL at 1e-12. Returns (z, number of constraints active at z)."""
    import cvxpy as cp

    z = cp.Variable(g.size)
    rows = np.vstack([a, np.eye(g.size)])
    lo, hi = np.concatenate([lba, lbx]), np.concatenate([uba, ubx])
    fin_lo, fin_hi = np.isfinite(lo), np.isfinite(hi)
    problem = cp.Problem(
        cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(0.5 * (h + h.T))) + g @ z),
        [rows[fin_lo] @ z >= lo[fin_lo], rows[fin_hi] @ z <= hi[fin_hi]],
    )
    problem.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    assert problem.status == "optimal"
    value = rows @ z.value
    active = np.sum(np.abs(value - lo) < 1e-7) + np.sum(np.abs(value - hi) < 1e-7)
    return z.value, int(active)


def test_daqp_plugin_matches_a_tight_reference(built):
    """Issue 14: every QP plugin checked against a tight reference before it is trusted.
    The tick's condensed QP (synthesis.nmpc.qp_data) at 60 random states, previous inputs
    and perturbed guesses, every one with constraints active, solved by casadi's daqp
    plugin and by CLARABEL at 1e-12 (infinite bounds dropped): DAQP's point is feasible
    to 1e-9 and its objective within 1e-9 (relative) of the reference's, lower on most
    states; the inputs agree within 1e-7 of u_max (measured 6e-8 where DAQP's objective
    is the lower: the reference's own inexactness)."""
    nmpc, _ = built
    data, daqp = N.qp_data(nmpc), N.qp_solver(nmpc.config)
    names = ["h", "g", "a", "lba", "uba", "lbx", "ubx"]
    rng = np.random.default_rng(5)
    spread = np.array([0.1, 0.1, 0.08, 0.1, 1.0, 1.0])
    worst, active = 0.0, []
    for _ in range(60):
        x0, u_prev = spread * rng.standard_normal(6), rng.uniform(-3.0, 3.0)
        xs = np.tile(x0, HORIZON + 1) + 0.01 * rng.standard_normal(6 * (HORIZON + 1))
        us = rng.uniform(-3.0, 3.0, HORIZON)
        h, g, a, lba, uba, lbx, ubx = (np.asarray(v) for v in data(x0, u_prev, xs, us))
        g, lba, uba, lbx, ubx = (v.ravel() for v in (g, lba, uba, lbx, ubx))
        qp = (h, g, a, lba, uba, lbx, ubx)
        z = np.asarray(daqp(**dict(zip(names, qp, strict=True)))["x"]).ravel()
        assert daqp.stats()["success"]
        ref, n_active = _tight_reference(*qp)
        violation = np.concatenate([lba - a @ z, a @ z - uba, lbx - z, z - ubx])
        assert np.max(violation) <= 1e-9  # measured 6e-12
        f_daqp, f_ref = 0.5 * z @ h @ z + g @ z, 0.5 * ref @ h @ ref + g @ ref
        assert f_daqp <= f_ref + 1e-9 * (1.0 + abs(f_ref))  # measured 6e-11 relative
        worst = max(worst, float(np.max(np.abs(z[:HORIZON] - ref[:HORIZON]))) / 3.0)
        active.append(n_active)
    assert min(active) > 0
    assert worst <= 1e-7, worst


def test_cold_start_iterations_approach_the_converged_input(built):
    """The start-up globalisation: on a cold start (first tick, after a failure) the
    default 3 SQP steps bring u0 within a fifth of the single RTI step's distance to the
    converged plan's u0 at beta = 10 and 18 deg (measured 0.12 and 0.09 of it)."""
    nmpc, _ = built
    tick = casadi_tick(nmpc)
    for beta in (10.0, 18.0):
        x0 = np.array([0.0, 0.0, np.radians(beta) / np.pi, 0.0, 0.0, 0.0])
        converged = _converged(nmpc, x0, iterations=40)
        params = N.runtime_params(nmpc)
        assert params.startup_iterations == 3
        rti = replace(params, startup_iterations=1)
        u_rti = nmpc_step(tick, rti, x0, 0.0, cold_plan(rti))[0]
        u_start = nmpc_step(tick, params, x0, 0.0, cold_plan(params))[0]
        assert abs(u_start - converged) <= 0.2 * abs(u_rti - converged)


@pytest.mark.parametrize(
    ("tick", "status"),
    [
        (lambda x0, u, xs, us: (1, xs, us, 0.0), "return code 1"),
        (lambda x0, u, xs, us: (0, xs, us + np.nan, np.nan), "infeasible plan"),
        (lambda x0, u, xs, us: (0, xs, us + 5.0, 5.0), "infeasible plan"),
    ],
)
def test_a_failed_tick_is_a_fallback_not_an_exception(built, tick, status):
    """A solver failure (nonzero return code), a NaN plan or one outside the bounds is a
    failed tick (u0 NaN, ok False: mpc_law applies the LQG's input and the loop counts
    it) and resets the warm start; so is a non-finite state."""
    params = N.runtime_params(built[0])
    warm = cold_plan(params)._replace(warm=True)
    u0, ok, got, plan = nmpc_step(tick, params, np.zeros(6), 0.0, warm)
    assert np.isnan(u0) and not ok and got.startswith(status) and not plan.warm
    u0, ok, got, _ = nmpc_step(tick, params, np.full(6, np.nan), 0.0, warm)
    assert np.isnan(u0) and not ok and got == "non-finite state"


@pytest.mark.slow
@pytest.mark.parametrize("value", [0, 11, "3", 2.5, True])
def test_bad_startup_iterations_in_the_artifact_is_refused(studied, tmp_path, value):
    out = _copy(studied, tmp_path)
    doc = json.loads((out / "controller.json").read_text())
    doc["nmpc"]["startup_iterations"] = value
    (out / "controller.json").write_text(json.dumps(doc))
    with pytest.raises(ArtifactError) as info:
        artifact.load(out)
    assert info.value.key == "nmpc.startup_iterations"
