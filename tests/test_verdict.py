"""The verdict against the baseline states only what its numbers say; strict JSON under OUT.

Unit tests rank synthetic per-run metrics and check every count and mean the verdict
states against the data; one quick study (every run falls) checks the command's exit 3,
its complete report and JSON without NaN.
"""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from runtime.fileio import write_json
from runtime.tables import read_parquet
from synthesis.cli import main
from synthesis.metrics import WHEN_BALANCED
from synthesis.run import bar, metric_fields
from synthesis.select import rank
from synthesis.study import METRICS, Selection

PLANT = Path(__file__).resolve().parents[1] / "studies" / "calibrated_plant.toml"
BASE = "paper-lqg-jitter"
NO_REQUIREMENTS = Selection(
    require={}, minimize="alpha_p2p_deg", then="recovery_s", baseline=BASE
)  # and no air budget


def runs(balanced: list[bool], *, p2p: float = 2.0, recovery: float = 0.5, air: float = 1.0):
    """Per-run metrics of one candidate: the WHEN_BALANCED ones NaN where it fell."""
    up = np.asarray(balanced)
    out = {m: np.full(up.size, 1.0) for m in METRICS}
    out["balanced_rate"] = up.astype(float)
    for m in WHEN_BALANCED:
        out[m] = np.where(up, 1.0, np.nan)
    out["alpha_p2p_deg"] = np.where(up, p2p, np.nan)
    out["recovery_s"] = np.where(up, recovery, np.nan)
    out["air_g"] = np.full(up.size, air)
    return out


def ranked_of(results, selection=NO_REQUIREMENTS):
    return rank(results, {name: "candidate" for name in results}, selection)


def strict_loads(text: str):
    """json.loads that refuses NaN and Infinity tokens."""

    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    return json.loads(text, parse_constant=refuse)


def stated_shares(verdict: str) -> list[tuple[int, int, int | None]]:
    """Every "k of N held-out runs (p%)" or "k of N (p%)" the verdict states."""
    return [
        (int(k), int(n), int(p) if p else None)
        for k, n, p in re.findall(r"(\d+) of (\d+)(?: held-out runs)?(?: \((\d+)%\))?", verdict)
    ]


def test_baseline_falls_everywhere_chosen_partially():
    """The issue's case: the baseline falls in all 8 runs, the chosen balances in 3."""
    chosen = [True, False, True, False, False, True, False, False]
    ranked = ranked_of({BASE: runs([False] * 8, air=2.0), "aware-lqg": runs(chosen, p2p=3.0)})
    assert [r.name for r in ranked if r.qualified] == ["aware-lqg"]
    out = bar(ranked, "aware-lqg", BASE)
    verdict = out["verdict"]
    assert verdict.startswith(
        "the chosen controller balances in 3 of 8 held-out runs (38%) vs the baseline's 0 of 8 (0%)"
    )
    for k, n, pct in stated_shares(verdict):
        assert n == 8 and k in (3, 0) and (pct is None or pct == round(100 * k / n))
    # "all" only where a count says all: the baseline fell in all 8 runs
    assert re.findall(r"\ball\b[^;,)]*", verdict) == ["all 8 held-out runs"] * 2
    assert (out["chosen_balanced_runs"], out["baseline_balanced_runs"], out["held_out_runs"]) == (
        3,
        0,
        8,
    )
    assert (
        out["chosen_alpha_p2p_deg"] == 3.0
        and "alpha limit cycle 3 deg over 3 balanced runs" in verdict
    )
    assert out["baseline_alpha_p2p_deg"] is None
    assert out["baseline_alpha_p2p_deg_reason"] == "no balanced run: fell in all 8 held-out runs"
    assert "air 1 g vs the baseline's 2 g" in verdict
    # better on balance and air, the limit cycle and recovery cannot be compared
    assert out["beats_baseline"] is None
    assert out["beats_baseline_reason"] == "not comparable on alpha limit cycle and recovery"
    assert verdict.endswith(
        "so it does not beat the baseline on every count (better on balance and air, "
        "not comparable on alpha limit cycle and recovery)"
    )
    strict_loads(json.dumps(out, allow_nan=False))


def test_candidate_that_never_balances_does_not_qualify():
    """Without a balanced_rate requirement a candidate that fell in every run was chosen."""
    ranked = ranked_of({BASE: runs([False] * 4), "aware-lqg": runs([False] * 4)})
    assert not any(r.qualified for r in ranked)
    assert all(r.reasons == ("balanced in none of the 4 held-out runs",) for r in ranked)


def test_everything_fails():
    ranked = ranked_of(
        {BASE: runs([False] * 4), "aware-lqg": runs([False] * 4), "x": runs([False] * 4)}
    )
    out = bar(ranked, None, BASE)
    assert out["verdict"] == (
        "0 of the 3 candidates met the requirements, so no controller was emitted; "
        "every candidate fell in each of the 4 held-out runs"
    )
    assert out["chosen"] is None and out["qualified"] == []
    assert out["beats_baseline"] is None and out["beats_baseline_reason"]


def test_nothing_qualifies_but_some_balance():
    selection = Selection(
        require={"balanced_rate": (">=", 1.0)},
        minimize="alpha_p2p_deg",
        then="recovery_s",
        baseline=BASE,
    )
    ranked = ranked_of(
        {BASE: runs([False, True, False, False]), "a": runs([True] * 3 + [False])}, selection
    )
    out = bar(ranked, None, BASE)
    assert out["verdict"] == (
        "0 of the 2 candidates met the requirements, so no controller was emitted; the most "
        "balanced candidate, a, balances in 3 of 4 held-out runs (75%), the baseline in "
        "1 of 4 held-out runs (25%)"
    )
    assert out["most_balanced_runs"] == 3 and out["baseline_balanced_runs"] == 1


def test_chosen_beats_or_not_on_the_stated_numbers():
    up = [True] * 4
    better = ranked_of({BASE: runs(up, p2p=4.0, recovery=1.0), "a": runs(up, p2p=2.0)})
    out = bar(better, "a", BASE)
    assert out["beats_baseline"] is True
    assert out["verdict"] == (
        "the chosen controller balances in 4 of 4 held-out runs (100%) vs the baseline's 4 of 4 "
        "(100%); alpha limit cycle 2 deg over 4 balanced runs vs the baseline's 4 deg over 4 "
        "balanced runs; recovery 0.5 s over 4 balanced runs vs the baseline's 1 s over 4 "
        "balanced runs; air 1 g vs the baseline's 1 g; so it beats the baseline on every count"
    )
    thirsty = ranked_of({BASE: runs(up, p2p=4.0), "a": runs(up, p2p=2.0, air=1.5)})
    out = bar(thirsty, "a", BASE)
    assert out["beats_baseline"] is False
    assert out["verdict"].endswith(
        "so it does not beat the baseline on every count (better on alpha limit cycle, "
        "equal on balance and recovery, worse on air)"
    )


def test_undefined_metrics_are_null_with_a_reason(tmp_path):
    ranked = ranked_of({BASE: runs([False] * 4), "one": runs([True, False, False, False])})
    by_name = {r.name: r for r in ranked}
    fallen = metric_fields(by_name[BASE].heldout)
    for m in WHEN_BALANCED:
        assert fallen[m] is None
        assert fallen[f"{m}_reason"] == "no balanced run: fell in all 4 held-out runs"
    assert fallen["air_g"] == 1.0 and "air_g_reason" not in fallen
    assert by_name["one"].heldout["alpha_p2p_deg"].n == 1
    assert math.isnan(by_name["one"].heldout["alpha_p2p_deg"].ci95)
    # anything else non-finite that reaches a JSON file is null, with a reason
    write_json(tmp_path / "x.json", {"a": math.nan, "b": [1.0, math.inf], "c": {"d": -math.inf}})
    assert strict_loads((tmp_path / "x.json").read_text()) == {
        "a": None,
        "a_reason": "non-finite value",
        "b": [1.0, None],
        "b_reason": "non-finite value",
        "c": {"d": None, "d_reason": "non-finite value"},
    }


STUDY = """
[study]
name = "all-fall"
params = "calibrated_plant.toml"
duration = { value = 3.0, unit = "s" }
substeps = 10
pwm = "resolved"
seed = 0

[scenarios]
beta0 = { value = 5.0, unit = "deg" }
disturbance_times = { value = [1.0], unit = "s" }
kick = { value = 300.0, unit = "deg/s" }
train_seeds = 2
heldout_seeds = 2
train_draws = 0
heldout_draws = 0

[[candidate]]
name = "paper-lqg-jitter"
design = "lqg-paper"
jitter = { value = 0.04, unit = "bar" }

[selection]
minimize = "alpha_p2p_deg"
then = "recovery_s"
baseline = "paper-lqg-jitter"
"""


@pytest.mark.slow
def test_study_where_every_run_falls_exits_3_with_a_complete_report(tmp_path, capsys):
    """300 deg/s kicks: no candidate balances, no requirement given. Before the fix the
    fallen LQG was chosen and emitting it crashed on a NaN metric in its JSON."""
    (tmp_path / "calibrated_plant.toml").write_text(PLANT.read_text())
    (tmp_path / "study.toml").write_text(STUDY)
    out = tmp_path / "out"
    argv = ["run", str(tmp_path / "study.toml"), "--out", str(out), "--quick"]
    assert main([*argv, "--json"]) == 3
    captured = capsys.readouterr()
    expected = (
        "0 of the 1 candidates met the requirements, so no controller was emitted; "
        "every candidate fell in each of the 2 held-out runs"
    )
    assert captured.err.strip().splitlines() == [f"no controller emitted: {expected}"]
    for name in ("report.html", "metrics.parquet", "summary.json", "traces.png", "bode.png"):
        assert (out / name).is_file(), name
    assert not (out / "controller").exists()
    summary = strict_loads((out / "summary.json").read_text())
    assert strict_loads(captured.out) == {**summary, "out": str(out)}
    assert summary["chosen"] is None and summary["bar"]["verdict"] == expected
    assert summary["replay_max_abs_dbeta_rad"] is None
    assert summary["replay_max_abs_dbeta_rad_reason"] == "no controller was emitted"
    (candidate,) = summary["candidates"]
    assert (candidate["balanced_runs"], candidate["held_out_runs"]) == (0, 2)
    assert candidate["qualified"] is False
    assert candidate["metrics"]["alpha_p2p_deg"] is None
    assert (
        candidate["metrics"]["alpha_p2p_deg_reason"]
        == "no balanced run: fell in all 2 held-out runs"
    )
    assert candidate["ci95"]["alpha_p2p_deg"] is None and candidate["ci95"]["alpha_p2p_deg_reason"]
    html = (out / "report.html").read_text()
    assert expected in html and "No controller was emitted" in html
    table = read_parquet(out / "metrics.parquet")
    runs_only = table["stat"] == "run"
    assert list(table["balanced_rate"][runs_only]) == [0.0, 0.0]
    assert list(table["stat"][~runs_only]) == ["mean", "q90"]  # undefined: NaN in Parquet
    assert math.isnan(table["alpha_p2p_deg"][~runs_only][1])
    assert candidate["quantiles"]["q90"]["alpha_p2p_deg"] is None
    assert candidate["quantiles"]["q90"]["alpha_p2p_deg_reason"] == (
        "no balanced run: fell in all 2 held-out runs"
    )
    assert summary["air_budget"] == {
        "g_per_s": None,
        "g_per_s_reason": "no air budget in [selection]",
        "basis": "none",
    }
    assert summary["pareto_front"]["points"] == [] and "Pareto front" in html
