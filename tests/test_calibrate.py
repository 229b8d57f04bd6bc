"""``synthesize calibrate``: experiments -> plant file with 95 % intervals (issue 12).

The hidden plant tests/data/hidden_plant.toml only generates data (``--simulate``); the
calibration sees the data files alone. Targets of issue 12: k and omega0 within 3 %,
delay within 1 ms, the dead band line within 0.005 duty, Fc within 20 %; intervals that
cover the truth (measured over 20 seeds in the README; a few seeds here).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from loopcheck import check_loop

from runtime.errors import ConfigError
from runtime.physics.params import ci95_of, load_params, params_from_mapping
from runtime.units import BAR
from synthesis import identify as ident
from synthesis.calibrate.plantfile import prior_mapping
from synthesis.calibrate.valve import calibrate_valve
from synthesis.cli import main

HIDDEN = Path(__file__).parent / "data" / "hidden_plant.toml"
ARTIFACT = Path(__file__).parent / "data" / "lqg-aware-artifact"
REPO = Path(__file__).resolve().parents[1]


def run_cli(argv, capsys) -> tuple[int, str, str]:
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# ----------------------------------------------------------------------------- ci95


def test_ci95_entry_is_validated_kept_and_read_back():
    data = prior_mapping(None)
    data["arm"]["k"] = {"value": 1.8, "unit": "rad/bar", "source": "test", "ci95": [1.7, 1.9]}
    plant = params_from_mapping(data)
    lo, hi = ci95_of(plant)["arm.k"]
    assert (lo, hi) == pytest.approx((1.7e-5, 1.9e-5))
    assert dict(plant.provenance)["arm.k"] == "test"
    for bad in ([1.81, 1.9], [1.7], [1.7, math.inf], ["a", 2.0], 1.7):
        data["arm"]["k"]["ci95"] = bad
        with pytest.raises(ConfigError) as exc:
            params_from_mapping(data)
        assert exc.value.key == "arm.k.ci95"


def test_hidden_plant_differs_from_both_shipped_sets():
    hidden = load_params(HIDDEN)
    for other in (load_params(None), load_params(REPO / "studies" / "calibrated_plant.toml")):
        for key in ("valve.a0", "valve.a1", "friction.Fc", "friction.Fs", "arm.delay"):
            assert hidden.as_dict()[key] != other.as_dict()[key], key
        for key in ("valve.C", "bladder.V0"):
            assert hidden.as_dict()[key] != other.as_dict()[key], key


# ----------------------------------------------------------------------------- valve


def test_valve_intervals_cover_the_truth_over_seeds(tmp_path):
    """C and b (Gauss-Newton) and the dead band (set membership) over 10 noise seeds."""
    hidden, prior = load_params(HIDDEN), load_params(None)
    truth = hidden.as_dict()
    covered = {k: 0 for k in ("valve.C", "valve.b", "valve.a0", "valve.a1")}
    for seed in range(10):
        path = tmp_path / f"valve_{seed}.csv"
        ident.write_csv(path, ident.simulate_valve_experiment(hidden, seed=seed).columns())
        cal = calibrate_valve(path, prior)
        assert ident.valve_errors(cal.fit, hidden)["line_max"] < 0.005
        for e in cal.estimates:
            covered[e.key] += e.ci[0] <= truth[e.key] <= e.ci[1]
    assert all(n >= 8 for n in covered.values()), covered


@pytest.mark.slow
def test_step_intervals_cover_the_truth_over_seeds(tmp_path):
    """V0 and the bypass C (Gauss-Newton, C interval propagated) over 3 noise seeds of the
    quick staircase; the valve is the prior's own (exact) so only the steps' noise counts."""
    from synthesis.calibrate.experiments import StepSettings, simulate_steps
    from synthesis.calibrate.steps import calibrate_steps

    hidden, prior = load_params(HIDDEN), load_params(None)
    robot = hidden.replace(**{f"valve.{k}": getattr(prior.valve, k) for k in ("C", "a0", "a1")})
    truth = robot.as_dict()
    covered = {"bladder.V0": 0, "bypass.C": 0}
    for seed in range(3):
        path = tmp_path / f"steps_{seed}.csv"
        data = simulate_steps(robot, prior, StepSettings(hold_s=0.5), seed=seed)
        ident.write_csv(path, data.columns())
        for e in calibrate_steps(path, prior, {}).estimates:
            if e.key in covered:
                assert e.value == pytest.approx(truth[e.key], rel=0.01)
                covered[e.key] += e.ci[0] <= truth[e.key] <= e.ci[1]
    assert all(n >= 2 for n in covered.values()), covered


# ----------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    """The whole quick loop once, the robot running the stored artifact: ``calibrate
    --simulate hidden --quick --artifact ARTIFACT --json``: (out dir, JSON summary)."""
    out = tmp_path_factory.mktemp("cal") / "out"
    argv = ["calibrate", "--simulate", str(HIDDEN), "--quick", "--artifact", str(ARTIFACT)]
    stdout = io.StringIO()  # --json captured without capsys (a module-scope fixture)
    with contextlib.redirect_stdout(stdout):
        code = main([*argv, "--json", "--out", str(out)])
    assert code == 0
    return out, json.loads(stdout.getvalue())


@pytest.fixture(scope="module")
def simulated(loop):
    """The loop's output directory (its data, plant file and report)."""
    return loop[0]


@pytest.mark.slow
def test_simulate_closes_the_loop_from_the_running_artifact(loop):
    """The experiments and the artifact's balancing log calibrate the plant, the main study
    runs once on it (the artifact's own prediction is not re-run) and its controller,
    deployed on the hidden plant, meets issue 12's loop targets (``loopcheck``)."""
    out, summary = loop
    assert summary["default_artifact_predicted_alpha_p2p_deg"] is None
    assert summary["default_artifact"] == str(ARTIFACT)
    check_loop(summary, out, HIDDEN)


@pytest.mark.slow
def test_simulate_meets_the_targets(simulated, capsys):
    """The calibrated file from all four sources (the log's estimates over the others')."""
    out = simulated
    plant = load_params(out / "plant.toml")
    hidden = load_params(HIDDEN)
    h = hidden.as_dict()
    p = plant.as_dict()
    assert p["arm.k"] == pytest.approx(h["arm.k"], rel=0.03)
    assert p["arm.omega0"] == pytest.approx(h["arm.omega0"], rel=0.03)
    assert abs(p["arm.delay"] - h["arm.delay"]) < 1e-3
    assert p["friction.Fc"] == pytest.approx(h["friction.Fc"], rel=0.2)
    data = ident.read_valve_csv(out / "data" / "valve.csv")
    m = ident.iso6358_standard(data.p_up, data.p_down, h["valve.C"], h["valve.b"], hidden.gas)
    line = (p["valve.a0"] - h["valve.a0"]) + (p["valve.a1"] - h["valve.a1"]) * m
    assert np.max(np.abs(line)) < 0.005
    assert p["bladder.V0"] == pytest.approx(h["bladder.V0"], rel=0.03)
    assert p["bypass.C"] == pytest.approx(h["bypass.C"], rel=0.05)
    intervals = ci95_of(plant)
    covered = [lo <= h[k] <= hi for k, (lo, hi) in intervals.items()]
    assert len(intervals) == 16 and sum(covered) >= 14, intervals  # 15 + the latency (log)
    assert "friction.Fs" not in intervals  # derived from the prior ratio: no interval
    prov = dict(plant.provenance)
    assert prov["arm.k"].startswith("identified from arm.csv by")
    assert prov["sensors.mocap_latency"].startswith("identified from balancing.mcap by")
    assert prov["pendulum.J2"] == "prior (reference plant): not identified by the given data"
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 4 and "bladder.V0" in page
    for kind in ("valve", "arm", "steps", "log"):
        assert (out / f"{kind}_fit.png").stat().st_size > 10_000


def test_calibrate_from_files_and_json(simulated, tmp_path, capsys):
    """The written data calibrate again from files (valve and steps only): the arm keys
    stay at the prior, and --json has value, ci_low, ci_high per identified key."""
    data = simulated / "data"
    out = tmp_path / "again"
    argv = ["calibrate", "--valve", str(data / "valve.csv"), "--steps", str(data / "steps.csv")]
    code, stdout, _ = run_cli([*argv, "--out", str(out), "--json"], capsys)
    assert code == 0
    summary = json.loads(stdout)
    assert set(summary["parameters"]) == {
        "valve.C", "valve.b", "valve.a0", "valve.a1", "bladder.V0", "bypass.C",
        "supply.p_src", "sensors.pressure_sigma",
    }  # fmt: skip
    assert "arm.k" in summary["prior_kept"]
    for v in summary["parameters"].values():
        assert v["ci_low"] <= v["value"] <= v["ci_high"]
    first, again = load_params(simulated / "plant.toml"), load_params(out / "plant.toml")
    assert again.bypass.C == first.bypass.C  # steps alone (the log refits V0)
    assert again.supply.p_src == first.supply.p_src
    assert again.arm.k == load_params(None).arm.k


def test_run_params_flag_overrides_the_study_plant(simulated, tmp_path, monkeypatch, capsys):
    import synthesis.run

    seen = {}

    def fake_run_study(study, stage, **kwargs):
        seen["plant"] = study.plant
        raise ConfigError("stop", "test ends here")

    monkeypatch.setattr(synthesis.run, "run_study", fake_run_study)
    # paper.toml without its friction.Fs draw: the calibrated file gives Fs no ci95 (not
    # identified), and the study's absolute fallback range for it lies below the
    # identified Fc, which the study rightly refuses
    text = (REPO / "studies" / "paper.toml").read_text().splitlines()
    study = tmp_path / "study.toml"
    study.write_text("\n".join(line for line in text if not line.startswith('"friction.Fs"')))
    argv = ["run", str(study), "--quick", "--out", str(tmp_path / "r")]
    code, _, err = run_cli([*argv, "--params", str(simulated / "plant.toml")], capsys)
    assert code == 2 and "test ends here" in err
    assert seen["plant"].as_dict() == load_params(simulated / "plant.toml").as_dict()


# ----------------------------------------------------------------------------- bad input


def _bad_steps(simulated, tmp_path, edit) -> Path:
    columns = ident.read_csv_columns(
        simulated / "data" / "steps.csv",
        ("t", "p_src", "p_a", "p_b", "alpha", "dc_1", "dc_2", "dc_3", "dc_4", "bypass"),
    )
    path = tmp_path / "bad_steps.csv"
    ident.write_csv(path, edit(columns))
    return path


def _refused(argv, out: Path, capsys, *expected: str) -> None:
    code, _, err = run_cli([*argv, "--out", str(out)], capsys)
    assert code == 2, err
    for text in expected:
        assert text in err, err
    assert not out.exists()


def test_bad_input_is_refused_naming_file_and_field(simulated, tmp_path, capsys):
    out = tmp_path / "never"

    def stuck(c):
        c["p_a"][500:520] = c["p_a"][500]
        return c

    def gap(c):
        keep = np.ones(c["t"].size, bool)
        keep[800:810] = False
        return {k: v[keep] for k, v in c.items()}

    def bar_units(c):
        return c | {"p_a": c["p_a"] / BAR, "p_b": c["p_b"] / BAR}

    def short(c):
        return {k: v[:150] for k, v in c.items()}

    cases = ((stuck, "bad_steps.csv:p_a", "stuck"), (gap, "bad_steps.csv:t", "gap"))
    cases += ((bar_units, "bad_steps.csv:p_a", "units"), (short, "bad_steps.csv:t", "too short"))
    for edit, *expected in cases:
        path = _bad_steps(simulated, tmp_path, edit)
        _refused(["calibrate", "--steps", str(path)], out, capsys, *expected)
    valve = ident.read_valve_csv(simulated / "data" / "valve.csv")
    path = tmp_path / "valve_bar.csv"
    ident.write_csv(
        path, valve.columns() | {"p_up": valve.p_up / BAR, "p_down": valve.p_down / BAR}
    )
    _refused(["calibrate", "--valve", str(path)], out, capsys, "valve_bar.csv:p_up", "units")
    path = tmp_path / "valve_short.csv"
    ident.write_csv(path, {k: v[:4] for k, v in valve.columns().items()})
    _refused(["calibrate", "--valve", str(path)], out, capsys, "valve_short.csv:dc")
    _refused(["calibrate"], out, capsys, "sources")
    _refused(["calibrate", "--valve", str(path), "--seed", "3"], out, capsys, "--seed")
    simulate = ["calibrate", "--simulate", str(HIDDEN), "--quick"]
    _refused([*simulate, "--valve", str(path)], out, capsys, "--valve", "give no sources")
    broken = tmp_path / "broken_artifact"  # --simulate --artifact: checked before anything runs
    broken.mkdir()
    _refused([*simulate, "--artifact", str(broken)], out, capsys, "broken_artifact")
    _refused([*simulate, "--no-loop", "--artifact", str(broken)], out, capsys, "--no-loop")


def test_log_fit_that_does_not_converge_is_refused(simulated, tmp_path, monkeypatch, capsys):
    """The closed-loop fit stopped at its evaluation limit: refused, no plant file."""
    from synthesis.calibrate import closedloop

    monkeypatch.setattr(closedloop, "FIT_EVALUATIONS", 2)
    log = simulated / "data" / "balancing.mcap"
    argv = ["calibrate", "--log", str(log), "--artifact", str(ARTIFACT)]
    _refused(argv, tmp_path / "never", capsys, "balancing.mcap:alpha", "did not converge in 2")


def test_fit_that_does_not_converge_is_refused(simulated, tmp_path, capsys):
    """Pressures that do not respond to the logged duties: no volume explains them."""
    rng = np.random.default_rng(0)

    def deaf(c):
        noise = 200.0 * rng.standard_normal((2, c["t"].size))
        return c | {"p_a": 2.0e5 + noise[0], "p_b": 2.0e5 + noise[1]}

    path = _bad_steps(simulated, tmp_path, deaf)
    _refused(
        ["calibrate", "--steps", str(path)], tmp_path / "never", capsys,
        "bad_steps.csv:p_a", "did not converge",
    )  # fmt: skip
