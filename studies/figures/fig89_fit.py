"""Fig. 8 and Fig. 9 from one parameter set (issue 12, deliverable 5; PLANT.md sec. 3).

A factorial grid of open plant parameters (``[[figure.axis]]`` tables: dotted plant keys
with a unit and equal-length value lists, zipped within an axis, crossed between axes) on
a base plant; for every set both paper experiments run:

* Fig. 9 (paper Sec. V-B): the pressure-aware LQG from beta0 without disturbances, without
  and with the paper's jitter (0.04 bar, 60 flips/s), alpha p2p over the second half of the
  run, the protocol of ``studies.figures.calibration`` part B. Targets: p2p ~ 8 deg
  without jitter (|ln(p2p / 8)| <= ``p2p_log_tolerance``), < 2 deg with it, every run
  balanced.
* Fig. 8 (paper Sec. IV-A, V-A): both bladders track the 0.1 bar staircase of
  ``studies.figures.fig8``, bypass closed, then with each hand tuning of the bypass (a
  throttle of ``bypass_lsbar`` with the compensation eq. (14) = its C, or tuned by hand to
  be exact at a pressure of ``tuned_at_bar``, ``studies.figures.bypass_sweep``; the
  operator keeps the
  tuning with the smallest mean |steady error| over all steps). The paper prints no
  error magnitude, so the size target is a reading: the mean |steady error| without
  bypass at 0.1-0.3 bar at least ``min_error_bar`` (visible against a 0.1 bar step;
  Sec. IV-A: "we cannot correct for small deviations from the pressure set point"). The
  bypass target (Sec. V-A: "the bypass approach improves tracking performance for lower
  pressures, the improvement decreases for higher pressures"): for the kept tuning, the
  relative improvement 1 - e_on / e_off at 0.1-0.3 bar is positive and larger than at
  0.7-1.0 bar.

A set meets all targets when both hold; among those, the one with the best Fig. 9 score
(``calibration.score``) is run again on ``refine_seeds`` fresh seeds, and the summary
states the verdict from those numbers. The Pareto front of Fig. 9 score against the
Fig. 8 error size shows the trade-off where no set meets both.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from pathlib import Path

import numpy as np

from runtime.errors import ConfigError
from runtime.physics.params import check_field
from runtime.units import BAR, LITRE_PER_SECOND_BAR, to_si
from studies.common import load_plant, number_list, pwm_setting, step_config
from studies.figures.bypass_sweep import tuning_factor
from studies.figures.calibration import jitter_pair_runs, pair_stats, score
from studies.figures.fig8 import (
    HIGH_BAND,
    LOW_BAND,
    band_mean,
    bypass_plant,
    simulate_plant_steps,
    staircase,
    step_errors,
)
from studies.figures.jitter_sweep import (
    QUICK_CHUNK,
    QUICK_DURATION,
    design_law,
    loop_config,
    run_batch,
    timing_summary,
)
from synthesis.config import check_number, get_integer, get_number, get_table
from synthesis.plots import pyplot

KEYS = {
    "base",
    "axis",
    "seeds",
    "refine_seeds",
    "refine_top",
    "compare_key",
    "duration_s",
    "beta0_deg",
    "substeps",
    "pwm",
    "chunk",
    "jitter_bar",
    "jitter_flips",
    "target_p2p_deg",
    "p2p_log_tolerance",
    "step_bar",
    "top_bar",
    "hold_s",
    "settle_s",
    "bypass_lsbar",
    "tuned_at_bar",
    "min_error_bar",
}


# ----------------------------------------------------------------------------- settings


def _plant_field(key: str, base, where: str = "figure.axis"):
    """(dataclass, field) of the dotted plant key ``key`` (ConfigError naming ``where``)."""
    group, _, name = key.partition(".")
    cls = type(getattr(base, group, None))
    names = {f.name: f for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else {}
    if group == "provenance" or name not in names:
        raise ConfigError(f"{where}.{key}", "unknown plant parameter (give group.key)")
    return cls, names[name]


def _axes(t: dict, base) -> list[dict[str, list[float]]]:
    """``figure.axis``: tables of dotted keys -> {unit, values}; SI value lists out."""
    axes = t.get("axis")
    if not isinstance(axes, list) or not axes:
        raise ConfigError("figure.axis", "give at least one [[figure.axis]] table")
    out = []
    for i, axis in enumerate(axes):
        where = f"figure.axis[{i}]"
        if not isinstance(axis, dict) or not axis:
            raise ConfigError(where, 'expected a table of "group.key" = { unit, values }')
        lengths, si = set(), {}
        for key, entry in axis.items():
            cls, f = _plant_field(key, base)
            name = f"{where}.{key}"
            if not isinstance(entry, dict) or set(entry) != {"unit", "values"}:
                raise ConfigError(name, "expected { unit = ..., values = [...] }")
            values = entry["values"]
            if not isinstance(values, list) or not values:
                raise ConfigError(f"{name}.values", f"{values!r} is not a non-empty list")
            si[key] = [
                to_si(name, check_number(f"{name}.values", v), entry["unit"], f.metadata["unit"])
                for v in values
            ]
            for v in si[key]:
                check_field(name, cls, f.name, v)
            lengths.add(len(values))
        if len(lengths) != 1:
            raise ConfigError(where, "every key of one axis needs the same number of values")
        out.append(si)
    return out


def validate(settings: dict) -> dict:
    """Grid, run settings and targets; SI out (Pa, s, m^3/(s Pa), rad)."""
    t = get_table({"figure": settings}, "figure", KEYS)
    base_name = t.get("base", "studies/calibrated_plant.toml")
    base = load_plant(base_name)
    target = number_list(t, "target_p2p_deg", lo=0.01, hi=90.0, default=[8.0, 2.0])
    if len(target) != 2:
        raise ConfigError("figure.target_p2p_deg", "give [without jitter, with jitter] in deg")
    out = {
        "base": base_name,
        "axes": _axes(t, base),
        "seeds": get_integer(t, "figure", "seeds", lo=1, hi=64, default=2),
        "refine_seeds": get_integer(t, "figure", "refine_seeds", lo=1, hi=64, default=8),
        "refine_top": get_integer(t, "figure", "refine_top", lo=1, hi=64, default=4),
        "compare_key": t.get("compare_key", "bypass.C_leak"),
        "duration": get_number(t, "figure", "duration_s", lo=2.0, hi=60.0, default=12.0),
        "beta0": np.radians(get_number(t, "figure", "beta0_deg", lo=-20.0, hi=20.0, default=5.0)),
        "substeps": get_integer(t, "figure", "substeps", lo=1, hi=100, default=10),
        "pwm": pwm_setting(t),
        "chunk": get_integer(t, "figure", "chunk", lo=1, hi=4096, default=96),
        "jitter_amp": get_number(t, "figure", "jitter_bar", lo=0.0, hi=0.5, default=0.04) * BAR,
        "jitter_flips": get_number(t, "figure", "jitter_flips", lo=0.0, hi=200.0, default=60.0),
        "target": target,
        "log_tol": get_number(t, "figure", "p2p_log_tolerance", lo=0.01, hi=2.0, default=0.25),
        "step": get_number(t, "figure", "step_bar", lo=0.01, hi=1.0, default=0.1) * BAR,
        "top": get_number(t, "figure", "top_bar", lo=HIGH_BAND[1], hi=2.5, default=1.0) * BAR,
        "hold_s": get_number(t, "figure", "hold_s", lo=0.2, hi=10.0, default=1.0),
        "settle_s": get_number(t, "figure", "settle_s", lo=0.01, hi=5.0, default=0.25),
        "bypass": [
            v * LITRE_PER_SECOND_BAR
            for v in number_list(t, "bypass_lsbar", lo=0.001, hi=2.0, default=[0.1, 0.2, 0.3])
        ],
        "tuned_at": [
            v * BAR for v in number_list(t, "tuned_at_bar", lo=0.01, hi=2.0, default=[0.2])
        ],
        "min_error": get_number(t, "figure", "min_error_bar", lo=0.0, hi=0.5, default=0.01) * BAR,
    }
    if out["settle_s"] >= out["hold_s"]:
        raise ConfigError("figure.settle_s", "must be shorter than hold_s")
    if not isinstance(out["compare_key"], str):
        raise ConfigError("figure.compare_key", "give a dotted plant key such as bypass.C_leak")
    _plant_field(out["compare_key"], base, "figure.compare_key")
    return out


def quick(settings: dict) -> dict:
    """The ends of every axis, one seed, the jitter sweep's run length and call size, 0.6 s
    steps, the refinement on 2 seeds."""

    def ends(axis):
        n = len(next(iter(axis.values())))
        keep = sorted({0, n - 1})
        return {k: [v[i] for i in keep] for k, v in axis.items()}

    return {
        **settings,
        "axes": [ends(a) for a in settings["axes"]],
        "seeds": 1,
        "refine_seeds": 2,
        "refine_top": 1,
        "duration": QUICK_DURATION,
        "chunk": QUICK_CHUNK,
        "hold_s": 0.6,
    }


# ----------------------------------------------------------------------------- compute


def plant_sets(settings: dict) -> list[dict[str, float]]:
    """Every grid point as ``{"group.key": SI value}``."""
    per_axis = [
        [{k: v[i] for k, v in axis.items()} for i in range(len(next(iter(axis.values()))))]
        for axis in settings["axes"]
    ]
    return [
        {k: v for part in combo for k, v in part.items()} for combo in itertools.product(*per_axis)
    ]


def getattr_dotted(plant, key: str) -> float:
    """The plant's value of the dotted key ``group.name`` [SI]."""
    group, _, name = key.partition(".")
    return float(getattr(getattr(plant, group), name))


def _plant(base, values: dict):
    """The base plant with one set's values, provenance dropped (one batch structure)."""
    return dataclasses.replace(base.replace(**values), provenance=())


def fig9_stats(plants, settings: dict, seeds: range) -> tuple[dict, dict]:
    """Fig. 9 pair stats (``calibration.pair_stats``) and score of every plant; timing."""
    law = design_law("lqg-aware")
    runs = [r for p in plants for r in jitter_pair_runs(p, {}, settings, seeds)]
    config = loop_config(settings["duration"], settings["substeps"], settings["pwm"])
    metrics, times = run_batch(runs, law, config, beta0=settings["beta0"], chunk=settings["chunk"])
    stats = pair_stats(metrics, len(plants), len(seeds))
    balanced = (stats["balanced_0"] == 1.0) & (stats["balanced_j"] == 1.0)
    stats["score"] = score(stats["p2p_0"], stats["p2p_j"], balanced, settings["target"])
    stats["fig9_ok"] = (
        balanced
        & (np.abs(np.log(stats["p2p_0"] / settings["target"][0])) <= settings["log_tol"])
        & (stats["p2p_j"] < settings["target"][1])
    )
    return stats, timing_summary(times, len(runs), settings["chunk"])


def bypass_tunings(plant, settings: dict) -> list[tuple[float, float]]:
    """(throttle C, eq. (14) C_bypass) [m^3/(s Pa)]: each throttle with the compensation
    equal to its C and tuned by hand at each pressure of ``tuned_at``
    (``bypass_sweep.tuning_factor``)."""
    factors = [1.0] + [tuning_factor(plant, p) for p in settings["tuned_at"]]
    return [(c, c * k) for c in settings["bypass"] for k in factors]


def fig8_stats(plants, settings: dict, seed: int) -> dict[str, np.ndarray]:
    """Fig. 8 numbers of every plant (one vmapped call over plants x tunings): steady
    errors without bypass, the kept hand tuning (smallest mean |error| over all steps) and
    its relative improvements at low and high pressure."""
    step = step_config(settings["substeps"], settings["pwm"])
    hold = int(round(settings["hold_s"] * step.tick_rate))
    settle = int(round(settings["settle_s"] * step.tick_rate))
    levels, gauge = staircase(settings["step"], settings["top"], hold)
    tunings = [bypass_tunings(p, settings) for p in plants]
    batch, comp = [], []
    for p, tune in zip(plants, tunings, strict=True):
        batch += [bypass_plant(p, 0.0)] + [bypass_plant(p, c) for c, _ in tune]
        comp += [0.0] + [k for _, k in tune]
    p_a, _ = simulate_plant_steps(batch, np.asarray(comp), gauge, step=step, seed=seed)
    err = step_errors(p_a, plants[0].gas.p0, levels, hold, settle) / BAR
    per = 1 + len(tunings[0])
    low = band_mean(err, levels, LOW_BAND).reshape(len(plants), per)
    high = band_mean(err, levels, HIGH_BAND).reshape(len(plants), per)
    overall = np.mean(np.abs(err), axis=1).reshape(len(plants), per)
    pick = 1 + np.argmin(overall[:, 1:], axis=1)
    rows = np.arange(len(plants))
    gain_low = 1.0 - low[rows, pick] / low[:, 0]
    gain_high = 1.0 - high[rows, pick] / high[:, 0]
    chosen = np.array([tunings[i][j - 1] for i, j in zip(rows, pick, strict=True)])
    return {
        "error_off_low_bar": low[:, 0],
        "error_off_high_bar": high[:, 0],
        "error_on_low_bar": low[rows, pick],
        "error_on_high_bar": high[rows, pick],
        "bypass_throttle_lsbar": chosen[:, 0] / LITRE_PER_SECOND_BAR,
        "bypass_comp_lsbar": chosen[:, 1] / LITRE_PER_SECOND_BAR,
        "improvement_low": gain_low,
        "improvement_high": gain_high,
        "fig8_size_ok": low[:, 0] >= settings["min_error"] / BAR,
        "fig8_bypass_ok": (gain_low > 0.0) & (gain_high < gain_low),
        "errors_off_bar": err[::per],
    }


def pareto(cost: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """Indices of the sets no other set beats in both (lower ``cost``, higher ``gain``)."""
    ok = np.isfinite(cost)
    front = [
        i
        for i in np.flatnonzero(ok)
        if not np.any(
            ok & (cost <= cost[i]) & (gain >= gain[i]) & ((cost < cost[i]) | (gain > gain[i]))
        )
    ]
    return np.array(sorted(front, key=lambda i: cost[i]), dtype=int)


def compute(settings: dict, *, seed: int):
    """Columns per grid set; the chosen set, its refined numbers and the front in the summary."""
    t0 = time.perf_counter()
    base = load_plant(settings["base"])
    sets = plant_sets(settings)
    plants = [_plant(base, v) for v in sets]
    s9, timing9 = fig9_stats(plants, settings, range(seed, seed + settings["seeds"]))
    s8 = fig8_stats(plants, settings, seed)
    all_ok = s9["fig9_ok"] & s8["fig8_size_ok"] & s8["fig8_bypass_ok"]
    keys = sorted({k for v in sets for k in v})
    columns = {k: np.array([v[k] for v in sets]) for k in keys}
    columns |= {f"fig9_{k}": v for k, v in s9.items() if k != "fig9_ok"}
    columns |= {k: v for k, v in s8.items() if k != "errors_off_bar"}
    columns |= {"fig9_ok": s9["fig9_ok"], "all_ok": all_ok}
    cost = np.where(np.isfinite(s9["score"]), s9["score"], np.nan)
    front = pareto(cost, s8["error_off_low_bar"])
    chosen, refined, timing_r = None, [], None
    ok = np.flatnonzero(all_ok)
    top = [int(i) for i in ok[np.argsort(s9["score"][ok], kind="stable")][: settings["refine_top"]]]
    if top:
        fresh = range(seed + 100, seed + 100 + settings["refine_seeds"])
        again, timing_r = fig9_stats([plants[i] for i in top], settings, fresh)
        refined = [
            {"index": i, **{k: _plain(v[j]) for k, v in again.items()}} for j, i in enumerate(top)
        ]
        # the best refined score among the refined sets that still meet Fig. 9
        rank = sorted(refined, key=lambda r: (not r["fig9_ok"], r["score"]))
        chosen = rank[0]["index"]

    def row(i: int) -> dict:
        return {k: _plain(v[i]) for k, v in columns.items()}

    by = settings["compare_key"]
    groups = sorted({v.get(by, getattr_dotted(base, by)) for v in sets})
    values = np.array([v.get(by, getattr_dotted(base, by)) for v in sets])
    by_value = []
    for g in groups:
        pick = values == g
        best = s8["error_off_low_bar"][pick & s9["fig9_ok"]]
        sub = np.flatnonzero(pick)
        by_value.append(
            {
                "value": float(g),
                "sets": int(pick.sum()),
                "fig9_ok_sets": int((pick & s9["fig9_ok"]).sum()),
                "all_ok_sets": int((pick & all_ok).sum()),
                "best_fig8_error_among_fig9_ok_bar": float(best.max()) if best.size else None,
                "pareto_front": [
                    row(int(sub[i])) for i in pareto(cost[sub], s8["error_off_low_bar"][sub])
                ],
            }
        )
    summary = {
        "base": settings["base"],
        "sets": len(sets),
        "targets": {
            "fig9_p2p_deg": settings["target"],
            "fig9_p2p_log_tolerance": settings["log_tol"],
            "fig8_min_error_low_bar": settings["min_error"] / BAR,
            "fig8_low_band_bar": LOW_BAND,
            "fig8_high_band_bar": HIGH_BAND,
        },
        "fig9_ok_sets": int(s9["fig9_ok"].sum()),
        "fig8_size_ok_sets": int(s8["fig8_size_ok"].sum()),
        "fig8_bypass_ok_sets": int(s8["fig8_bypass_ok"].sum()),
        "all_ok_sets": int(all_ok.sum()),
        "best_fig8_error_among_fig9_ok_bar": (
            float(s8["error_off_low_bar"][s9["fig9_ok"]].max()) if s9["fig9_ok"].any() else None
        ),
        "pareto_front": [row(int(i)) for i in front],
        "by": {"key": by, "groups": by_value},
        "refined": refined,
        "chosen": None if chosen is None else {**row(chosen), "index": chosen},
        "chosen_errors_off_bar": None if chosen is None else s8["errors_off_bar"][chosen],
        "chosen_refined": next((r for r in refined if r["index"] == chosen), None),
        "met": bool(
            chosen is not None and next(r for r in refined if r["index"] == chosen)["fig9_ok"]
        ),
        "seeds": settings["seeds"],
        "refine_seeds": settings["refine_seeds"],
        "duration_s": settings["duration"],
        "hold_s": settings["hold_s"],
        "timing": {"fig9": timing9, "refine": timing_r, "wall_s": time.perf_counter() - t0},
    }
    return columns, summary


def _plain(value):
    """A numpy scalar as a plain float or bool (JSON)."""
    return bool(value) if isinstance(value, np.bool_ | bool) else float(value)


# ----------------------------------------------------------------------------- plot


def plot(columns: dict, summary: dict, path: Path) -> None:
    """Fig. 9 score against the Fig. 8 error without bypass per set; filled: bypass
    observation met; the size target as a line, the fronts and the chosen set marked."""
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(7.5, 5.5), constrained_layout=True)
    s = np.where(np.isfinite(columns["fig9_score"]), columns["fig9_score"], np.nan)
    e = columns["error_off_low_bar"] * 1e3
    leak = columns.get("bypass.C_leak", np.zeros_like(s)) / LITRE_PER_SECOND_BAR
    for k, c in enumerate(sorted(set(leak))):
        pick = leak == c
        ok = pick & columns["fig8_bypass_ok"]
        label = f"leak {c:g} l/(s bar)"
        ax.scatter(s[ok], e[ok], color=f"C{k}", s=30, label=f"{label}, bypass trend met")
        ax.scatter(s[pick & ~ok], e[pick & ~ok], facecolor="none", edgecolor=f"C{k}", s=30,
                   label=f"{label}, not met")  # fmt: skip
    by = summary["by"]["key"]
    for k, group in enumerate(summary["by"]["groups"]):
        front = group["pareto_front"]
        ax.plot([r["fig9_score"] for r in front], [1e3 * r["error_off_low_bar"] for r in front],
                "-", color=f"C{k}", lw=0.8, alpha=0.7)  # fmt: skip
    front = summary["pareto_front"]
    ax.plot([r["fig9_score"] for r in front], [1e3 * r["error_off_low_bar"] for r in front],
            "k--", lw=0.8, label=f"Pareto front (lines: per {by})")  # fmt: skip
    if summary["chosen"] is not None:
        c = summary["chosen"]
        ax.plot([c["fig9_score"]], [1e3 * c["error_off_low_bar"]], "r*", ms=16, label="chosen")
    ax.axhline(summary["targets"]["fig8_min_error_low_bar"] * 1e3, color="0.5", lw=0.8)
    ax.set_xlabel("Fig. 9 score |ln(p2p/8)| + max(0, ln(p2p_j/2)) (0: on target)")
    ax.set_ylabel("Fig. 8 mean |error| without bypass, 0.1-0.3 bar [mbar]")
    ax.set_title(f"{summary['sets']} plant sets on {Path(summary['base']).stem}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.savefig(path, dpi=110)
    plt.close(fig)
