"""The nonlinear MPC (issue 14): model against the plant's mechanics, agreement with the
linear MPC at small states and with IPOPT at a large angle, generated C against casadi,
the artifact's refusals and a lockstep run of an NMPC artifact.

One NMPC is built for the module (horizon 10, the linear MPC's data through
``synthesis.nmpc.candidate_config``: paper Q, R of Sec. V-B, +-3 bar of eq. (15), the
valve-capacity slew) and generated once (about 2 s of gcc).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from runtime import artifact
from runtime.control.mpc import DaqpMpc, DaqpSettings
from runtime.control.nmpc import NmpcSolver
from runtime.errors import ArtifactError, ConfigError
from runtime.loop import RunOptions
from runtime.physics.params import reference_params
from runtime.physics.plant import StepConfig
from synthesis import nmpc as N
from synthesis.candidates import outer_design, pressure_loop
from synthesis.cli import main
from synthesis.emit import EQUIVALENCE_TOL, emit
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
    nmpc = N.build(PLANT, N.candidate_config(PLANT, LAW, horizon=HORIZON))
    return nmpc, N.generate(nmpc)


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
    """The library through ctypes returns casadi's u0 to 1e-9 on 200 warm-started ticks."""
    nmpc, code = built
    path = tmp_path / "lib.so"
    path.write_bytes(code.library)
    solver = NmpcSolver(path, code.sha256, code.symbol, N.runtime_params(nmpc, time_limit=1.0))
    rng = np.random.default_rng(3)
    xs, us = None, None
    worst = 0.0
    x0 = np.zeros(6)
    for k in range(200):
        x0 = 0.9 * x0 + rng.standard_normal(6) * np.array([0.01, 0.02, 0.01, 0.02, 0.05, 0.05])
        u_c, ok, _ = solver.solve(x0, 0.0)
        assert ok
        if k == 0:
            xs, us = np.tile(x0, HORIZON + 1), np.zeros(HORIZON)
        else:  # the runtime's shift
            xs, us = np.concatenate([xs[6:], xs[-6:]]), np.concatenate([us[1:], us[-1:]])
        xs, us, _, u_py = nmpc.solve(x0, 0.0, xs, us)
        worst = max(worst, abs(u_c - u_py))
    assert worst <= 1e-9


@pytest.fixture(scope="module")
def emitted(built, tmp_path_factory):
    nmpc, code = built
    out = tmp_path_factory.mktemp("nmpc") / "controller"
    controller, replay = emit(
        out, name="nmpc", law=LAW, pressure=pressure_loop(CAND, PLANT), plant=PLANT,
        step=StepConfig(substeps=5, history=14), compute_delay_ticks=1, seed=0,
        options=RunOptions(duration=3.0, beta0=float(np.radians(5.0))), metrics={},
        nmpc=N.runtime_params(nmpc), nmpc_code=(code.source, code.library),
    )  # fmt: skip
    return out, controller, replay


def test_lockstep_nmpc_artifact_balances(emitted):
    """The artifact loads (kind nmpc), the runtime's lockstep run reproduces the jax
    closed loop (its NMPC through jax.pure_callback) to 1e-6 rad, and it balances from
    beta0 = 5 deg on the reference plant: no fallback, no trip, |beta| inside the
    supervisor's beta_max
    throughout (the uncalibrated dead band and friction keep a limit cycle: measured
    second-half max |beta| 14 deg, the linear DAQP MPC 10 deg on the same run)."""
    _, controller, replay = emitted
    assert controller.kind == "nmpc" and controller.nmpc is not None
    assert replay.max_abs_dbeta <= EQUIVALENCE_TOL  # the jax face runs the same library
    assert replay.summary["balanced"] and replay.summary["completed"]
    assert replay.summary["trip"] is None
    assert replay.summary["mpc_fallbacks"] == 0
    assert np.max(np.abs(replay.beta_numpy)) < controller.limits["beta_max"]


def _copy(emitted, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(emitted[0], out)
    return out


def test_tampered_library_is_refused(emitted, tmp_path):
    out = _copy(emitted, tmp_path)
    data = bytearray((out / artifact.NMPC_LIBRARY).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (out / artifact.NMPC_LIBRARY).write_bytes(bytes(data))
    with pytest.raises(ArtifactError) as info:
        artifact.load(out)
    assert info.value.key == "nmpc.sha256"


def test_missing_library_is_refused(emitted, tmp_path):
    out = _copy(emitted, tmp_path)
    (out / artifact.NMPC_LIBRARY).unlink()
    with pytest.raises(ArtifactError) as info:
        artifact.load(out)
    assert info.value.key == "nmpc.library"


def test_wrong_symbol_is_refused(emitted, tmp_path):
    """A library with a matching recorded hash but no nmpc_tick is refused, never armed."""
    out = _copy(emitted, tmp_path)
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
    ],
)
def test_bad_config_is_refused_naming_the_field(override, key):
    with pytest.raises(ConfigError) as info:
        N.candidate_config(PLANT, LAW, **override)
    assert info.value.key == key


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


@pytest.mark.slow
def test_study_nmpc_candidate_balances_20s_and_is_emitted(tmp_path, capsys):
    """Issue 14, item 2 and its test list: a study candidate ``design = "nmpc"`` runs in
    the jax closed loop (vmapped over the held-out runs, the generated C through
    jax.pure_callback), balances the nonlinear plant from beta0 = 5 deg for 20 s in every
    held-out run, and, ranked first, is what the study emits: an NMPC artifact whose
    lockstep replay matches the jax trace within 1e-6 rad."""
    studies = Path(__file__).resolve().parents[1] / "studies"
    shutil.copy(studies / "calibrated_plant.toml", tmp_path)
    (tmp_path / "study.toml").write_text(NMPC_STUDY)
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "study.toml"), "--out", str(out), "--quick", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    (first,) = summary["candidates"]
    assert first["qualified"] and first["balanced_runs"] == first["held_out_runs"] == 2
    assert first["metrics"]["fell_time_s"] >= 20.0 - 1 / 200  # the last tick: never fell
    print(summary["timings"])
    assert summary["chosen"] == "nmpc-aware"
    controller = artifact.load(out / "controller")
    assert (controller.name, controller.kind) == ("nmpc-aware", "nmpc")
    assert summary["replay_max_abs_dbeta_rad"] <= EQUIVALENCE_TOL


def test_design_cli_prints_the_nmpc_and_its_tick_times(capsys):
    """``synthesize design --controller nmpc --json``: the design (its terminal LQR is the
    DARE gain of the model's linearisation, recomputed here) and the solve-time figures
    of both faces, the generated C agreeing with casadi in Python within 1e-8 of u_max."""
    assert main(["design", "--controller", "nmpc", "--horizon", "5", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["horizon"] == 5 and s["library_sha256"] and s["c_source_chars"] > 0
    nmpc = N.build(PLANT, N.candidate_config(PLANT, LAW, horizon=5))
    np.testing.assert_allclose(s["K_terminal_lqr"], nmpc.K, rtol=1e-12)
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


def test_bench_nmpc_reports_the_issues_keys(capsys):
    """``synthesize bench nmpc --json`` (issue 14, item 4): both faces and the linear MPC
    timed on the same ticks, their agreement, the targets and verdicts from the numbers."""
    assert main(["bench", "nmpc", "--json", "--solves", "40", "--horizon", "5"]) == 0
    s = json.loads(capsys.readouterr().out)
    for key in ("nmpc_python_p50_us", "nmpc_python_p99_us", "nmpc_c_p50_us", "nmpc_c_p99_us",
                "mpc_daqp_p50_us", "mpc_daqp_p99_us", "max_input_error_rel"):  # fmt: skip
        assert isinstance(s[key], float), key
    assert s["targets_met"]["max_input_error_rel"] == (s["max_input_error_rel"] <= 1e-8)
    assert s["targets_met"]["nmpc_c_p99_us"] == (s["nmpc_c_p99_us"] <= 2000.0)
