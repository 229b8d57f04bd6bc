"""Studies: validation before simulation, the differentiable Riccati solver, `synthesize run`."""

import json
import shutil
from pathlib import Path

import control
import jax.numpy as jnp
import numpy as np
import pytest

from runtime import artifact
from runtime.tables import read_parquet
from synthesis.cli import main
from synthesis.lqg import design
from synthesis.study import EMITTABLE, load_study
from synthesis.tune import dlqr_gain

PAPER = Path(__file__).resolve().parents[1] / "studies" / "paper.toml"


def edited_study(tmp_path, old, new):
    """A copy of the paper study (and the plant file it names) with one edit."""
    text = PAPER.read_text()
    assert old in text, old
    shutil.copy(PAPER.parent / "calibrated_plant.toml", tmp_path)
    path = tmp_path / "study.toml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ('design = "lqg-paper"', 'design = "pid"', "candidate[0].design"),
        ('minimize = "alpha_p2p_deg"', 'minimize = "happiness"', "selection.minimize"),
        ('"arm.k" = { from', '"arm.kk" = { from', "scenarios.uncertainty.arm.kk"),
        ('"arm.delay" = { from = "ci95", relative = 0.5 }',
         '"arm.delay" = { from = "ci95", relative = 0.5, unit = "ms" }',
         "scenarios.uncertainty.arm.delay.relative"),
        ('"valve.a0" = { from = "ci95"', '"valve.a0" = { from = "prior"',
         "scenarios.uncertainty.valve.a0.from"),
        ('minimize = "alpha_p2p_deg"', 'minimize = "alpha_p2p_deg_q900"', "selection.minimize"),
        ('unit = "g/s"', 'unit = "l"', "selection.air_budget.unit"),
        ("jitter_bar = [0.0, 0.02, 0.04, 0.08]", "jitter_bar = []", "sweep[0].jitter_bar"),
        ('base = "aware-lqg"', 'base = "nobody"', "sweep[0].base"),
        ('baseline = "paper-lqg-jitter"', 'baseline = "ghost"', "selection.baseline"),
        ("require = { balanced_rate", "require = { joy", "selection.require.joy"),
    ],
)  # fmt: skip
def test_bad_study_exits_2_before_any_simulation(tmp_path, capsys, old, new, key):
    out = tmp_path / "out"
    assert main(["run", str(edited_study(tmp_path, old, new)), "--out", str(out)]) == 2
    assert key in capsys.readouterr().err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibrated_plant.toml", "study.toml"]


@pytest.mark.parametrize("name", ["lqg-paper", "lqg-aware"])
def test_jax_riccati_gain_matches_python_control(name):
    """The doubling DARE solver used in tuning against control.dlqr, to 1e-8."""
    result = design(name)
    law = result.law
    n = law.A_d.shape[0]
    q = np.diag([20.0, 0.5, 100.0, 0.5] + ([0.1] + [0.0] * (n - 5) if n > 4 else [])) * law.dt
    r = np.array([[10.0]]) * law.dt
    k_ref, _, _ = control.dlqr(law.A_d, law.B_d, q, r)
    k = np.asarray(
        dlqr_gain(jnp.asarray(law.A_d), jnp.asarray(law.B_d), jnp.asarray(q), jnp.asarray(r))
    )
    assert np.max(np.abs(k - k_ref)) <= 1e-8 * np.max(np.abs(k_ref))
    assert np.max(np.abs(k - law.K)) <= 1e-8 * np.max(np.abs(k_ref))


@pytest.mark.slow
def test_quick_study_runs_end_to_end(tmp_path, capsys):
    """The quick paper study chooses the best qualified LQG, emits it and says so."""
    out = tmp_path / "out"
    code = main(["run", str(PAPER), "--out", str(out), "--quick", "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0
    names = [c["name"] for c in summary["candidates"]]
    assert "paper-lqg-jitter" in names and len(names) == len(set(names))
    for name in ("report.html", "metrics.parquet", "traces.png", "pareto.png", "bode.png"):
        assert (out / name).is_file(), name
    assert "data:image/png;base64," in (out / "report.html").read_text()  # self-contained
    table = read_parquet(out / "metrics.parquet")
    assert set(table["set"]) == {"heldout"}  # --quick ranks on held-out runs only
    assert set(table["stat"]) == {"run", "mean", "q90"}
    # chosen: the first qualified candidate, in rank order, that the artifact can hold
    designs = {c.name: c.design for c in load_study(PAPER, quick=True).candidates}
    qualified = [c for c in summary["candidates"] if c["qualified"]]
    chosen = next(c for c in qualified if designs[c["name"]] in EMITTABLE)
    assert summary["chosen"] == chosen["name"]
    # the requirement is balanced_rate >= 1: the chosen balanced in every held-out run
    assert chosen["balanced_runs"] == chosen["held_out_runs"] == 2
    assert summary["bar"]["chosen_balanced_runs"] == 2
    assert summary["bar"]["verdict"].startswith(
        "the chosen controller balances in 2 of 2 held-out runs (100%) vs the baseline's "
    )
    controller = artifact.load(out / "controller")
    assert controller.name == chosen["name"]
    assert controller.meta["metrics"] == chosen["metrics"]  # its own, not the first-ranked's
    assert summary["replay_max_abs_dbeta_rad"] <= 1e-6
    assert {**json.loads((out / "summary.json").read_text()), "out": str(out)} == summary


MPC_FIRST = """
[study]
name = "mpc-first"
params = "calibrated_plant.toml"
duration = { value = 4.0, unit = "s" }
substeps = 5
pwm = "averaged"
seed = 0

[scenarios]
beta0 = { value = 5.0, unit = "deg" }
disturbance_times = { value = [2.0], unit = "s" }
kick = { value = 30.0, unit = "deg/s" }
train_seeds = 1
heldout_seeds = 2
train_draws = 0
heldout_draws = 0

[[candidate]]
name = "paper-lqg-jitter"
design = "lqg-paper"
jitter = { value = 0.04, unit = "bar" }

[[candidate]]
name = "mpc-aware"
design = "mpc"

[selection]
require = { balanced_rate = [">=", 1.0] }
minimize = "alpha_p2p_deg"
baseline = "paper-lqg-jitter"
"""


@pytest.mark.slow
def test_a_first_ranked_mpc_is_emitted(tmp_path, capsys):
    """Issue 13, item 4: when an MPC ranks first it is what the study emits (an MPC
    artifact on DAQP), replayed through the runtime loop within 1e-6 rad (measured 1e-10);
    the baseline falls here, so the MPC is the only qualified candidate."""
    shutil.copy(PAPER.parent / "calibrated_plant.toml", tmp_path)
    (tmp_path / "study.toml").write_text(MPC_FIRST)
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "study.toml"), "--out", str(out), "--quick", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert [c["name"] for c in summary["candidates"] if c["qualified"]] == ["mpc-aware"]
    assert summary["chosen"] == "mpc-aware"
    controller = artifact.load(out / "controller")
    assert (controller.name, controller.kind, controller.solver) == ("mpc-aware", "mpc", "daqp")
    assert summary["replay_max_abs_dbeta_rad"] <= 1e-6
    assert "Ranked first" not in (out / "report.html").read_text()
