"""``synthesize run``: evaluate a study's candidates, tune, rank, report and emit.

Stages: (1) optional gradient tuning of the ``tuning.base`` candidate on the train runs;
(2) every candidate (sweep points and the tuned one included) on the train and the
held-out runs; (3) ranking on held-out runs; (4) figures, ``report.html`` and
``metrics.parquet``; (5) the chosen candidate replayed through the runtime's numpy loop
and written as an artifact to ``OUT/controller``; (6) ``OUT/summary.json``, the ranking and
the verdict against the baseline (:func:`bar`). When no candidate qualifies, everything but
the controller is written and the summary and the report say so.

JSON under ``OUT`` is strict: an undefined value (a mean over zero balanced runs, a
confidence interval from one run) is null, with ``<key>_reason`` next to it saying why.
The summary also holds every metric's held-out percentiles (``quantiles``), the air
budget in force (``air_budget``), the Pareto front of the ``minimize`` statistic against
the air rate (``pareto_front``) and the plant draws (``draws``). ``metrics.parquet``
has one row per run (``stat = "run"``, with the drawn parameter values in
``drawn.<group.key>`` columns, SI) and, per candidate and set, one row per statistic
(``stat = "mean"`` or ``"qNN"``; seed and plant -1).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.progress import Progress

from runtime.fileio import json_ready, write_json
from runtime.loop import RunOptions
from runtime.tables import write_parquet
from synthesis import report, robustness
from synthesis.candidates import artifact_parts, outer_design, plant_for, pressure_loop
from synthesis.emit import emit
from synthesis.evaluate import RunSet, run_set, step_config
from synthesis.metrics import WHEN_BALANCED
from synthesis.select import (
    AIR,
    Aggregate,
    Budget,
    Ranked,
    aggregate,
    budget_of,
    ci_reason,
    pareto_front,
    rank,
    statistic,
    undefined_reason,
)
from synthesis.study import EMITTABLE, METRICS, TRACKING, Candidate, Study
from synthesis.taskcache import TaskCache
from synthesis.tasks import (
    DEFAULT_RUNS_PER_TASK,
    Executor,
    TaskFailure,
    evaluate_tasks,
    in_process,
)
from synthesis.tune import TuningFailed, tune

TABLE_COLUMNS = (
    "balanced_rate",
    "alpha_p2p_deg",
    "beta_rms_deg",
    "beta_peak_deg",
    "recovery_s",
    "air_g",
    "air_g_per_s",
    "p_track_rms_bar",
    "pulses_per_s",
    "p_peak_bar",
)
REPLAY_SECONDS = 3.0
ROBUSTNESS_SHOWN = 4  # candidates in the robustness map, in rank order


@dataclass(frozen=True)
class StudyResult:
    """What ``run_study`` found; ``summary`` is what it wrote to ``OUT/summary.json``."""

    ranked: list[Ranked]
    chosen: str | None
    timings: dict[str, float]
    replay_max_dbeta: float | None  # rad; None when no controller was emitted
    bar: dict
    summary: dict


def _metrics_table(
    results: dict[str, dict[str, dict[str, np.ndarray]]],
    sets: dict[str, RunSet],
    groups: dict[str, str],
    drawn: tuple[str, ...],
    quantiles: tuple[int, ...],
) -> dict:
    """Columns of ``metrics.parquet``: per run, then per candidate, set and statistic."""
    cols: dict[str, list] = {
        "candidate": [],
        "group": [],
        "set": [],
        "stat": [],
        "seed": [],
        "plant": [],
    }
    cols.update({m: [] for m in (*METRICS, "status")})
    cols.update({f"drawn.{k}": [] for k in drawn})
    for which, per_candidate in results.items():
        if not per_candidate:
            continue
        labels, values = sets[which].labels, sets[which].drawn(drawn)
        for name, metrics in per_candidate.items():
            rows = [("run", seed, plant, i) for i, (seed, plant) in enumerate(labels)]
            rows += [(stat, -1, -1, None) for stat in ("mean", *(f"q{q}" for q in quantiles))]
            aggs = {m: aggregate(metrics[m], quantiles) for m in METRICS}
            for stat, seed, plant, i in rows:
                for key, value in (
                    ("candidate", name),
                    ("group", groups[name]),
                    ("set", which),
                    ("stat", stat),
                    ("seed", seed),
                    ("plant", plant),
                ):
                    cols[key].append(value)
                for m in METRICS:
                    if stat == "run":
                        value = metrics[m][i]
                    elif stat == "mean":
                        value = aggs[m].mean
                    else:
                        value = aggs[m].quantiles[int(stat[1:])]
                    cols[m].append(float(value))
                cols["status"].append(float(metrics["status"][i]) if i is not None else math.nan)
                for k in drawn:
                    cols[f"drawn.{k}"].append(float(values[k][i]) if i is not None else math.nan)
    return {k: np.asarray(v) for k, v in cols.items()}


COMPARED = {  # metric -> (label, unit); lower is better
    "alpha_p2p_deg": ("alpha limit cycle", "deg"),
    "recovery_s": ("recovery", "s"),
    "air_g": ("air", "g"),
}


def _share(k: int, n: int) -> str:
    return f"{k} of {n} held-out runs ({100 * k / n:.0f}%)"


def _value(metric: str, a: Aggregate) -> str:
    unit = COMPARED[metric][1]
    if metric not in WHEN_BALANCED:
        return f"{a.mean:.3g} {unit}"
    return f"{a.mean:.3g} {unit} over {a.n} balanced run{'' if a.n == 1 else 's'}"


TIE_RTOL = 1e-6
"""Means closer than this (relative) compare equal: the jax QP's input is converged to 1e-6
of u_max (synthesis.mpc), so an MPC whose constraints never bind differs from its LQG by
solver rounding only (studies/setpoint.toml: 1e-9 deg), not by design."""


def _compare(metric: str, c: Aggregate, b: Aggregate) -> tuple[str, str]:
    """(sentence, outcome) for one lower-is-better metric, chosen ``c`` vs baseline ``b``;
    outcome is "better", "equal" (within TIE_RTOL), "worse" or "undefined"."""
    label = COMPARED[metric][0]
    if math.isfinite(c.mean) and math.isfinite(b.mean):
        tie = math.isclose(c.mean, b.mean, rel_tol=TIE_RTOL)
        outcome = "equal" if tie else "better" if c.mean < b.mean else "worse"
        return f"{label} {_value(metric, c)} vs the baseline's {_value(metric, b)}", outcome
    if math.isfinite(c.mean):
        why = undefined_reason(metric, b)
        return f"{label} {_value(metric, c)}; the baseline's is undefined ({why})", "undefined"
    if math.isfinite(b.mean):
        why = undefined_reason(metric, c)
        return f"{label} undefined ({why}) vs the baseline's {_value(metric, b)}", "undefined"
    return f"{label} undefined for both ({undefined_reason(metric, c)})", "undefined"


def bar(ranked: list[Ranked], chosen: str | None, baseline: str) -> dict:
    """The issue's bar: the chosen candidate against the baseline on held-out runs.

    Every sentence of ``verdict`` is built from the numbers stored next to it: balanced
    runs (counts of the held-out runs), and the means of ``COMPARED`` (alpha limit cycle
    [deg] and recovery [s] over balanced runs only, air [g] over all). The chosen
    candidate beats the baseline when it is no worse on any of the four counts (more
    balanced runs is better, lower means are better) and better on at least one;
    ``beats_baseline`` is null, with ``beats_baseline_reason``, when a count cannot be
    compared. An undefined mean is null with ``<key>_reason`` next to it.
    """
    by_name = {r.name: r for r in ranked}
    base = by_name[baseline]
    out: dict = {
        "baseline": baseline,
        "chosen": chosen,
        "held_out_runs": base.runs,
        "baseline_balanced_runs": base.balanced,
    }
    if chosen is None:
        most = max(ranked, key=lambda r: r.balanced)  # the first of equals, in rank order
        qualified = [r.name for r in ranked if r.qualified]
        sentences = [
            f"{len(qualified)} of the {len(ranked)} candidates met the requirements"
            + (f" ({', '.join(qualified)}), none of an emittable design" if qualified else "")
            + ", so no controller was emitted"
        ]
        if most.balanced == 0:
            sentences.append(f"every candidate fell in each of the {most.runs} held-out runs")
        else:
            sentences.append(
                f"the most balanced candidate, {most.name}, balances in "
                f"{_share(most.balanced, most.runs)}, the baseline in "
                f"{_share(base.balanced, base.runs)}"
            )
        out.update(
            most_balanced=most.name,
            most_balanced_runs=most.balanced,
            beats_baseline=None,
            qualified=qualified,
            beats_baseline_reason="no candidate was chosen",
            verdict="; ".join(sentences),
        )
        return out
    best = by_name[chosen]
    out["chosen_balanced_runs"] = best.balanced
    sentences = [
        f"the chosen controller balances in {_share(best.balanced, best.runs)} vs the "
        f"baseline's {base.balanced} of {base.runs} ({100 * base.balanced / base.runs:.0f}%)"
    ]
    outcomes = {
        "balance": "better"
        if best.balanced > base.balanced
        else "equal"
        if best.balanced == base.balanced
        else "worse"
    }
    for metric, (label, _) in COMPARED.items():
        out.update(_mean_fields(f"chosen_{metric}", metric, best.heldout[metric]))
        out.update(_mean_fields(f"baseline_{metric}", metric, base.heldout[metric]))
        sentence, outcomes[label] = _compare(metric, best.heldout[metric], base.heldout[metric])
        sentences.append(sentence)
    by_outcome = {o: [k for k, v in outcomes.items() if v == o] for o in outcomes.values()}
    if not {"worse", "undefined"} & by_outcome.keys():
        beats = "better" in by_outcome
        sentences.append(
            "so it beats the baseline on every count"
            if beats
            else "so it equals the baseline on every count"
        )
        out["beats_baseline"] = beats
    else:
        parts = [
            f"{word} on {' and '.join(by_outcome[o])}"
            for o, word in (
                ("better", "better"),
                ("equal", "equal"),
                ("worse", "worse"),
                ("undefined", "not comparable"),
            )
            if o in by_outcome
        ]
        sentences.append(f"so it does not beat the baseline on every count ({', '.join(parts)})")
        if "worse" in by_outcome:
            out["beats_baseline"] = False
        else:
            out["beats_baseline"] = None
            out["beats_baseline_reason"] = (
                f"not comparable on {' and '.join(by_outcome['undefined'])}"
            )
    out["verdict"] = "; ".join(sentences)
    return out


def _mean_fields(key: str, metric: str, a: Aggregate) -> dict:
    """``{key: mean}``, or ``{key: None, key_reason: why}`` when the mean is undefined."""
    if math.isfinite(a.mean):
        return {key: a.mean}
    return {key: None, f"{key}_reason": undefined_reason(metric, a)}


def _ci_fields(key: str, metric: str, a: Aggregate) -> dict:
    """``{key: ci95}``, or ``{key: None, key_reason: why}`` when it is undefined."""
    if math.isfinite(a.ci95):
        return {key: a.ci95}
    return {key: None, f"{key}_reason": ci_reason(metric, a)}


def metric_fields(heldout: dict[str, Aggregate]) -> dict:
    """Held-out means of every metric for JSON: null with ``<metric>_reason`` if undefined."""
    out: dict = {}
    for m in METRICS:
        out.update(_mean_fields(m, m, heldout[m]))
    return out


def quantile_fields(heldout: dict[str, Aggregate]) -> dict:
    """``{"q90": {metric: value}}`` for every percentile held: null with a reason if undefined."""
    out: dict = {}
    for q in next(iter(heldout.values())).quantiles:
        fields: dict = {}
        for m in METRICS:
            a = heldout[m]
            value = a.quantiles[q]
            fields.update({m: value} if math.isfinite(value) else _mean_fields(m, m, a))
        out[f"q{q}"] = fields
    return out


def _candidate_summary(r: Ranked) -> dict:
    ci: dict = {}
    for m in METRICS:
        ci.update(_ci_fields(m, m, r.heldout[m]))
    return {
        "name": r.name,
        "group": r.group,
        "qualified": r.qualified,
        "reasons": list(r.reasons),
        "held_out_runs": r.runs,
        "balanced_runs": r.balanced,
        "metrics": metric_fields(r.heldout),
        "quantiles": quantile_fields(r.heldout),
        "ci95": ci,
        "n": {m: r.heldout[m].n for m in METRICS},  # runs with a value, of held_out_runs
    }


class BaselineFailed(Exception):
    """A task of the baseline candidate raised: no verdict can be given."""

    def __init__(self, failures: list[TaskFailure]):
        super().__init__(f"{len(failures)} task(s) failed, the baseline's among them")
        self.failures = failures


def run_study(
    study: Study,
    out: Path,
    *,
    seed: int,
    show_progress: bool = True,
    runs_per_task: int = DEFAULT_RUNS_PER_TASK,
    executor: Executor = in_process,
    cache: TaskCache | None = None,
) -> StudyResult:
    """Run ``study`` and write everything under ``out`` (a staging directory); the
    evaluation goes through ``synthesis.tasks`` (``executor``: in-process or a cluster;
    ``cache``: finished tasks kept for ``--resume``). Candidates with a failed task are
    left out of the ranking and listed in the summary's ``failed_tasks``.

    Raises:
        BaselineFailed: a task of the baseline raised.
    """
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    sets = {"train": run_set(study, "train"), "heldout": run_set(study, "heldout")}
    candidates: list[Candidate] = list(study.candidates)
    with Progress(disable=not show_progress, transient=True) as progress:
        tuning: dict | None = None
        tuning_failures: list[TaskFailure] = []
        if study.tuning.enabled:
            task = progress.add_task("tuning", total=study.tuning.iterations)
            t0 = time.perf_counter()
            base = next(c for c in candidates if c.name == study.tuning.base)
            try:
                tuned, history = tune(
                    study,
                    base,
                    sets["train"],
                    runs_per_task=runs_per_task,
                    executor=executor,
                    on_step=lambda: progress.advance(task),
                )
            except TuningFailed as exc:
                tuning_failures = exc.failures
                tuning = _tuning_fields(base, None, [], exc.failures)
            else:
                candidates.append(tuned)
                tuning = _tuning_fields(base, tuned, history, [])
                timings["tuning_cost_first_last"] = [history[0], history[-1]]
            timings["tuning_s"] = time.perf_counter() - t0
        which_sets = ("heldout",) if study.quick else ("train", "heldout")
        task = progress.add_task("evaluating", total=len(which_sets) * len(candidates))
        t0 = time.perf_counter()
        evaluated = evaluate_tasks(
            study,
            candidates,
            {w: sets[w] for w in which_sets},
            runs_per_task=runs_per_task,
            executor=executor,
            cache=cache,
            on_done=lambda t, _: progress.advance(task, len(t.labels) / len(sets[t.which].labels)),
        )
        results = {"train": {}, **evaluated.metrics}
        traces, first_call = evaluated.traces, evaluated.first_task_per_design_s
        timings["evaluation_s"] = time.perf_counter() - t0
        timings["first_call_per_design_s"] = first_call  # includes compilation
    failures = tuning_failures + evaluated.failures
    candidates = [c for c in candidates if c.name in results["heldout"]]
    if study.selection.baseline not in results["heldout"]:
        raise BaselineFailed(failures)
    groups = {c.name: c.group for c in candidates}
    ranked = rank(results["heldout"], groups, study.selection)
    designs = {c.name: c.design for c in candidates}
    emittable = [x.name for x in ranked if x.qualified and designs[x.name] in EMITTABLE]
    chosen = emittable[0] if emittable else None
    best = next((x.name for x in ranked if x.qualified), None)
    drawn = tuple(study.scenarios.uncertainty)
    quantiles = study.selection.quantiles
    table = _metrics_table(results, sets, groups, drawn, quantiles)
    write_parquet(table, out / "metrics.parquet")
    budget = budget_of(results["heldout"], study.selection)
    front = pareto_front(ranked, study.selection.minimize)
    t0 = time.perf_counter()
    figures = _figures(study, candidates, ranked, chosen, out, traces, budget, front)
    shown = {r.name: results["heldout"][r.name] for r in ranked[:ROBUSTNESS_SHOWN]}
    if robustness.plot_maps(shown, sets["heldout"].drawn(drawn), out / "robustness.png"):
        figures.append(out / "robustness.png")
    timings["report_s"] = time.perf_counter() - t0
    replay_dbeta = None
    if chosen is not None:
        t0 = time.perf_counter()
        c = next(c for c in candidates if c.name == chosen)
        law = outer_design(c).law
        metrics = metric_fields(next(r for r in ranked if r.name == chosen).heldout)
        _, replay = emit(
            out / "controller",
            name=c.name,
            law=law,
            pressure=pressure_loop(c, study.plant),
            plant=plant_for(c, study.plant),
            step=step_config(study),
            compute_delay_ticks=1,
            seed=seed,
            options=RunOptions(duration=REPLAY_SECONDS, beta0=study.scenarios.beta0),
            metrics=metrics,
            **artifact_parts(c, study.plant, law),
        )
        replay_dbeta = replay.max_abs_dbeta
        timings["emit_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start
    verdict = bar(ranked, chosen, study.selection.baseline)
    lines = [
        f"Study {study.name}: {len(candidates)} candidates, "
        + ("" if study.quick else f"{len(sets['train'].labels)} train and ")
        + f"{len(sets['heldout'].labels)} held-out runs each"
        + (" (--quick: no train runs)" if study.quick else "")
        + f", {study.duration:g} s, {study.pwm} PWM, {study.substeps} sub-steps per tick.",
        f"Chosen: {chosen or 'none'}."
        + (" (No candidate met the requirements.)" if best is None else "")
        + (
            f" (Ranked first: {best}, design {designs[best]}; the runtime artifact holds "
            f"{' and '.join(EMITTABLE)} laws only.)"
            if best is not None and best != chosen
            else ""
        ),
        f"Against the paper's controller ({verdict['baseline']}): {verdict['verdict']}.",
        f"Total time {timings['total_s']:.1f} s (evaluation {timings['evaluation_s']:.1f} s; "
        "first call per law shape, compilation included: "
        f"{', '.join(f'{k} {v:.1f} s' for k, v in first_call.items())}).",
    ]
    lines += _choice_lines(study, ranked, chosen, budget, front)
    if tuning is not None and tuning["tuned"] is None:
        lines.append(f"Tuning {tuning['base']}: {tuning['tuned_reason']}.")
    lines += [f"Task {f.name} failed ({f.error}); inputs {f.inputs}." for f in failures]
    if replay_dbeta is not None:
        lines.append(
            f"Runtime replay of the chosen controller: max |dbeta| = {replay_dbeta:.2e} rad over "
            f"{REPLAY_SECONDS:g} s."
        )
    else:
        lines.append(
            "No controller was emitted: no candidate of an emittable design "
            f"({', '.join(EMITTABLE)}) met the requirements."
        )
    summary = {
        "chosen": chosen,
        "candidates": [_candidate_summary(r) for r in ranked],
        "bar": verdict,
        "air_budget": _budget_fields(budget),
        "pareto_front": _front_fields(front, study.selection.minimize, chosen),
        "draws": [
            {"parameter": d.key, "lo": d.lo, "hi": d.hi, "source": d.source}
            for d in study.scenarios.uncertainty.values()
        ],
        "timings": timings,
        "tuning": tuning,
        "replay_max_abs_dbeta_rad": replay_dbeta,
        "failed_tasks": [{"task": f.name, "inputs": f.inputs, "error": f.error} for f in failures],
        "tasks_from_cache": evaluated.cached,
    }
    if replay_dbeta is None:
        summary["replay_max_abs_dbeta_rad_reason"] = "no controller was emitted"
    summary = json_ready(summary)
    write_json(out / "summary.json", summary)
    report.write_html(
        out / "report.html",
        title=f"Study {study.name}",
        summary_lines=lines,
        ranked=ranked,
        figures=figures,
        columns=TABLE_COLUMNS + (TRACKING if study.scenarios.setpoint is not None else ()),
        quantile=study.selection.quantile,
    )
    return StudyResult(ranked, chosen, timings, replay_dbeta, verdict, summary)


def _tuning_fields(
    base: Candidate, tuned: Candidate | None, history: list[float], failed: list[TaskFailure]
) -> dict:
    """The tuning for JSON: its base, the tuned candidate and parameters (SI: jitter_amp
    [Pa], tau_p [s]) and the cost per step; or null with the reason (the failed tasks)."""
    if tuned is None:
        why = (
            f"not tuned: {len(failed)} tuning task(s) failed at step {failed[0].inputs['step']} "
            f"({', '.join(f.name for f in failed)}; see failed_tasks)"
        )
        return {"base": base.name, "tuned": None, "tuned_reason": why, "cost_history": []}
    return {
        "base": base.name,
        "tuned": tuned.name,
        "parameters": {
            "q_log": list(tuned.q_log),
            "r_log": tuned.r_log,
            "jitter_amp": tuned.jitter_amp,
            "tau_p": tuned.tau_p,
        },
        "cost_history": history,
    }


def _budget_fields(budget: Budget) -> dict:
    """The air budget for JSON: g/s (null: none or undefined, with the reason) and basis."""
    if math.isfinite(budget.g_per_s):
        return {"g_per_s": budget.g_per_s, "basis": budget.basis}
    why = "no air budget in [selection]" if budget.reason is None else budget.reason
    return {"g_per_s": None, "g_per_s_reason": why, "basis": budget.basis}


def _front_fields(front: list[Ranked], metric: str, chosen: str | None) -> dict:
    """The Pareto front for JSON: the statistic it trades, its points by air ascending."""
    return {
        "metric": metric,
        "air_metric": AIR,
        "chosen_on_front": None if chosen is None else chosen in {r.name for r in front},
        "points": [
            {
                "name": r.name,
                metric: statistic(r.heldout, metric),
                AIR: r.heldout[AIR].mean,
                "qualified": r.qualified,
            }
            for r in front
        ],
    }


def _choice_lines(
    study: Study, ranked: list[Ranked], chosen: str | None, budget: Budget, front: list[Ranked]
) -> list[str]:
    """Report sentences on the draws, the air budget and the Pareto front."""
    sel = study.selection
    draws = study.scenarios.uncertainty.values()
    lines = [
        "Plant draws (uniform, SI): "
        + ("; ".join(f"{d.key} in [{d.lo:.4g}, {d.hi:.4g}] ({d.source})" for d in draws) or "none")
        + "."
    ]
    if math.isnan(budget.g_per_s):
        lines.append(f"Air budget: undefined ({budget.reason}); no candidate meets it.")
    else:
        over = sum(r.over_budget for r in ranked)
        lines.append(f"Air budget: {budget.basis}; {over} candidates over it.")
    q = f"q{sel.quantile}"
    points = ", ".join(
        f"{r.name} ({r.heldout[AIR].mean:.3g} g/s, {statistic(r.heldout, sel.minimize):.3g})"
        for r in front
    )
    lines.append(
        f"Pareto front of {sel.minimize} against the air rate (candidates meeting every "
        f"requirement but the budget): {points or 'empty'}"
        + (
            ""
            if chosen is None
            else f"; the chosen is {'' if chosen in {r.name for r in front} else 'not '}on it"
        )
        + f". Percentiles shown beside the means: {q} over the held-out runs with a value."
    )
    return lines


def _figures(
    study: Study,
    candidates,
    ranked: list[Ranked],
    chosen,
    out: Path,
    traces,
    budget: Budget,
    front: list[Ranked],
) -> list[Path]:
    """Fig. 9-style traces (first held-out run) of the leading candidates and the baseline,
    sweep heatmaps, the Pareto plot and the Bode plot of the chosen design model."""
    by_name = {c.name: c for c in candidates}
    leading = [r.name for r in ranked if r.qualified][:3]
    shown = list(dict.fromkeys([*leading, study.selection.baseline]))
    figures = [out / "traces.png"]
    report.plot_traces({n: traces[n] for n in shown}, study.scenarios.disturbance_times, figures[0])
    for group in sorted({c.group for c in candidates} - {"candidate", "tuned"}):
        path = out / f"sweep_{group}.png"
        if report.plot_sweep_heatmaps(ranked, group, path):
            figures.append(path)
    figures.append(out / "pareto.png")
    report.plot_pareto(ranked, front, study.selection.minimize, budget.g_per_s, figures[-1])
    figures.append(out / "bode.png")
    report.plot_bode(outer_design(by_name[chosen or study.selection.baseline]).plant, figures[-1])
    return figures
