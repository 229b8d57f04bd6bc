"""Paper Fig. 9: balancing with disturbances at 2, 4.7 and 8 s, with and without jitter.

The comparison machinery runs the chosen candidates of a comparison study (by default
``studies/paper.toml``: the paper's LQG and the pressure-aware LQG, each without and with
the paper's jitter of 0.04 bar, 60 flips/s) on its scenario (beta0, kicks to the pendulum
rate at the disturbance times) over ``seeds`` noise seeds of the nominal plant
(``synthesis.evaluate.evaluate_candidate``). The summary gives per candidate whether every
run balanced, when runs fell, and the alpha limit cycle peak-to-peak over the steady window
(1.5 s after the last disturbance to the end); the picture shows the first seed's alpha,
beta and Delta p as in Fig. 9. ``params`` may list several plants (e.g. the reference and
the calibrated one); every candidate runs on each.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from runtime.errors import ConfigError
from runtime.units import BAR
from studies.common import REPO, load_plant
from synthesis.config import get_integer, get_table
from synthesis.evaluate import evaluate_candidate, run_set
from synthesis.metrics import FALL_ANGLE
from synthesis.plots import pyplot
from synthesis.study import load_study

KEYS = {"study", "candidates", "seeds", "params"}
DEFAULT_CANDIDATES = ["paper-lqg", "paper-lqg-jitter", "aware-lqg", "aware-lqg-jitter"]
STEADY_AFTER = 1.5  # s after the last disturbance: start of the limit-cycle window (metrics)


def _study_path(value) -> Path:
    """A comparison study TOML (relative to the repository root)."""
    if not isinstance(value, str) or not value:
        raise ConfigError("figure.study", f"{value!r}: give a comparison study path")
    path = Path(value) if Path(value).is_absolute() else REPO / value
    if not path.is_file():
        raise ConfigError("figure.study", f"{value!r}: file not found")
    return path


def _plant_list(value) -> list[str]:
    """``figure.params``: one plant or a list; "study" (the study's), "reference" or a TOML."""
    plants = value if isinstance(value, list) else [value]
    if not plants:
        raise ConfigError("figure.params", "give at least one plant")
    for p in plants:
        if p != "study":
            load_plant(p)
    if len(set(plants)) != len(plants):
        raise ConfigError("figure.params", "plants must be unique")
    return plants


def validate(settings: dict) -> dict:
    """``study`` (path), ``candidates`` (names in it), ``seeds``, ``params`` (one plant or
    a list: "study" keeps the study's plant, else "reference" or a plant TOML)."""
    t = get_table({"figure": settings}, "figure", KEYS)
    path = _study_path(t.get("study", "studies/paper.toml"))
    try:
        study = load_study(path)
    except ConfigError as exc:
        raise ConfigError("figure.study", str(exc)) from None
    names = t.get("candidates", DEFAULT_CANDIDATES)
    known = [c.name for c in study.candidates]
    if not isinstance(names, list) or not names or any(n not in known for n in names):
        raise ConfigError("figure.candidates", f"{names!r}: choose names among {known}")
    if len(set(names)) != len(names):
        raise ConfigError("figure.candidates", "names must be unique")
    return {
        "study": str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path),
        "candidates": names,
        "seeds": get_integer(t, "figure", "seeds", lo=1, hi=64, default=4),
        "params": _plant_list(t.get("params", "study")),
    }


def quick(settings: dict) -> dict:
    """One seed."""
    return {**settings, "seeds": 1}


def _study(settings: dict, plant: str, seed: int):
    """The comparison study on ``plant`` with ``seeds`` train seeds, no parameter draws."""
    study = load_study(_study_path(settings["study"]))
    sc = dataclasses.replace(study.scenarios, train_seeds=settings["seeds"], train_draws=0)
    study = dataclasses.replace(study, scenarios=sc, seed=seed)
    base = study.plant if plant == "study" else load_plant(plant)
    # without provenance (jit metadata) the plants share one compilation per law
    return dataclasses.replace(study, plant=dataclasses.replace(base, provenance=()))


def tag(plant: str) -> str:
    """Short name of a plant setting: "study", "reference" or the file's stem."""
    return plant if plant in ("study", "reference") else Path(plant).stem


def _candidate_summary(metrics: dict) -> dict:
    """Balanced (all runs), per-run alpha p2p [deg] (None if fell) and fall times [s]."""
    balanced = metrics["balanced_rate"] == 1.0
    p2p = [float(v) if b else None for v, b in zip(metrics["alpha_p2p_deg"], balanced, strict=True)]
    return {
        "balanced": bool(balanced.all()),
        "balanced_rate": float(balanced.mean()),
        "alpha_p2p_deg": p2p,
        "alpha_p2p_deg_mean": float(np.mean(metrics["alpha_p2p_deg"])) if balanced.all() else None,
        "fell_time_s": [
            None if b else float(t) for t, b in zip(metrics["fell_time_s"], balanced, strict=True)
        ],
        "beta_rms_deg_mean": float(np.mean(metrics["beta_rms_deg"])) if balanced.all() else None,
        "air_g_mean": float(np.mean(metrics["air_g"])),
    }


def _jitter_effect(per: dict) -> dict:
    """For each design with a ``-jitter`` twin: alpha p2p without / with [deg] and the ratio."""
    out = {}
    for name in per:
        twin = per.get(f"{name}-jitter")
        if twin is None:
            continue
        without, with_ = per[name]["alpha_p2p_deg_mean"], twin["alpha_p2p_deg_mean"]
        ratio = with_ / without if without and with_ is not None else None
        out[name] = {"without_deg": without, "with_deg": with_, "ratio": ratio}
    return out


def _evaluate(study, names: list[str], prefix: str):
    """Columns (first seed's traces, ``prefix:name:`` keys) and per-candidate summaries."""
    runs = run_set(study, "train")
    by_name = {c.name: c for c in study.candidates}
    columns, per = {}, {}
    for name in names:
        ev = evaluate_candidate(study, by_name[name], runs)
        tr = ev.trace
        columns["t"] = tr["t"]
        columns[f"{prefix}:{name}:alpha_deg"] = np.degrees(tr["alpha"])
        columns[f"{prefix}:{name}:beta_deg"] = np.degrees(tr["beta"])
        columns[f"{prefix}:{name}:dp_bar"] = (tr["p_a"] - tr["p_b"]) / BAR
        columns[f"{prefix}:{name}:dp_des_bar"] = (tr["p_a_des"] - tr["p_b_des"]) / BAR
        per[name] = _candidate_summary(ev.metrics)
    return columns, per, runs.seeds


def compute(settings: dict, *, seed: int):
    """Every candidate on every plant over the seeds; the first seed's traces as columns."""
    columns, plants = {}, {}
    for plant in settings["params"]:
        study = _study(settings, plant, seed)
        cols, per, seeds = _evaluate(study, settings["candidates"], tag(plant))
        columns |= cols
        plants[tag(plant)] = {"candidates": per, "jitter_effect": _jitter_effect(per)}
    sc = study.scenarios
    summary = {
        "plants": plants,
        "paper": {"alpha_p2p_deg_without_jitter": 8.0, "alpha_p2p_deg_with_jitter": "< 2"},
        "disturbance_times_s": sc.disturbance_times,
        "kick_deg_s": float(np.degrees(sc.kick)),
        "beta0_deg": float(np.degrees(sc.beta0)),
        "steady_window_s": [max(sc.disturbance_times, default=0.0) + STEADY_AFTER, study.duration],
        "seeds": seeds,
        "study": settings["study"],
        "params": settings["params"],
    }
    return columns, summary


def _title(name: str, s: dict) -> str:
    if s["balanced"]:
        return f"{name}: balanced, alpha p2p {s['alpha_p2p_deg_mean']:.1f} deg (mean of seeds)"
    fell = [t for t in s["fell_time_s"] if t is not None]
    return f"{name}: FELL ({len(fell)}/{len(s['fell_time_s'])} runs, first at {min(fell):.2f} s)"


def plot(columns: dict, summary: dict, path: Path) -> None:
    """One row per plant and candidate: alpha, beta [deg] (left), Delta p, Delta p_des [bar]."""
    plt = pyplot()

    rows = [(p, n) for p, v in summary["plants"].items() for n in v["candidates"]]
    fig, axes = plt.subplots(
        len(rows),
        2,
        figsize=(15, 2.4 * len(rows) + 0.6),
        sharex=True,
        squeeze=False,
        constrained_layout=True,
    )
    t = columns["t"]
    lim = np.degrees(FALL_ANGLE)
    for (ax, ax_p), (plant, name) in zip(axes, rows, strict=True):
        key = f"{plant}:{name}"
        ax.plot(t, np.clip(columns[f"{key}:alpha_deg"], -lim, lim), "C0", lw=0.9, label=r"$\alpha$")
        ax.plot(t, np.clip(columns[f"{key}:beta_deg"], -lim, lim), "C1", lw=0.9, label=r"$\beta$")
        ax.axvspan(*summary["steady_window_s"], color="0.9", zorder=0)
        ax.set_ylabel("angle [deg]")
        s = summary["plants"][plant]["candidates"][name]
        ax.set_title(f"[{plant}] " + _title(name, s), fontsize=10, loc="left")
        ax.legend(loc="upper right", fontsize=8, ncol=2)
        ax_p.plot(t, columns[f"{key}:dp_des_bar"], "0.6", lw=0.7, label=r"$\Delta p_{des}$")
        ax_p.plot(t, columns[f"{key}:dp_bar"], "C2", lw=0.9, label=r"$\Delta p$")
        ax_p.set_ylabel(r"$\Delta p$ [bar]")
        ax_p.legend(loc="upper right", fontsize=8, ncol=2)
        for a in (ax, ax_p):
            for td in summary["disturbance_times_s"]:
                a.axvline(td, color="k", ls=":", lw=0.8)
            if s["fell_time_s"][0] is not None:  # the plotted first seed fell
                a.axvline(s["fell_time_s"][0], color="r", lw=1.0)
            a.grid(alpha=0.3)
    for a in axes[-1]:
        a.set_xlabel("time [s] (dotted: disturbances; red: fall; grey: limit-cycle window)")
    fig.savefig(path, dpi=100)
    plt.close(fig)
