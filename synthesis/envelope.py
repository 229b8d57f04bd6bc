"""Disturbance-envelope studies (``[study] kind = "envelope"``): how hard a kick each
candidate recovers from.

The study file is a comparison study (``synthesis.study``: plant, scenarios, candidates,
sweeps) without ``[selection]`` and tuning, plus an ``[envelope]`` table::

    [envelope]
    disturbance = "kick"        # "kick": pendulum rate; "push": arm rate
    levels = { value = [60, 90, 120, 180, 240, 300], unit = "deg/s" }  # ascending
    required = 0.95             # share of held-out runs that must stay up
    target = { value = 180, unit = "deg/s" }   # optional: the level asked for
    baseline = "aware-lqg"      # the candidate every MPC candidate is compared with

Every candidate runs on the held-out runs (seeds x plant draws) at each level (the level
replaces ``[scenarios] kick`` or ``push`` at every disturbance time). A candidate's
envelope is the largest level up to which every level keeps ``required`` of its runs up
(None when the first already fails). The summary says which level makes every candidate
fail (or that the sweep did not reach one), whether the target is met, where each MPC
candidate beats the baseline LQG and by how much, and the linear-model reachability bound
(:mod:`synthesis.reachability`, causal: :func:`kick_timing`) for the level no controller
could exceed on the design model. ``--quick``:
2 held-out seeds, no draws, the study's own candidates (no sweep points), and three
levels: the first, the target (when it is one of the levels) and the last.
"""

from __future__ import annotations

import dataclasses
import html
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.progress import Progress

from runtime.errors import ConfigError
from runtime.fileio import json_ready, write_json
from synthesis.candidates import du_max, model_delay, outer_design
from synthesis.config import check_number, get_choice, get_quantity, get_quantity_list, show
from synthesis.evaluate import evaluate_candidate, loop_config, run_set
from synthesis.mpc import input_bounds
from synthesis.plots import pyplot
from synthesis.reachability import (
    ALPHA_RATE_STATE,
    BETA_RATE_STATE,
    KickTiming,
    impulse_bound,
)
from synthesis.report import img_tag
from synthesis.study import Study, study_from_mapping

DISTURBANCES = {"kick": ("kick", BETA_RATE_STATE), "push": ("push", ALPHA_RATE_STATE)}
PLURAL = {"kick": "kicks", "push": "pushes"}
ENVELOPE_KEYS = {"disturbance", "levels", "required", "target", "baseline"}
REACH_SECONDS = 4.0  # s over which the reachability LP keeps the arm inside its stops


@dataclass(frozen=True)
class Envelope:
    """The ``[envelope]`` table (SI): levels [rad/s] ascending, required share (0, 1],
    target [rad/s] or None, baseline candidate name."""

    disturbance: str
    levels: tuple[float, ...]
    required: float
    target: float | None
    baseline: str


def load_envelope(data: dict, *, base_dir: Path, quick: bool) -> tuple[Study, Envelope]:
    """Validate an envelope study (see the module docstring); ConfigError names the key."""
    table = data.get("envelope")
    if not isinstance(table, dict):
        raise ConfigError(
            "envelope", f"an envelope study needs an [envelope] table, got {show(table)}"
        )
    extra = set(table) - ENVELOPE_KEYS
    if extra:
        raise ConfigError(
            f"envelope.{sorted(extra)[0]}", f"unknown key; allowed: {sorted(ENVELOPE_KEYS)}"
        )
    if "selection" in data:
        raise ConfigError(
            "selection", "an envelope study ranks by its envelope; remove [selection]"
        )
    if data.get("tuning", {}).get("enabled", False) is not False:
        raise ConfigError("tuning.enabled", "an envelope study does not tune; remove [tuning]")
    disturbance = get_choice(table, "envelope", "disturbance", tuple(DISTURBANCES), default="kick")
    field = DISTURBANCES[disturbance][0]
    if field in data.get("scenarios", {}):
        raise ConfigError(
            f"scenarios.{field}", f"the [envelope] levels set the {field}; remove scenarios.{field}"
        )
    levels = get_quantity_list(table, "envelope", "levels", "rad/s", lo=0.0, hi=10.0)
    if not levels or any(b <= a for a, b in zip(levels, levels[1:], strict=False)):
        raise ConfigError(
            "envelope.levels", f"{show(table.get('levels'))}: give ascending, distinct levels"
        )
    required = check_number("envelope.required", table.get("required", 0.95), lo=0.0, hi=1.0)
    if not required > 0.0:
        raise ConfigError("envelope.required", "must be > 0 (a share of held-out runs, e.g. 0.95)")
    baseline = table.get("baseline")
    names = [c.get("name") for c in data.get("candidate", []) if isinstance(c, dict)]
    if not isinstance(baseline, str) or baseline not in names:
        raise ConfigError(
            "envelope.baseline", f"{show(baseline)} is not a [[candidate]]; candidates: {names}"
        )
    target = (
        get_quantity(table, "envelope", "target", "rad/s", lo=0.0, hi=10.0)
        if "target" in table
        else None
    )
    rest = {k: v for k, v in data.items() if k not in ("envelope", "tuning")}
    study_table = {k: v for k, v in rest.get("study", {}).items() if k != "kind"}
    rest.update(study=study_table, selection={"minimize": "recovery_s", "baseline": baseline})
    study = study_from_mapping(rest, base_dir=base_dir, quick=quick)
    if quick:
        kept_levels = {levels[0], levels[-1]} | (
            {target} & set(levels) if target is not None else set()
        )
        levels = tuple(sorted(kept_levels))
        kept = tuple(c for c in study.candidates if c.group == "candidate")
        study = dataclasses.replace(study, candidates=kept)
    return study, Envelope(disturbance, tuple(levels), required, target, baseline)  # fmt: skip


def envelope_of(levels, rates, required: float) -> float | None:
    """Largest level up to which every level's rate is >= ``required``; None if the first fails."""
    best = None
    for level, rate in zip(levels, rates, strict=True):
        if not rate >= required:
            break
        best = level
    return best


def _deg(value: float | None) -> float | None:
    """rad/s -> deg/s, rounded to 1e-9 (a level given in deg/s reads back as given)."""
    return None if value is None else round(math.degrees(value), 9)


def kick_timing(study: Study, candidate) -> KickTiming:
    """The loop's timing of the study's first disturbance (it meets the balanced plant at
    rest, the LP's start) against ``candidate``'s design model (see :class:`KickTiming`)."""
    config = loop_config(study)
    rate = config.step.tick_rate
    tick = int(round(study.scenarios.disturbance_times[0] * rate))
    return KickTiming(
        dt=config.outer_every / rate,
        phase=(tick % config.outer_every) / rate,
        capture_latency=study.plant.sensors.mocap_latency,
        compute_delay=config.compute_delay_ticks / rate,
        transport_delay=study.plant.arm.delay,
        model_delay=model_delay(candidate),
    )


def reach_fields(study: Study, spec: Envelope) -> dict:
    """The linear-model bound on the baseline's design model, with and without arm travel,
    for the input range and valve slew of the source after the scenario's supply drop (the
    nominal source without one). ``bound_deg_s``: causal (:class:`KickTiming`: the inputs
    decided before a measurement shows the kick are held at 0); the ``..._same_tick_...``
    keys: the looser bound in which the input of the kick's own tick already responds."""
    baseline = next(c for c in study.candidates if c.name == spec.baseline)
    result = outer_design(baseline)
    law, plant = result.law, study.plant
    if study.scenarios.supply_drop is not None:
        plant = plant.replace(**{"supply.p_src": study.scenarios.supply_drop[1]})
    u_max = input_bounds("eq15", p0=plant.gas.p0, p_src=plant.supply.p_src)[1]
    slew = du_max(plant, law.dt)
    steps = int(round(REACH_SECONDS / law.dt))
    travel = plant.arm.alpha_stop
    timing = kick_timing(study, baseline)
    entry = timing.transition(result.plant.A)
    common = {"state": DISTURBANCES[spec.disturbance][1], "u_max": u_max, "steps": steps}

    def bound(alpha_max: float, start) -> float:
        return math.degrees(
            impulse_bound(law.A_d, law.B_d, du_max=slew, alpha_max=alpha_max, entry=start, **common)
        )

    return {
        "model": f"pressure-aware design model of {spec.baseline} ({law.A_d.shape[0]} states)",
        "u_max": u_max,
        "du_max_per_tick": slew,
        "alpha_max_deg": math.degrees(travel),
        "horizon_s": REACH_SECONDS,
        "kick_timing": {
            "held_inputs": timing.held,
            "entry_ms": 1e3 * timing.entry,
            "phase_ms": 1e3 * timing.phase,
            "capture_latency_ms": 1e3 * timing.capture_latency,
            "compute_delay_ms": 1e3 * timing.compute_delay,
            "transport_delay_ms": 1e3 * timing.transport_delay,
            "model_delay_ms": 1e3 * timing.model_delay,
        },
        "bound_deg_s": bound(travel, entry),
        "bound_without_arm_travel_deg_s": bound(1e3, entry),
        "bound_same_tick_deg_s": bound(travel, None),
        "bound_same_tick_without_arm_travel_deg_s": bound(1e3, None),
    }


def run_envelope(study: Study, spec: Envelope, out: Path, *, show_progress: bool = True) -> dict:
    """Evaluate every candidate at every level; write ``summary.json``, ``envelope.png`` and
    ``report.html`` under ``out``; return the summary."""
    t0 = time.perf_counter()
    runs = run_set(study, "heldout")
    rows = []
    with Progress(disable=not show_progress, transient=True) as progress:
        task = progress.add_task("envelope", total=len(study.candidates) * len(spec.levels))
        for c in study.candidates:
            rows.append(_candidate_row(study, spec, c, runs, lambda: progress.advance(task)))
    summary = _summary(study, spec, rows, len(runs.labels))
    summary["timings"] = {"total_s": time.perf_counter() - t0}
    summary = json_ready(summary)
    write_json(out / "summary.json", summary)
    plot_envelope(summary, out / "envelope.png")
    _write_html(out / "report.html", study, summary, out / "envelope.png")
    return summary


def _candidate_row(study: Study, spec: Envelope, c, runs, on_level) -> dict:
    """One candidate at every level: runs up, shares, largest beta peak, the runs that fell
    per plant (which draw sets the envelope), envelope; ``on_level()`` after each level."""
    field = DISTURBANCES[spec.disturbance][0]
    plant_of = np.array([i for _, i in runs.labels])
    balanced, peaks, fell = [], [], []
    for level in spec.levels:
        scenarios = dataclasses.replace(study.scenarios, **{field: level})
        m = evaluate_candidate(dataclasses.replace(study, scenarios=scenarios), c, runs).metrics
        balanced.append(int(np.sum(m["balanced_rate"])))
        down = plant_of[m["balanced_rate"] < 1.0]
        fell.append([int(np.sum(down == i)) for i in range(len(runs.plants))])
        peak = m["beta_peak_deg"][np.isfinite(m["beta_peak_deg"])]
        peaks.append(float(np.max(peak)) if peak.size else None)
        on_level()
    n = len(runs.labels)
    rates = [b / n for b in balanced]
    edge = envelope_of(spec.levels, rates, spec.required)
    row = {
        "name": c.name,
        "design": c.design,
        "group": c.group,
        "balanced_runs": balanced,
        "rates": rates,
        "beta_peak_deg_max": peaks,
        "fell_by_plant": fell,  # per level, runs that fell per plant (0: nominal, then draws)
        "envelope_deg_s": _deg(edge),
    }
    if edge is None:
        row["envelope_deg_s_reason"] = (
            f"{rates[0]:.0%} of the held-out runs stay up at the first level, "
            f"{_deg(spec.levels[0]):g} deg/s"
        )
    return row


def _summary(study: Study, spec: Envelope, rows: list[dict], n_runs: int) -> dict:
    levels = [_deg(v) for v in spec.levels]
    need = spec.required
    ranked = sorted(  # largest envelope first, then the most runs up over all levels
        rows,
        key=lambda r: (
            -(r["envelope_deg_s"] if r["envelope_deg_s"] is not None else -1.0),
            -sum(r["balanced_runs"]),
        ),
    )
    best = ranked[0]
    all_fail = next(
        (lv for i, lv in enumerate(levels) if all(r["rates"][i] < need for r in rows)), None
    )
    out: dict = {
        "kind": "envelope",
        "study": study.name,
        "disturbance": spec.disturbance,
        "levels_deg_s": levels,
        "required_rate": need,
        "held_out_runs": n_runs,
        "candidates": ranked,
        "best": best["name"] if best["envelope_deg_s"] is not None else None,
        "best_envelope_deg_s": best["envelope_deg_s"],
        "all_fail_level_deg_s": all_fail,
        "reachability": reach_fields(study, spec),
        "comparison": _comparison(spec, rows, levels),
    }
    if out["best"] is None:
        out["best_reason"] = "no candidate keeps the required share up at the first level"
    if all_fail is None:
        out["all_fail_level_deg_s_reason"] = (
            f"some candidate keeps {need:.0%} up at every level up to {levels[-1]:g} deg/s; "
            "extend the levels"
        )
    times = ", ".join(f"{t:g}" for t in study.scenarios.disturbance_times)
    sentences = [
        f"{len(rows)} candidates, {n_runs} held-out runs per level, "
        f"{PLURAL[spec.disturbance]} at {times} s"
    ]
    if out["best"] is None:
        sentences.append(f"no candidate keeps {need:.0%} of its runs up at {levels[0]:g} deg/s")
    else:
        sentences.append(
            f"largest envelope: {best['name']} up to {best['envelope_deg_s']:g} deg/s "
            f"({need:.0%} of the held-out runs up at every level up to it)"
        )
    sentences.append(
        f"at {all_fail:g} deg/s every candidate fails"
        if all_fail is not None
        else out["all_fail_level_deg_s_reason"]
    )
    if spec.target is not None:
        target = _deg(spec.target)
        met = [
            r["name"]
            for r in rows
            if r["envelope_deg_s"] is not None and r["envelope_deg_s"] >= target
        ]
        out.update(target_deg_s=target, target_met=bool(met), target_met_by=met)
        reach = out["reachability"]["bound_deg_s"]
        sentences.append(
            f"target {target:g} deg/s: "
            + (f"met by {', '.join(met)}" if met else "met by none")
            + "; the linear-model reachability bound (input range, valve slew, arm travel, "
            + f"the inputs blind to the kick held) is {reach:.0f} deg/s, so "
            + (
                "no controller can recover from it on that model"
                if reach < target
                else "those limits do not exclude it"
            )
        )
    out["verdict"] = "; ".join(sentences)
    return out


def _comparison(spec: Envelope, rows: list[dict], levels: list[float]) -> list[dict]:
    """Every MPC candidate (linear or nonlinear) against the baseline: envelope gain and the
    levels it differs."""
    base = next(r for r in rows if r["name"] == spec.baseline)
    out = []
    for r in rows:
        if r["design"] not in ("mpc", "nmpc") or r is base:
            continue
        diffs = [
            {"level_deg_s": lv, "mpc_rate": a, "baseline_rate": b, "difference": a - b}
            for lv, a, b in zip(levels, r["rates"], base["rates"], strict=True)
            if a != b
        ]
        edge, edge_b = r["envelope_deg_s"], base["envelope_deg_s"]
        gain = None if edge is None or edge_b is None else edge - edge_b
        out.append(
            {
                "mpc": r["name"],
                "baseline": base["name"],
                "envelope_gain_deg_s": gain,
                "levels": diffs,
            }
        )
    return out


def plot_envelope(summary: dict, path: Path) -> None:
    """Share of held-out runs that stay up against the level, one line per candidate (the
    study's own candidates and the five best sweep points), the required share dashed."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.8), constrained_layout=True)
    levels = summary["levels_deg_s"]
    shown = [r for r in summary["candidates"] if r["group"] == "candidate"]
    shown += [r for r in summary["candidates"] if r["group"] != "candidate"][:5]
    for r in shown:
        style = "-" if r["design"] == "mpc" else "--"
        ax.plot(levels, r["rates"], style, marker="o", ms=3, label=r["name"])
    ax.axhline(summary["required_rate"], color="k", lw=0.8, ls=":", label="required")
    if "target_deg_s" in summary:
        ax.axvline(summary["target_deg_s"], color="C3", lw=0.8, ls=":", label="target")
    reach = summary["reachability"]["bound_deg_s"]
    if reach is not None and reach <= 1.2 * levels[-1]:
        ax.axvline(reach, color="k", lw=1.0, label="reachability bound (linear model)")
    ax.set_xlabel(f"{summary['disturbance']} [deg/s] at each disturbance")
    ax.set_ylabel("held-out runs that stay up")
    ax.set_ylim(-0.03, 1.03)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write_html(path: Path, study: Study, summary: dict, figure: Path) -> None:
    levels = summary["levels_deg_s"]
    head = "".join(f"<th>{lv:g}</th>" for lv in levels)
    rows = []
    for r in summary["candidates"]:
        cells = "".join(f"<td>{b}</td>" for b in r["balanced_runs"])
        edge = r["envelope_deg_s"]
        shown = "–" if edge is None else f"{edge:g}"
        rows.append(f"<tr><td>{html.escape(r['name'])}</td><td>{shown}</td>{cells}</tr>")
    reach = summary["reachability"]
    text = (
        f"Reachability (linear model, {html.escape(reach['model'])}): "
        f"|u| &le; {reach['u_max']:g}, |&Delta;u| &le; {reach['du_max_per_tick']:.3g} per "
        f"tick, |&alpha;| &le; {reach['alpha_max_deg']:g} deg over {reach['horizon_s']:g} s, "
        f"the {reach['kick_timing']['held_inputs']} input(s) decided before a measurement "
        f"shows the kick held: no input recovers from more than {reach['bound_deg_s']:.0f} "
        f"deg/s ({reach['bound_without_arm_travel_deg_s']:.0f} deg/s without the arm-travel "
        f"bound; {reach['bound_same_tick_deg_s']:.0f} deg/s if the kick's own tick could "
        "respond)."
    )
    title = f"Envelope {html.escape(study.name)}"
    path.write_text(
        f"""<!doctype html><html><head><meta charset="utf-8"><title>{title}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1400px}}table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:3px 6px;text-align:right}}td:first-child{{text-align:left}}
img{{max-width:100%}}</style></head><body>
<h1>Disturbance envelope: {html.escape(study.name)}</h1>
<p>{html.escape(summary["verdict"])}.</p><p>{text}</p>
<h2>Held-out runs that stay up, of {summary["held_out_runs"]}, per level [deg/s]</h2>
<table><tr><th>candidate</th><th>envelope [deg/s]</th>{head}</tr>{"".join(rows)}</table>
<h2>Recovery rate vs {html.escape(summary["disturbance"])}</h2><figure>{img_tag(figure)}</figure>
</body></html>"""
    )
