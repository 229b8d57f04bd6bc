"""Issue 12, deliverable 3: plant draws of any parameter (ranges, a calibration's ci95),
percentiles beside the means, absolute and relative air budgets, the Pareto front.

Unit tests run on the study grammar and on synthetic per-run metrics; one small study
(non-quick: --quick draws no plants) checks that the drawn values reach the runs and that
summary.json, metrics.parquet and the report state the numbers they are built from.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from runtime.errors import ConfigError
from runtime.tables import read_parquet
from synthesis.cli import main
from synthesis.evaluate import run_set
from synthesis.metrics import WHEN_BALANCED
from synthesis.select import budget_of, pareto_front, rank, statistic
from synthesis.study import METRICS, Selection, load_study, read_toml, study_from_mapping

STUDIES = Path(__file__).resolve().parents[1] / "studies"
PLANT = STUDIES / "calibrated_plant.toml"
A0_CI = (0.008, 0.03)  # the ci95 written into the plant file's valve.a0 entry


def plant_with_ci95(tmp_path: Path) -> Path:
    """calibrated_plant.toml with ``ci95 = [0.008, 0.03]`` on valve.a0 (nominal 0.01)."""
    text = PLANT.read_text()
    old = 'a0 = { value = 0.01, unit = "1", '
    assert old in text
    path = tmp_path / "plant.toml"
    path.write_text(text.replace(old, f"{old}ci95 = [{A0_CI[0]}, {A0_CI[1]}], "))
    return path


STUDY = """
[study]
name = "draws"
params = "plant.toml"
duration = { value = 3.0, unit = "s" }
substeps = 5
pwm = "averaged"
seed = 0

[scenarios]
beta0 = { value = 5.0, unit = "deg" }
disturbance_times = { value = [1.0], unit = "s" }
kick = { value = 30.0, unit = "deg/s" }
train_seeds = 1
heldout_seeds = 2
train_draws = 1
heldout_draws = 3

[scenarios.uncertainty]
"valve.a0" = { from = "ci95" }
"arm.delay" = { range = [2.0, 4.0], unit = "ms" }
"friction.Fc" = 0.2

[[candidate]]
name = "aware-lqg"
design = "lqg-aware"

[[candidate]]
name = "aware-lqg-jitter"
design = "lqg-aware"
jitter = { value = 0.04, unit = "bar" }

[[candidate]]
name = "aware-lqg-jitter-fast"
design = "lqg-aware"
jitter = { value = 0.04, unit = "bar" }
jitter_flips = { value = 120.0, unit = "Hz" }

[selection]
require = { balanced_rate = [">=", 1.0], alpha_p2p_deg_q90 = ["<=", 4.0] }
minimize = "alpha_p2p_deg"
baseline = "aware-lqg"
air_budget = { value = 0.12, unit = "g/s" }
"""


def study_data(tmp_path, **edits):
    """The small study above as a mapping, with the plant file carrying a ci95."""
    plant_with_ci95(tmp_path)
    (tmp_path / "study.toml").write_text(STUDY)
    data = read_toml(tmp_path / "study.toml")
    for dotted, value in edits.items():
        node = data
        *parents, last = dotted.split("/")
        for part in parents:
            node = node[part]
        node[last] = value
    return data


def build(tmp_path, **edits):
    return study_from_mapping(study_data(tmp_path, **edits), base_dir=tmp_path)


def refused(tmp_path, key, **edits) -> str:
    with pytest.raises(ConfigError) as info:
        build(tmp_path, **edits)
    assert info.value.key == key, info.value
    return info.value.message


# ------------------------------------------------------------------ grammar and draws


def test_draws_of_named_parameters_reach_the_run_set(tmp_path):
    """Dead band (from the ci95), arm delay (range, ms) and Fc (relative) are drawn on
    their intervals; plant 0 stays nominal; the train and held-out draws differ."""
    study = build(tmp_path)
    a0, delay, fc = (
        study.scenarios.uncertainty[k] for k in ("valve.a0", "arm.delay", "friction.Fc")
    )
    assert (a0.lo, a0.hi) == A0_CI and a0.source == "ci95 of plant.toml"
    assert (delay.lo, delay.hi) == pytest.approx((0.002, 0.004)) and delay.source == "range"
    assert (fc.lo, fc.hi) == pytest.approx((0.8 * 400.0, 1.2 * 400.0))
    assert study.max_delay == pytest.approx(0.004)  # the delay buffer covers the draws
    heldout, train = run_set(study, "heldout"), run_set(study, "train")
    assert len(heldout.plants) == 4 and len(train.plants) == 2
    nominal = study.plant.as_dict()
    assert heldout.plants[0].as_dict() == nominal
    values = heldout.drawn(("valve.a0", "arm.delay", "friction.Fc"))
    for (_, plant), a, d, f in zip(heldout.labels, *values.values(), strict=True):
        if plant == 0:
            assert (a, d, f) == (nominal["valve.a0"], nominal["arm.delay"], nominal["friction.Fc"])
        else:
            assert A0_CI[0] <= a <= A0_CI[1] and 0.002 <= d <= 0.004 and 320.0 <= f <= 480.0
    drawn = {p.valve.a0 for p in heldout.plants[1:]}
    assert len(drawn) == 3 and not drawn & {p.valve.a0 for p in train.plants[1:]}


def test_ci95_without_an_interval_in_the_plant_file(tmp_path):
    """``from = "ci95"`` on a parameter the file gives no interval for is refused unless
    a fallback range is given; the fallback says so."""
    message = refused(
        tmp_path,
        "scenarios.uncertainty.valve.a1.from",
        **{"scenarios/uncertainty/valve.a1": {"from": "ci95"}},
    )
    assert "gives no ci95 for valve.a1" in message and "range" in message
    relative = build(
        tmp_path, **{"scenarios/uncertainty/valve.a1": {"from": "ci95", "relative": 0.5}}
    )
    draw = relative.scenarios.uncertainty["valve.a1"]
    assert (draw.lo, draw.hi) == (1.0, 3.0)  # 2 s/kg +- 50 %
    assert draw.source == "relative +-0.5 (fallback: plant.toml gives no ci95)"
    study = build(
        tmp_path,
        **{"scenarios/uncertainty/valve.a1": {"from": "ci95", "range": [1, 3], "unit": "s/kg"}},
    )
    draw = study.scenarios.uncertainty["valve.a1"]
    assert (draw.lo, draw.hi) == (1.0, 3.0)
    assert draw.source == "range (fallback: plant.toml gives no ci95)"


@pytest.mark.parametrize(
    ("entry", "key", "text"),
    [
        ({"range": [4.0, 2.0], "unit": "ms"}, "scenarios.uncertainty.arm.delay.range", "lo"),
        ({"range": [2.0, 4.0]}, "scenarios.uncertainty.arm.delay", "missing 'unit'"),
        ({"range": [2.0, 4.0], "unit": "bar"}, "scenarios.uncertainty.arm.delay.unit", "ms"),
        ({"range": [2.0, 80.0], "unit": "ms"}, "scenarios.uncertainty.arm.delay", "outside"),
        ({"range": [2.0], "unit": "ms"}, "scenarios.uncertainty.arm.delay.range", "[lo, hi]"),
        ({"from": "prior"}, "scenarios.uncertainty.arm.delay.from", "ci95"),
        ({"spread": 1}, "scenarios.uncertainty.arm.delay.spread", "unknown key"),
        ({}, "scenarios.uncertainty.arm.delay", "range"),
        (
            {"relative": 0.2, "range": [2, 4], "unit": "ms"},
            "scenarios.uncertainty.arm.delay.relative",
            "not both",
        ),
        ({"relative": 1.5}, "scenarios.uncertainty.arm.delay.relative", "outside"),
        (0.95, "scenarios.uncertainty.arm.delay", "outside"),
    ],
)
def test_bad_draws_are_refused_naming_the_key(tmp_path, entry, key, text):
    assert text in refused(tmp_path, key, **{"scenarios/uncertainty/arm.delay": entry})


def test_draws_keep_the_plant_consistent(tmp_path):
    """Fs and Fc ranges that overlap: every draw keeps Fs >= Fc (redrawn otherwise); ranges
    where no draw can are refused."""
    overlap = {"range": [0.003, 0.006], "unit": "bar"}
    study = build(
        tmp_path,
        **{
            "scenarios/uncertainty/friction.Fs": overlap,
            "scenarios/uncertainty/friction.Fc": overlap,
            "scenarios/heldout_draws": 40,
        },
    )
    plants = run_set(study, "heldout").plants[1:]
    assert len(plants) == 40 and all(p.friction.Fs >= p.friction.Fc for p in plants)
    message = refused(
        tmp_path,
        "scenarios.uncertainty.friction.Fs",
        **{"scenarios/uncertainty/friction.Fs": {"range": [0.001, 0.002], "unit": "bar"}},
    )
    assert "no draw can satisfy it" in message


@pytest.mark.parametrize(
    ("edits", "key"),
    [
        ({"selection/require": {"alpha_p2p_deg_q100": ["<=", 5]}},
         "selection.require.alpha_p2p_deg_q100"),
        ({"selection/require": {"joy_q90": ["<=", 5]}}, "selection.require.joy_q90"),
        ({"selection/minimize": "alpha_p2p_deg_q0"}, "selection.minimize"),
        ({"selection/air_budget": {"value": 0.1, "unit": "l"}}, "selection.air_budget.unit"),
        ({"selection/air_budget": 0.1}, "selection.air_budget"),
        ({"selection/air_budget": {"value": -1, "unit": "g/s"}}, "selection.air_budget.value"),
        ({"selection/air_budget_factor": 1.0}, "selection.air_budget_factor"),
        ({"selection/air_budget_reference": "aware-lqg"}, "selection.air_budget_reference"),
        ({"selection/quantile": 100}, "selection.quantile"),
    ],
)  # fmt: skip
def test_bad_selection_is_refused_naming_the_key(tmp_path, edits, key):
    refused(tmp_path, key, **edits)


def test_the_shipped_study_draws_the_dead_band_and_delays():
    """studies/paper.toml draws the parameters that swing the outcome most, falling back
    to its ranges on calibrated_plant.toml (no ci95), and has an absolute budget."""
    study = load_study(STUDIES / "paper.toml")
    draws = study.scenarios.uncertainty
    assert {"valve.a0", "valve.a1", "arm.delay", "sensors.mocap_latency"} <= set(draws)
    assert all(d.source.startswith("relative +-") for d in draws.values())
    assert all(
        "(fallback: calibrated_plant.toml gives no ci95)" in d.source for d in draws.values()
    )
    latency = draws["sensors.mocap_latency"]  # 5 ms +- 20 %, cut at the admissible 5 ms
    assert (latency.lo, latency.hi) == pytest.approx((0.004, 0.005))
    assert "cut to the admissible [0, 0.005] s" in latency.source
    assert study.selection.air_budget == pytest.approx(0.15e-3)
    assert study.selection.quantile == 90


# ------------------------------------------------------ percentiles, budgets, the front

NONE = Selection(require={}, minimize="alpha_p2p_deg", then="alpha_p2p_deg", baseline="base")


def runs(balanced: list[bool], *, air: float = 1.0) -> dict[str, np.ndarray]:
    """Per-run metrics of one candidate: the WHEN_BALANCED ones NaN where it fell."""
    up = np.asarray(balanced)
    out = {m: np.full(up.size, 1.0) for m in METRICS}
    out["balanced_rate"] = up.astype(float)
    for m in WHEN_BALANCED:
        out[m] = np.where(up, 1.0, np.nan)
    out["air_g"] = np.full(up.size, air)
    return out


def spread(p2p: list[float], air: float = 1.2) -> dict[str, np.ndarray]:
    """Per-run metrics that all balanced, with these alpha p2p [deg]; air [g/s]."""
    out = runs([True] * len(p2p))
    out["alpha_p2p_deg"] = np.asarray(p2p, dtype=float)
    out["air_g_per_s"] = np.full(len(p2p), air)
    return out


def test_a_percentile_requirement_qualifies_as_stated():
    """Runs 1..10 deg: mean 5.5, q90 9.1 (linear interpolation); a q90 bound of 9 fails,
    9.2 passes, while the mean alone would pass both."""
    results = {"base": spread([1.0] * 10), "wide": spread(list(range(1, 11)))}
    for bound, qualified in ((9.0, False), (9.2, True)):
        selection = Selection(
            require={"alpha_p2p_deg_q90": ("<=", bound), "alpha_p2p_deg": ("<=", 6.0)},
            minimize="alpha_p2p_deg",
            then="alpha_p2p_deg",
            baseline="base",
        )
        wide = next(
            r for r in rank(results, {"base": "c", "wide": "c"}, selection) if r.name == "wide"
        )
        assert wide.heldout["alpha_p2p_deg"].mean == 5.5
        assert statistic(wide.heldout, "alpha_p2p_deg_q90") == pytest.approx(9.1)
        assert wide.qualified is qualified
        if not qualified:
            assert wide.reasons == ("alpha_p2p_deg_q90 = 9.1 fails <= 9",)
    # ranking on a percentile: the narrow spread wins on q90 though its mean is higher
    results = {"base": spread([6.0] * 10), "wide": spread([1.0] * 8 + [20.0, 20.0])}
    by_q90 = Selection(
        require={}, minimize="alpha_p2p_deg_q90", then="alpha_p2p_deg", baseline="base"
    )
    assert [r.name for r in rank(results, {"base": "c", "wide": "c"}, by_q90)] == ["base", "wide"]
    assert [r.name for r in rank(results, {"base": "c", "wide": "c"}, NONE)] == ["wide", "base"]


def test_absolute_budget_and_a_budget_set_by_a_fallen_controller():
    groups = {"base": "c", "a": "c", "b": "c"}
    results = {
        "base": runs([False] * 4, air=5.0) | {"air_g_per_s": np.full(4, 0.4)},
        "a": spread([2.0] * 4, air=0.16),
        "b": spread([3.0] * 4, air=0.14),
    }
    absolute = Selection(**{**NONE.__dict__, "air_budget": 0.15e-3})
    ranked = {r.name: r for r in rank(results, groups, absolute)}
    assert budget_of(results, absolute).g_per_s == pytest.approx(0.15)
    assert ranked["a"].reasons == ("air 0.16 g/s > budget 0.15 g/s",) and ranked["a"].over_budget
    assert ranked["b"].qualified and not ranked["b"].over_budget
    # relative to the fallen baseline: undefined, and nobody meets it
    fallen = Selection(
        **{**NONE.__dict__, "air_budget_factor": 1.0, "air_budget_reference": "base"}
    )
    budget = budget_of(results, fallen)
    assert math.isnan(budget.g_per_s) and "balanced in 0 of 4" in budget.reason
    assert not any(r.qualified for r in rank(results, groups, fallen))
    # relative to a reference that balances everywhere: factor x its mean air rate
    relative = Selection(**{**NONE.__dict__, "air_budget_factor": 1.1, "air_budget_reference": "b"})
    assert budget_of(results, relative).g_per_s == pytest.approx(1.1 * 0.14)
    assert {r.name for r in rank(results, groups, relative) if r.qualified} == {"b"}


def test_the_pareto_front_is_non_dominated_and_covers_the_rest():
    rng = np.random.default_rng(3)
    results = {
        f"c{i}": spread(list(rng.uniform(1, 6, 4)), air=float(rng.uniform(0.05, 0.3)))
        for i in range(40)
    }
    results["fell"] = runs([False] * 4) | {"air_g_per_s": np.full(4, 0.01)}
    selection = Selection(**{**NONE.__dict__, "air_budget": 0.1e-3})
    ranked = rank(results, dict.fromkeys(results, "c"), selection)
    front = pareto_front(ranked, "alpha_p2p_deg")

    def point(r):
        return r.heldout["air_g_per_s"].mean, r.heldout["alpha_p2p_deg"].mean

    def dominates(p, q):
        return p[0] <= q[0] and p[1] <= q[1] and p != q

    assert front and "fell" not in {r.name for r in front}  # no alpha p2p: not on it
    assert any(r.over_budget for r in front)  # over-budget candidates stay on the front
    for r in front:
        assert not any(dominates(point(o), point(r)) for o in ranked if o.name != "fell")
    for r in ranked:
        if r.name != "fell" and r not in front:
            assert any(dominates(point(f), point(r)) for f in front)
    airs = [point(r)[0] for r in front]
    assert airs == sorted(airs)
    assert [point(r)[1] for r in front] == sorted((point(r)[1] for r in front), reverse=True)


# --------------------------------------------------------------- one study, end to end


@pytest.mark.slow
def test_study_with_draws_states_its_numbers(tmp_path, capsys):
    """The drawn values are in metrics.parquet and change what the runs see; the mean and
    q90 rows, summary.json and the report agree with the per-run rows; qualification
    follows the stated rules; the Pareto front is non-dominated."""
    data = study_data(tmp_path)
    del data  # the files are written
    out = tmp_path / "out"
    code = main(["run", str(tmp_path / "study.toml"), "--out", str(out), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code in (0, 3)
    table = read_parquet(out / "metrics.parquet")
    run_rows = (table["stat"] == "run") & (table["set"] == "heldout")
    for name in ("aware-lqg", "aware-lqg-jitter"):
        rows = run_rows & (table["candidate"] == name)
        a0, delay = table["drawn.valve.a0"][rows], table["drawn.arm.delay"][rows]
        nominal = table["plant"][rows] == 0
        assert np.all(a0[nominal] == 0.01) and np.all(delay[nominal] == 0.001)
        assert np.all((A0_CI[0] <= a0[~nominal]) & (a0[~nominal] <= A0_CI[1]))
        assert np.all((0.002 <= delay[~nominal]) & (delay[~nominal] <= 0.004))
        # the same seed on a drawn plant uses other air: the plant the runs see changed
        air, seed = table["air_g"][rows], table["seed"][rows]
        first = seed == seed[0]
        assert len(set(np.round(air[first], 12))) == int(first.sum()) == 4
    by_name = {c["name"]: c for c in summary["candidates"]}
    budget = summary["air_budget"]["g_per_s"]
    assert budget == pytest.approx(0.12)
    for name, c in by_name.items():
        rows = run_rows & (table["candidate"] == name)
        p2p = table["alpha_p2p_deg"][rows]
        for stat, value in (("mean", np.nanmean(p2p)), ("q90", np.nanpercentile(p2p, 90))):
            row = (
                (table["stat"] == stat) & (table["set"] == "heldout") & (table["candidate"] == name)
            )
            assert table["alpha_p2p_deg"][row] == pytest.approx([value])
        m, q90 = c["metrics"], c["quantiles"]["q90"]
        assert q90["alpha_p2p_deg"] == pytest.approx(np.nanpercentile(p2p, 90))
        stated = (
            c["balanced_runs"] == c["held_out_runs"]
            and q90["alpha_p2p_deg"] <= 4.0
            and m["air_g_per_s"] <= budget
        )
        assert c["qualified"] is stated, c
    front = summary["pareto_front"]
    points = [(p["air_g_per_s"], p["alpha_p2p_deg"]) for p in front["points"]]
    for p in front["points"]:
        c = by_name[p["name"]]
        assert (p["air_g_per_s"], p["alpha_p2p_deg"]) == (
            c["metrics"]["air_g_per_s"],
            c["metrics"]["alpha_p2p_deg"],
        )
    for i, p in enumerate(points):
        assert not any(
            q[0] <= p[0] and q[1] <= p[1] and q != p for q in points[:i] + points[i + 1 :]
        )
    html = (out / "report.html").read_text()
    assert "Air budget: absolute, 0.12 g/s" in html and "Pareto front of alpha_p2p_deg" in html
    assert "valve.a0 in [0.008, 0.03] (ci95 of plant.toml)" in html
    if summary["chosen"] is not None:
        chosen = by_name[summary["chosen"]]
        verdict = summary["bar"]["verdict"]
        assert f"alpha limit cycle {chosen['metrics']['alpha_p2p_deg']:.3g} deg" in verdict
        assert front["chosen_on_front"] is (
            summary["chosen"] in {p["name"] for p in front["points"]}
        )
