"""Figure studies (``[study] kind = "figure"``): each study file of the paper's figures and
sweeps runs with ``--quick`` through ``synthesize run`` and writes its Parquet, JSON and
PNG; the numbers that must hold are asserted on the summaries; bad ``[figure]`` settings
exit 2 naming the key before anything is computed or written.

The quick modes keep the physics of the full studies (resolved PWM, 10 sub-steps) and
shrink grids, seeds and run lengths, so their numbers are noisier than the full runs
reported in docs/studies.md.
"""

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from runtime.outdir import MANIFEST
from runtime.tables import read_parquet
from synthesis.cli import main

STUDIES = Path(__file__).resolve().parents[1] / "studies"
REFERENCE_K, REFERENCE_OMEGA0 = 1.86, 22.36  # rad/bar, rad/s (paper eq. (4), reference plant)


def run_quick(name: str, out: Path) -> dict:
    """``synthesize run studies/NAME.toml --out OUT --quick --json``; returns the summary."""
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = main(["run", str(STUDIES / f"{name}.toml"), "--out", str(out), "--quick", "--json"])
    assert code == 0
    summary = json.loads(buffer.getvalue())
    assert sorted(p.name for p in out.iterdir()) == [
        MANIFEST,
        *(f"{name}.{e}" for e in ("json", "parquet", "png")),
    ]
    assert (out / f"{name}.png").stat().st_size > 20_000
    assert json.loads((out / f"{name}.json").read_text())["compute_s"] == summary["compute_s"]
    return summary


def test_fig4_valve_model_is_identified(tmp_path):
    """Fig. 4: C and b within 5 %, the dead band line within 0.01 duty of the plant's."""
    summary = run_quick("fig4", tmp_path / "fig4")
    assert abs(summary["errors"]["C_rel"]) < 0.05
    assert abs(summary["errors"]["b_rel"]) < 0.05
    assert summary["errors"]["line_max"] < 0.01
    columns = read_parquet(tmp_path / "fig4" / "fig4.parquet")
    assert np.all(columns["mdot_model"][columns["dc"] < summary["a0"]] == 0.0)  # dead band


@pytest.mark.slow
def test_fig6_arm_fit_is_near_the_reference(tmp_path):
    """Fig. 6: k and omega0 of eq. (4) within 5 % of the reference plant's; low crest factor."""
    summary = run_quick("fig6", tmp_path / "fig6")
    assert summary["k"] == pytest.approx(REFERENCE_K, rel=0.05)
    assert summary["omega0"] == pytest.approx(REFERENCE_OMEGA0, rel=0.05)
    assert 0.2 < summary["delta"] < 0.7 and 0.0 <= summary["T"] < 0.02
    assert summary["crest_factor"] < 1.8
    assert read_parquet(tmp_path / "fig6" / "fig6.parquet")["f_hz"].size == summary["lines"]


@pytest.mark.slow
def test_fig8_dead_band_error_and_bypass(tmp_path):
    """Fig. 8 on the reference plant: without bypass every step stays short by > 0.02 bar
    (dead band, Sec. IV-A); the bypass shrinks the error at 0.1-0.3 bar."""
    summary = run_quick("fig8", tmp_path / "fig8")
    assert np.all(np.asarray(summary["error_off_bar"]) < -0.02)
    low = summary["mean_abs_error_low_bar"]
    assert low["on"] < 0.5 * low["off"]
    assert summary["air_g"]["on"] > summary["air_g"]["off"]


@pytest.mark.slow
def test_bypass_sweep_has_an_optimum_and_costs_air(tmp_path):
    """An open throttle beats the closed one at low pressure; air grows with C_bypass. With
    eq. (14) tuned by hand at 0.2 bar (the paper's reading, Sec. V-A) the bypass helps at
    low pressure and hurts at high pressure, where eq. (14) underestimates the leak."""
    summary = run_quick("bypass_sweep", tmp_path / "bp")
    c = read_parquet(tmp_path / "bp" / "bypass_sweep.parquet")
    assert c["c_bypass_lsbar"][0] == 0.0
    assert np.min(c["abs_error_low_bar"][1:]) < c["abs_error_low_bar"][0]
    assert np.all(np.diff(c["air_g"]) > 0.0)
    assert 0.5 < summary["tuning_factor"] < 1.0  # subsonic throttle at 0.2 bar
    assert c["abs_error_low_bar_tuned"][-1] < 0.5 * c["abs_error_low_bar"][0]
    assert c["abs_error_high_bar_tuned"][-1] > c["abs_error_high_bar"][0]


@pytest.mark.slow
def test_fig9_aware_lqg_balances_and_paper_lqg_falls(tmp_path):
    """Fig. 9 scenario (kicks at 2, 4.7, 8 s): the pressure-aware LQG balances with and
    without jitter on both plants; the paper's LQG (instantaneous inner loop assumed)
    falls with the 20 ms inner loop (PLANT.md finding 2)."""
    summary = run_quick("fig9", tmp_path / "fig9")
    for plant in summary["plants"].values():
        c = plant["candidates"]
        assert c["aware-lqg"]["balanced"] and c["aware-lqg-jitter"]["balanced"]
        assert c["paper-lqg"]["balanced_rate"] == 0.0
        assert c["aware-lqg"]["alpha_p2p_deg_mean"] > 0.0


@pytest.mark.slow
def test_jitter_sweep_grid_and_timing(tmp_path):
    """Every cell is computed (one vmapped chunk), the aware LQG balances without jitter."""
    summary = run_quick("jitter_sweep", tmp_path / "js")
    c = read_parquet(tmp_path / "js" / "jitter_sweep.parquet")
    assert c["jitter_bar"].size == summary["grid"][0] * summary["grid"][1] == 9
    assert summary["no_jitter"][0]["balanced_rate"] == 1.0
    assert np.isfinite(summary["no_jitter"][0]["alpha_p2p_deg"])
    assert summary["timing"]["calls"] == 1 and summary["timing"]["runs"] == 14  # 7 settings x 2


@pytest.mark.slow
def test_calibration_paper_lqg_falls_at_20ms_and_a_best_set_exists(tmp_path):
    """Part A: at tau_p = 20 ms the paper LQG is linearly unstable and falls; part B finds a
    balancing set for the aware LQG."""
    summary = run_quick("calibration", tmp_path / "cal")
    slow = [r for r in summary["paper_lqg"] if r["tau_p"] == pytest.approx(0.02)]
    assert slow and all(r["linear_radius"] > 1.0 and r["balanced_0"] == 0.0 for r in slow)
    limits = {
        round(1e3 * r["total_delay"]): r["max_stable_tau_p"]
        for r in summary["paper_lqg_linear_stability"]
    }
    assert limits[0] == pytest.approx(0.0118, abs=2e-4)  # stable only below 11.8 ms without delay
    assert limits[11] is None  # 11 ms of delay: unstable for any tau_p
    best = summary["aware_best"]
    assert best is not None and best["balanced_0"] == best["balanced_j"] == 1.0
    assert np.isfinite(best["refined_score"])


@pytest.mark.parametrize(
    ("name", "old", "new", "key"),
    [
        ("fig4", "noise = true", "noise = 1", "figure.noise"),
        ("fig6", 'friction = "reference"', 'friction = "sticky"', "figure.friction"),
        ("fig8", "step_bar = 0.1", "step_bar = -0.1", "figure.step_bar"),
        ("fig8", 'params = "reference"', 'params = "nowhere.toml"', "figure.params"),
        (
            "bypass_sweep",
            "c_bypass_lsbar = [0.0,",
            "c_bypass_lsbar = [-1.0,",
            "figure.c_bypass_lsbar",
        ),
        ("fig9", 'candidates = ["paper-lqg"', 'candidates = ["nobody"', "figure.candidates"),
        ("jitter_sweep", "seeds = 8", "seeds = 0", "figure.seeds"),
        ("jitter_sweep", "chunk = 240", "chunk = 240\ncolour = 1", "figure.colour"),
        (
            "calibration",
            "aware_dead_band = [[0.04, 15.0],",
            "aware_dead_band = [[0.04],",
            "figure.aware_dead_band",
        ),
        ("fig89_fit", '"valve.C" = { unit = "l/(s*bar)"', '"valve.C" = { unit = "psi"', "valve.C"),
        ("fig89_fit", "min_error_bar = 0.01", "min_error_bar = -0.01", "figure.min_error_bar"),
        (
            "calibration",
            "paper_compute_delay_ticks = [0, 1]",
            "paper_compute_delay_ticks = [0.5]",
            "figure.paper_compute_delay_ticks",
        ),
    ],
)
def test_bad_figure_settings_exit_2_naming_the_key(tmp_path, capsys, name, old, new, key):
    text = (STUDIES / f"{name}.toml").read_text()
    assert old in text, old
    study = tmp_path / f"{name}.toml"
    study.write_text(text.replace(old, new, 1))
    out = tmp_path / "out"
    assert main(["run", str(study), "--out", str(out), "--quick"]) == 2
    assert key in capsys.readouterr().err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{name}.toml"]
