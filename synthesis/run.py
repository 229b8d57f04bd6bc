"""``synthesize run``: evaluate a study's candidates, tune, rank, report and emit.

Stages: (1) optional gradient tuning of the ``tuning.base`` candidate on the train runs;
(2) every candidate (sweep points and the tuned one included) on the train and the
held-out runs; (3) ranking on held-out runs; (4) figures, ``report.html`` and
``metrics.parquet``; (5) the chosen candidate replayed through the runtime's numpy loop
and written as an artifact to ``OUT/controller``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.progress import Progress

from runtime.loop import RunOptions
from runtime.tables import write_parquet
from synthesis import report
from synthesis.candidates import outer_design, plant_for, pressure_loop
from synthesis.emit import emit
from synthesis.evaluate import evaluate_candidate, run_set, step_config
from synthesis.select import Ranked, rank
from synthesis.study import EMITTABLE, METRICS, Candidate, Study
from synthesis.tune import tune

TABLE_COLUMNS = (
    "balanced_rate",
    "alpha_p2p_deg",
    "beta_rms_deg",
    "beta_peak_deg",
    "recovery_s",
    "air_g",
    "p_track_rms_bar",
    "pulses_per_s",
    "p_peak_bar",
)
REPLAY_SECONDS = 3.0


@dataclass(frozen=True)
class StudyResult:
    ranked: list[Ranked]
    chosen: str | None
    timings: dict[str, float]
    replay_max_dbeta: float | None
    bar: dict


def _metrics_table(results: dict[str, dict[str, dict[str, np.ndarray]]], labels, groups) -> dict:
    cols: dict[str, list] = {"candidate": [], "group": [], "set": [], "seed": [], "plant": []}
    cols.update({m: [] for m in (*METRICS, "status")})
    for which, per_candidate in results.items():
        if not per_candidate:
            continue
        for name, metrics in per_candidate.items():
            for i, (seed, plant) in enumerate(labels[which]):
                cols["candidate"].append(name)
                cols["group"].append(groups[name])
                cols["set"].append(which)
                cols["seed"].append(seed)
                cols["plant"].append(plant)
                for m in (*METRICS, "status"):
                    cols[m].append(float(metrics[m][i]))
    return {k: np.asarray(v) for k, v in cols.items()}


def _bar(ranked: list[Ranked], chosen: str | None, baseline: str) -> dict:
    """The issue's bar: chosen vs the paper's controller on held-out runs."""
    by_name = {r.name: r for r in ranked}
    base = by_name[baseline].heldout
    out = {"baseline": baseline, "baseline_balanced_rate": base["balanced_rate"].mean}
    if chosen is None:
        out["verdict"] = "no candidate met the requirements"
        return out
    best = by_name[chosen].heldout
    for metric in ("alpha_p2p_deg", "recovery_s", "air_g"):
        out[f"chosen_{metric}"] = best[metric].mean
        out[f"baseline_{metric}"] = base[metric].mean
    if base["balanced_rate"].mean < 1.0:
        fell = 100 * (1 - base["balanced_rate"].mean)
        out["verdict"] = (
            f"the baseline falls in {fell:.0f}% of held-out runs, so its limit cycle and "
            "recovery are undefined there; the chosen controller balances in all"
        )
    else:
        better = (
            best["alpha_p2p_deg"].mean < base["alpha_p2p_deg"].mean
            and best["recovery_s"].mean <= base["recovery_s"].mean
            and best["air_g"].mean <= base["air_g"].mean
        )
        out["verdict"] = (
            "chosen beats the baseline"
            if better
            else "chosen does not beat the baseline on every count"
        )
    return out


def run_study(study: Study, out: Path, *, seed: int, show_progress: bool = True) -> StudyResult:
    """Run ``study`` and write everything under ``out`` (a staging directory)."""
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    sets = {"train": run_set(study, "train"), "heldout": run_set(study, "heldout")}
    candidates: list[Candidate] = list(study.candidates)
    with Progress(disable=not show_progress, transient=True) as progress:
        if study.tuning.enabled:
            task = progress.add_task("tuning", total=study.tuning.iterations)
            t0 = time.perf_counter()
            base = next(c for c in candidates if c.name == study.tuning.base)
            tuned, history = tune(
                study, base, sets["train"], on_step=lambda: progress.advance(task)
            )
            candidates.append(tuned)
            timings["tuning_s"] = time.perf_counter() - t0
            timings["tuning_cost_first_last"] = [history[0], history[-1]]
        results: dict[str, dict[str, dict[str, np.ndarray]]] = {"train": {}, "heldout": {}}
        traces: dict[str, dict[str, np.ndarray]] = {}
        task = progress.add_task("evaluating", total=(1 if study.quick else 2) * len(candidates))
        first_call: dict[str, float] = {}
        t0 = time.perf_counter()
        which_sets = ("heldout",) if study.quick else ("train", "heldout")
        for c in candidates:
            for which in which_sets:
                t1 = time.perf_counter()
                evaluation = evaluate_candidate(study, c, sets[which])
                results[which][c.name] = evaluation.metrics
                if which == "heldout":
                    traces[c.name] = evaluation.trace
                first_call.setdefault(c.design, time.perf_counter() - t1)
                progress.advance(task)
        timings["evaluation_s"] = time.perf_counter() - t0
        timings["first_call_per_design_s"] = first_call  # includes compilation
    groups = {c.name: c.group for c in candidates}
    ranked = rank(results["heldout"], groups, study.selection)
    designs = {c.name: c.design for c in candidates}
    emittable = [x.name for x in ranked if x.qualified and designs[x.name] in EMITTABLE]
    chosen = emittable[0] if emittable else None
    best = next((x.name for x in ranked if x.qualified), None)
    labels = {w: s.labels for w, s in sets.items() if results[w]}
    write_parquet(_metrics_table(results, labels, groups), out / "metrics.parquet")
    t0 = time.perf_counter()
    figures = _figures(study, candidates, ranked, chosen, out, traces)
    timings["report_s"] = time.perf_counter() - t0
    replay_dbeta = None
    if chosen is not None:
        t0 = time.perf_counter()
        c = next(c for c in candidates if c.name == chosen)
        metrics = {m: ranked[0].heldout[m].mean for m in METRICS}
        _, replay = emit(
            out / "controller",
            name=c.name,
            law=outer_design(c).law,
            pressure=pressure_loop(c, study.plant),
            plant=plant_for(c, study.plant),
            step=step_config(study),
            compute_delay_ticks=1,
            seed=seed,
            options=RunOptions(duration=REPLAY_SECONDS, beta0=study.scenarios.beta0),
            metrics=metrics,
        )
        replay_dbeta = replay.max_abs_dbeta
        timings["emit_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start
    bar = _bar(ranked, chosen, study.selection.baseline)
    lines = [
        f"Study {study.name}: {len(candidates)} candidates, {len(sets['train'].labels)} train and "
        f"{len(sets['heldout'].labels)} held-out runs each, {study.duration:g} s, {study.pwm} PWM, "
        f"{study.substeps} sub-steps per tick.",
        f"Chosen: {chosen or 'none (no candidate met the requirements)'}."
        + (
            f" (Ranked first: {best}, an MPC; the runtime artifact holds LQG laws only.)"
            if best is not None and best != chosen
            else ""
        ),
        f"Against the paper's controller ({bar['baseline']}): {bar['verdict']}.",
        f"Total time {timings['total_s']:.1f} s (evaluation {timings['evaluation_s']:.1f} s; "
        "first call per law shape, compilation included: "
        f"{', '.join(f'{k} {v:.1f} s' for k, v in first_call.items())}).",
    ]
    if replay_dbeta is not None:
        lines.append(
            f"Runtime replay of the chosen controller: max |dbeta| = {replay_dbeta:.2e} rad over "
            f"{REPLAY_SECONDS:g} s."
        )
    report.write_html(
        out / "report.html",
        title=f"Study {study.name}",
        summary_lines=lines,
        ranked=ranked,
        figures=figures,
        columns=TABLE_COLUMNS,
    )
    return StudyResult(ranked, chosen, timings, replay_dbeta, bar)


def _figures(
    study: Study, candidates, ranked: list[Ranked], chosen, out: Path, traces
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
    report.plot_pareto(ranked, figures[-1])
    figures.append(out / "bode.png")
    report.plot_bode(outer_design(by_name[chosen or study.selection.baseline]).plant, figures[-1])
    return figures
