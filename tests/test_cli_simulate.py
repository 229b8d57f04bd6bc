"""`synthesize simulate` and `synthesize linearize`: outputs, JSON and bad input (exit 2)."""

import json
from pathlib import Path

import numpy as np
import pytest

from runtime.tables import read_parquet
from synthesis.cli import main

SCENARIO = Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "open_loop.toml"


def short_scenario(tmp_path, **replace):
    text = SCENARIO.read_text().replace(
        'duration = { value = 4.0, unit = "s" }', 'duration = { value = 0.5, unit = "s" }'
    )
    for old, new in replace.items():
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "scenario.toml"
    path.write_text(text)
    return path


def test_simulate_writes_trace_and_plot(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", str(short_scenario(tmp_path)), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["status"] == "ok" and summary["ticks"] == 100
    trace = read_parquet(out / "trace.parquet")
    assert len(trace["t"]) == 101 and np.all(np.isfinite(trace["alpha"]))
    assert (out / "trace.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ('pwm = "resolved"', 'pwm = "smooth"', "scenario.pwm"),
        ("substeps = 20", "substeps = 0", "scenario.substeps"),
        ('kind = "duty"', 'kind = "torque"', "input.kind"),
        ("offset = [0.25, 0.15, 0.25, 0.15]", "offset = [0.25, 0.15, 0.25]", "input.offset"),
        (
            'beta = { value = 5.0, unit = "deg" }',
            'beta = { value = 5.0, unit = "grad" }',
            "initial.beta",
        ),
        ("seed = 0", "seed = 0\ncolour = 1", "scenario.colour"),
    ],
)
def test_bad_scenario_exits_2_naming_the_key_and_writes_nothing(tmp_path, capsys, old, new, key):
    out = tmp_path / "run"
    code = main(["simulate", str(short_scenario(tmp_path, **{old: new})), "--out", str(out)])
    assert code == 2
    assert key in capsys.readouterr().err
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["scenario.toml"]


def test_bad_parameter_file_exits_2(tmp_path, capsys):
    params = tmp_path / "plant.toml"
    params.write_text('[valve]\nb = { value = 1.5, unit = "1" }\n')
    scenario = short_scenario(tmp_path, **{'params = "reference"': 'params = "plant.toml"'})
    assert main(["simulate", str(scenario), "--out", str(tmp_path / "run")]) == 2
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_linearize_json_is_the_normalised_model(capsys):
    assert main(["linearize", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    a, b = np.array(data["A"]), np.array(data["B"])
    assert a.shape == (4, 4) and b.shape == (4, 1)
    assert a[1, 0] == pytest.approx(-50.0, rel=1e-3)  # paper eq. (7): A21 = -omega0^2/10
    assert b[1, 0] == pytest.approx(29.59, rel=1e-3)  # paper eq. (7): B2
    assert data["C"] == [[1, 0, 0, 0], [0, 0, 1, 0]]  # paper eq. (8)


@pytest.mark.slow
def test_bench_sim_json_has_the_summary_keys(capsys):
    """Tiny settings: the benchmark runs every engine and reports its ratios (not timed)."""
    args = [
        "bench",
        "sim",
        "--json",
        "--seconds",
        "0.05",
        "--batches",
        "2",  # the gradient's batch too: one batch shape (a second costs a compilation)
        "--numpy-seconds",
        "0.02",
        "--scipy-seconds",
        "0.02",
        "--grad-seconds",
        "0.05",
        "--grad-batch",
        "2",
    ]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    for key in ("ratio_vs_scipy", "ratio_vs_numpy", "grad_over_forward"):
        assert summary[key] > 0
    assert [e["engine"] for e in summary["engines"]][-1] == "scipy solve_ivp loop"
