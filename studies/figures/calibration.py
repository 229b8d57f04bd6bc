"""Calibration (PLANT.md sec. 3): which plausible plant / implementation shows the paper's
phenomena, a balancing LQG with an alpha limit cycle near 8 deg peak-to-peak without
jitter and under 2 deg with the paper's jitter (0.04 bar, 60 flips/s)?

Part A, the paper's LQG (``lqg-paper``: designed for an instantaneous inner loop) on each
base plant of ``plants``, over what the implementation may have differed in: the inner-loop
time constant tau_p, the motion-capture latency, the computation delay (0 or 1 tick of
200 Hz), and how eq. (4)'s T = 6 ms is read: a mechanical delay on top of the latency, or
the whole delay from measured Delta p to captured alpha (then the arm's own delay is
T - latency). Each combination runs without and with the jitter; next to the nonlinear
result stands the spectral radius of the linear sampled loop (eq. (7), first-order inner
loop, the total delay as an input delay; < 1 is stable).

Part B, the pressure-aware LQG (``lqg-aware``) over a factorial grid of the open plant
parameters (arm delay, LuGre Fs/Fc scale, dead band a0/a1, valve C, bladder V0/V1; the
controller's valve and bladder models follow the plant, as after identification). Score
of a set: |ln(p2p_0 / 8 deg)| + max(0, ln(p2p_j / 2 deg)) over its seeds' mean limit
cycles without (0) and with (j) jitter, infinite unless every run balanced; the
``refine_top`` best sets are run again on ``refine_seeds`` fresh seeds and ranked on those.

Every run: 12 s from beta0 without disturbances, alpha p2p over the second half
(``synthesis.metrics``), the batched runner of ``studies.figures.jitter_sweep``.
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np
from scipy.optimize import brentq

from runtime import paper
from runtime.control.pressure import default_pressure_params
from runtime.errors import ConfigError
from runtime.units import BAR, LITRE_PER_SECOND_BAR
from studies.common import load_plant, number_list, pwm_setting
from studies.figures.jitter_sweep import (
    LOG_TICKS,
    QUICK_CHUNK,
    QUICK_DURATION,
    Run,
    design_law,
    finite_mean,
    loop_config,
    run_batch,
    timing_summary,
)
from synthesis.config import get_integer, get_number, get_table
from synthesis.lqg import (
    base_model,
    closed_loop_matrix,
    inner_loop_plant,
    spectral_radius,
    with_computation_delay,
)
from synthesis.plots import pyplot

PAPER_T = paper.TRANSPORT_DELAY  # s, eq. (4)
TICK = 1.0 / paper.INNER_RATE_HZ  # s, one 200 Hz tick (computation delay unit)
KEYS = {
    "plants",
    "seeds",
    "duration_s",
    "beta0_deg",
    "substeps",
    "pwm",
    "chunk",
    "jitter_bar",
    "jitter_flips",
    "target_p2p_deg",
    "paper_tau_p_ms",
    "paper_mocap_latency_ms",
    "paper_compute_delay_ticks",
    "paper_delay_includes_latency",
    "aware_base",
    "aware_arm_delay_ms",
    "aware_friction_scale",
    "aware_dead_band",
    "aware_valve_C_lsbar",
    "aware_bladder_l",
    "refine_top",
    "refine_seeds",
}


# ----------------------------------------------------------------------------- settings


def _pairs(t: dict, name: str, lo: tuple, hi: tuple) -> list[tuple[float, float]]:
    """``figure.<name>``: a non-empty list of [x, y] pairs within [lo, hi] per component."""
    values = t.get(name)
    if not isinstance(values, list) or not values:
        raise ConfigError(f"figure.{name}", f"{values!r} is not a non-empty list of pairs")
    out = []
    for v in values:
        if not isinstance(v, list) or len(v) != 2:
            raise ConfigError(f"figure.{name}", f"{v!r} is not a pair [x, y]")
        out.append(
            tuple(
                get_number({name: x}, "figure", name, lo=a, hi=b)
                for x, a, b in zip(v, lo, hi, strict=True)
            )
        )
    return out


def _ticks(t: dict) -> list[int]:
    """``figure.paper_compute_delay_ticks``: integers in [0, 4] (200 Hz ticks)."""
    values = t.get("paper_compute_delay_ticks", [0, 1])
    bad = (
        not isinstance(values, list)
        or not values
        or any(isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 4 for v in values)
    )
    if bad:
        raise ConfigError("figure.paper_compute_delay_ticks", f"{values!r}: integers in [0, 4]")
    return values


def _flags(t: dict, name: str) -> list[bool]:
    """``figure.<name>``: a non-empty list of true/false."""
    values = t.get(name, [False, True])
    if not isinstance(values, list) or not values or any(not isinstance(v, bool) for v in values):
        raise ConfigError(f"figure.{name}", f"{values!r} is not a non-empty list of true/false")
    return values


def _plants(t: dict) -> list[str]:
    plants = t.get("plants", ["reference"])
    if not isinstance(plants, list) or not plants:
        raise ConfigError("figure.plants", f"{plants!r} is not a non-empty list of plant files")
    for p in plants:
        load_plant(p)
    return plants


def validate(settings: dict) -> dict:
    """All grids and run settings (SI out: s, Pa, m^3/(s Pa), m^3, m^3/rad)."""
    t = get_table({"figure": settings}, "figure", KEYS)
    ms = 1e-3
    target = number_list(t, "target_p2p_deg", lo=0.01, hi=90.0, default=[8.0, 2.0])
    if len(target) != 2:
        raise ConfigError("figure.target_p2p_deg", "give [without jitter, with jitter] in deg")
    out = {
        "plants": _plants(t),
        "seeds": get_integer(t, "figure", "seeds", lo=1, hi=64, default=4),
        "duration": get_number(t, "figure", "duration_s", lo=2.0, hi=60.0, default=12.0),
        "beta0": np.radians(get_number(t, "figure", "beta0_deg", lo=-20.0, hi=20.0, default=5.0)),
        "substeps": get_integer(t, "figure", "substeps", lo=1, hi=100, default=10),
        "pwm": pwm_setting(t),
        "chunk": get_integer(t, "figure", "chunk", lo=1, hi=4096, default=192),
        "jitter_amp": get_number(t, "figure", "jitter_bar", lo=0.0, hi=0.5, default=0.04) * BAR,
        "jitter_flips": get_number(t, "figure", "jitter_flips", lo=0.0, hi=200.0, default=60.0),
        "target": target,
        "tau_p": [v * ms for v in number_list(t, "paper_tau_p_ms", lo=1.0, hi=200.0)],
        "latency": [v * ms for v in number_list(t, "paper_mocap_latency_ms", lo=0.0, hi=5.0)],
        "compute_delay": _ticks(t),
        "includes_latency": _flags(t, "paper_delay_includes_latency"),
        "aware_base": t.get("aware_base", "reference"),
        "arm_delay": [v * ms for v in number_list(t, "aware_arm_delay_ms", lo=0.0, hi=10.0)],
        "friction_scale": number_list(t, "aware_friction_scale", lo=0.01, hi=10.0),
        "dead_band": _pairs(t, "aware_dead_band", (0.0, 0.0), (0.5, 200.0)),
        "valve_C": [
            v * LITRE_PER_SECOND_BAR for v in number_list(t, "aware_valve_C_lsbar", lo=0.05, hi=5.0)
        ],
        "bladder": [
            (v0 * 1e-3, v1 * 1e-3)
            for v0, v1 in _pairs(t, "aware_bladder_l", (0.01, 0.0), (2.0, 1.0))
        ],
        "refine_top": get_integer(t, "figure", "refine_top", lo=0, hi=64, default=6),
        "refine_seeds": get_integer(t, "figure", "refine_seeds", lo=1, hi=64, default=8),
    }
    load_plant(out["aware_base"])
    return out


def quick(settings: dict) -> dict:
    """First plant; tau_p ends, one latency, computation delay 1; the ends of every aware
    axis; one seed; the best 2 refined on 2 seeds; run length and call size of the jitter
    sweep's quick mode (one shared compilation)."""

    def ends(values):
        return list(dict.fromkeys([values[0], values[-1]]))

    return {
        **settings,
        "plants": settings["plants"][:1],
        "seeds": 1,
        "duration": QUICK_DURATION,
        "chunk": QUICK_CHUNK,
        "tau_p": ends(settings["tau_p"]),
        "latency": settings["latency"][:1],
        "compute_delay": [1],
        "includes_latency": settings["includes_latency"][:1],
        **{
            k: ends(settings[k])
            for k in ("arm_delay", "friction_scale", "dead_band", "valve_C", "bladder")
        },
        "refine_top": 2,
        "refine_seeds": 2,
    }


# ----------------------------------------------------------------------------- part A


def linear_radius(tau_p: float, delay: float) -> float:
    """Spectral radius of the paper LQG with eq. (7) behind a first-order inner loop
    (tau_p [s]) and an input delay [s], sampled exactly at 50 Hz (< 1: stable)."""
    law = design_law("lqg-paper")
    whole = int(np.floor(delay / law.dt + 1e-12))
    plant = inner_loop_plant(
        base_model("paper"), tau_p=tau_p, delay=delay - whole * law.dt, dt=law.dt
    )
    for _ in range(whole):
        plant = with_computation_delay(plant)
    return spectral_radius(closed_loop_matrix(plant, law))


def max_stable_tau_p(delay: float) -> float | None:
    """The tau_p [s] at which the linear loop with this total delay [s] turns unstable as
    tau_p grows from 0.1 ms (100 ms if it stays stable; None if unstable already)."""
    grid = np.geomspace(1e-4, 0.1, 40)
    stable = [linear_radius(t, delay) < 1.0 for t in grid]
    if not stable[0]:
        return None
    if all(stable):
        return float(grid[-1])
    k = stable.index(False)
    return float(brentq(lambda t: linear_radius(t, delay) - 1.0, grid[k - 1], grid[k]))


def linear_stability(rows: list[dict]) -> list[dict]:
    """``max_stable_tau_p`` for no delay, 1 ms and every total delay of the part A rows."""
    delays = sorted({0.0, 0.001, *(round(r["total_delay"], 9) for r in rows)})
    return [{"total_delay": d, "max_stable_tau_p": max_stable_tau_p(d)} for d in delays]


def _paper_cases(settings: dict) -> list[dict]:
    """Part A combinations: plant, tau_p, latency, arm delay, computation delay [s, ticks]."""
    cases = []
    for plant, tau, lat, cd in itertools.product(
        settings["plants"], settings["tau_p"], settings["latency"], settings["compute_delay"]
    ):
        delays = sorted({PAPER_T - lat if inc else PAPER_T for inc in settings["includes_latency"]})
        for delay in delays:
            cases.append(
                {
                    "plant": plant,
                    "tau_p": tau,
                    "latency": lat,
                    "arm_delay": delay,
                    "compute_delay_ticks": cd,
                }
            )
    return cases


def jitter_pair_runs(plant, pressure_changes: dict, settings: dict, seeds: range) -> list[Run]:
    """Without and with jitter, each over ``seeds``: 2 * len(seeds) runs."""
    return [
        Run(
            plant,
            default_pressure_params(
                plant, jitter_amp=a, jitter_flips=settings["jitter_flips"], **pressure_changes
            ),
            s,
        )
        for a in (0.0, settings["jitter_amp"])
        for s in seeds
    ]


def pair_stats(metrics: dict, n: int, seeds: int) -> dict[str, np.ndarray]:
    """(n,) balanced rates and mean alpha p2p [deg] without (0) and with (j) jitter."""
    shaped = {k: v.reshape(n, 2, seeds) for k, v in metrics.items()}
    p2p, bal = shaped["alpha_p2p_deg"], shaped["balanced_rate"]
    return {
        "balanced_0": bal[:, 0].mean(axis=1),
        "balanced_j": bal[:, 1].mean(axis=1),
        "p2p_0": finite_mean(p2p[:, 0], 1),
        "p2p_j": finite_mean(p2p[:, 1], 1),
        "air_0": shaped["air_g"][:, 0].mean(axis=1),
        "air_j": shaped["air_g"][:, 1].mean(axis=1),
    }


def run_paper(settings: dict, seed: int) -> tuple[list[dict], dict]:
    """Part A rows (one per combination) and the batch timings per computation delay."""
    law = design_law("lqg-paper")
    cases = _paper_cases(settings)
    seeds = range(seed, seed + settings["seeds"])
    rows, timing = [], {}
    for cd in settings["compute_delay"]:
        group = [c for c in cases if c["compute_delay_ticks"] == cd]
        runs = []
        for c in group:
            plant = load_plant(c["plant"]).replace(
                **{"sensors.mocap_latency": c["latency"], "arm.delay": c["arm_delay"]}
            )
            runs += jitter_pair_runs(plant, {"tau_p": c["tau_p"]}, settings, seeds)
        config = loop_config(settings["duration"], settings["substeps"], settings["pwm"], cd)
        metrics, t = run_batch(runs, law, config, beta0=settings["beta0"], chunk=settings["chunk"])
        timing[f"compute_delay_{cd}"] = timing_summary(t, len(runs), settings["chunk"])
        stats = pair_stats(metrics, len(group), settings["seeds"])
        for i, c in enumerate(group):
            total = c["arm_delay"] + c["latency"] + TICK * cd
            rows.append(
                {
                    **c,
                    "total_delay": total,
                    "linear_radius": linear_radius(c["tau_p"], total),
                    **{k: float(v[i]) for k, v in stats.items()},
                }
            )
    return rows, timing


# ----------------------------------------------------------------------------- part B


AWARE_AXES = ("arm_delay", "friction_scale", "dead_band", "valve_C", "bladder")


def aware_plant(base, arm_delay, friction_scale, dead_band, valve_C, bladder):
    """The base plant with one set of the open parameters (SI; friction scales Fs, Fc)."""
    f = base.friction
    return base.replace(
        **{
            "arm.delay": arm_delay,
            "friction.Fs": f.Fs * friction_scale,
            "friction.Fc": f.Fc * friction_scale,
            "valve.a0": dead_band[0],
            "valve.a1": dead_band[1],
            "valve.C": valve_C,
            "bladder.V0": bladder[0],
            "bladder.V1": bladder[1],
        }
    )


def score(p2p_0, p2p_j, balanced, target) -> np.ndarray:
    """|ln(p2p_0 / target_0)| + max(0, ln(p2p_j / target_1)); inf unless all balanced."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.abs(np.log(p2p_0 / target[0])) + np.maximum(0.0, np.log(p2p_j / target[1]))
    return np.where(balanced & np.isfinite(s), s, np.inf)


def _aware_stats(sets, settings, seeds: range, law) -> tuple[dict, dict]:
    """Pair stats and batch timing of the aware LQG over the plant sets (tuples of
    AWARE_AXES values)."""
    chunk = settings["chunk"]
    base = load_plant(settings["aware_base"])
    runs = [r for v in sets for r in jitter_pair_runs(aware_plant(base, *v), {}, settings, seeds)]
    config = loop_config(settings["duration"], settings["substeps"], settings["pwm"])
    metrics, times = run_batch(runs, law, config, beta0=settings["beta0"], chunk=chunk)
    stats = pair_stats(metrics, len(sets), len(seeds))
    balanced = (stats["balanced_0"] == 1.0) & (stats["balanced_j"] == 1.0)
    stats["score"] = score(stats["p2p_0"], stats["p2p_j"], balanced, settings["target"])
    return stats, timing_summary(times, len(runs), chunk)


def run_aware(settings: dict, seed: int):
    """Part B: grid columns (refined numbers NaN where not refined) and batch timings.

    Every call holds ``chunk`` runs (padded), so the refinement reuses the grid's
    compilation."""
    law = design_law("lqg-aware")
    sets = list(itertools.product(*(settings[a] for a in AWARE_AXES)))
    seeds = range(seed, seed + settings["seeds"])
    stats, timing = _aware_stats(sets, settings, seeds, law)
    timing = {"grid": timing}
    order = np.argsort(stats["score"], kind="stable")
    top = [int(i) for i in order[: settings["refine_top"]] if np.isfinite(stats["score"][i])]
    refined = {k: np.full(len(sets), np.nan) for k in ("p2p_0", "p2p_j", "score")}
    if top:
        fresh = range(seed + 100, seed + 100 + settings["refine_seeds"])
        again, timing["refine"] = _aware_stats([sets[i] for i in top], settings, fresh, law)
        for k in refined:
            refined[k][top] = again[k]
    columns = {
        "arm_delay_ms": np.array([v[0] for v in sets]) * 1e3,
        "friction_scale": np.array([v[1] for v in sets]),
        "a0": np.array([v[2][0] for v in sets]),
        "a1_s_per_kg": np.array([v[2][1] for v in sets]),
        "valve_C_lsbar": np.array([v[3] for v in sets]) / LITRE_PER_SECOND_BAR,
        "V0_l": np.array([v[4][0] for v in sets]) * 1e3,
        "V1_l_per_rad": np.array([v[4][1] for v in sets]) * 1e3,
        **{f"alpha_{k}_deg" if k.startswith("p2p") else k: v for k, v in stats.items()},
        **{
            f"refined_alpha_{k}_deg" if k.startswith("p2p") else f"refined_{k}": v
            for k, v in refined.items()
        },
    }
    return columns, timing


def _best(columns: dict) -> dict | None:
    """The grid row with the smallest refined score (or coarse score if none refined)."""
    key = "refined_score" if np.isfinite(columns["refined_score"]).any() else "score"
    s = np.where(np.isfinite(columns[key]), columns[key], np.inf)
    if not np.isfinite(s).any():
        return None
    i = int(np.argmin(s))
    return {k: float(v[i]) for k, v in columns.items()}


def compute(settings: dict, *, seed: int):
    """Part B grid as columns; part A rows, the best set and timings in the summary."""
    t0 = time.perf_counter()
    paper_rows, timing_a = run_paper(settings, seed)
    columns, timing_b = run_aware(settings, seed)
    summary = {
        "paper_lqg": paper_rows,
        "paper_lqg_linear_stability": linear_stability(paper_rows),
        "paper_lqg_balanced_cases": sum(r["balanced_0"] == 1.0 for r in paper_rows),
        "paper_lqg_balanced_with_jitter_cases": sum(r["balanced_j"] == 1.0 for r in paper_rows),
        "aware_best": _best(columns),
        "aware_base": settings["aware_base"],
        "target_p2p_deg": settings["target"],
        "jitter": {
            "amp_bar": settings["jitter_amp"] / BAR,
            "flips_per_s": settings["jitter_flips"],
        },
        "seeds": settings["seeds"],
        "refine_seeds": settings["refine_seeds"],
        "duration_s": settings["duration"],
        "steady_window_s": [settings["duration"] / 2, settings["duration"]],
        "timing": {"paper": timing_a, "aware": timing_b, "wall_s": time.perf_counter() - t0},
    }
    return columns, summary


# ----------------------------------------------------------------------------- plot


def _cell_text(row: dict) -> str:
    """'p2p without / with jitter' [deg] ('fell' where a run fell) and the linear radius."""

    def one(bal, p2p):
        return f"{p2p:.0f}" if bal == 1.0 else ("fell" if bal == 0.0 else f"{p2p:.0f}*")

    without = one(row["balanced_0"], row["p2p_0"])
    return f"{without} / {one(row['balanced_j'], row['p2p_j'])}\nr={row['linear_radius']:.2f}"


P2P_SCALE = 30.0  # deg, top of the part A colour scale


def _plot_paper(ax, rows: list[dict], plant: str):
    """Part A for one plant: rows (latency, arm delay, computation delay) x columns tau_p;
    returns the image (for the colour bar)."""
    import matplotlib.pyplot as plt

    taus = sorted({r["tau_p"] for r in rows})
    keys = sorted({(r["latency"], r["arm_delay"], r["compute_delay_ticks"]) for r in rows})
    image = np.full((len(keys), len(taus)), np.nan)
    for r in rows:
        i, j = (
            keys.index((r["latency"], r["arm_delay"], r["compute_delay_ticks"])),
            taus.index(r["tau_p"]),
        )
        image[i, j] = r["p2p_0"] if r["balanced_0"] == 1.0 else np.nan
        dark = r["balanced_0"] == 1.0 and r["p2p_0"] > 0.5 * P2P_SCALE
        ax.text(j, i, _cell_text(r), ha="center", va="center", fontsize=8,
                color="w" if dark else "k")  # fmt: skip
    cmap = plt.get_cmap("viridis_r").with_extremes(bad="0.85")
    mesh = ax.imshow(image, cmap=cmap, vmin=0.0, vmax=P2P_SCALE, aspect="auto")
    ax.set_xticks(range(len(taus)), [f"{1e3 * t:g}" for t in taus])
    ax.set_yticks(
        range(len(keys)),
        [f"lat {1e3 * a:g}, arm {1e3 * d:g} ms, cd {c}" for a, d, c in keys],
        fontsize=8,
    )
    ax.set_xlabel(r"inner-loop $\tau_p$ [ms]")
    ax.set_title(
        f"paper LQG on {Path(plant).stem}: alpha p2p [deg], no jitter / jitter\n"
        "(* some seeds fell; r: linear spectral radius, > 1 unstable)",
        fontsize=9,
    )
    return mesh


def _plot_aware(ax, columns: dict, summary: dict) -> None:
    """Part B: p2p without vs with jitter per set; colour = dead band, size = friction."""
    ok = np.isfinite(columns["score"])
    bands = sorted(set(zip(columns["a0"], columns["a1_s_per_kg"], strict=True)), reverse=True)
    for k, (a0, a1) in enumerate(bands):
        pick = ok & (columns["a0"] == a0) & (columns["a1_s_per_kg"] == a1)
        ax.scatter(
            columns["alpha_p2p_0_deg"][pick],
            columns["alpha_p2p_j_deg"][pick],
            s=12 + 40 * columns["friction_scale"][pick],
            color=f"C{k}",
            alpha=0.6,
            label=f"a0 = {a0:g}, a1 = {a1:g} s/kg",
        )
    ref = np.isfinite(columns["refined_score"])
    ax.plot(
        columns["refined_alpha_p2p_0_deg"][ref],
        columns["refined_alpha_p2p_j_deg"][ref],
        "k+",
        ms=10,
        label=f"refined ({summary['refine_seeds']} fresh seeds)",
    )
    t0, tj = summary["target_p2p_deg"]
    ax.plot([t0], [tj], "r*", ms=16, label=f"paper: {t0:g} / {tj:g} deg")
    best = summary["aware_best"]
    if best is not None:
        b0, bj = best["refined_alpha_p2p_0_deg"], best["refined_alpha_p2p_j_deg"]
        ax.annotate("best", (b0, bj), (b0 * 1.6, bj * 1.6), arrowprops={"arrowstyle": "->"})
    from matplotlib.ticker import NullFormatter

    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis, key in ((ax.xaxis, "alpha_p2p_0_deg"), (ax.yaxis, "alpha_p2p_j_deg")):
        values = columns[key][ok]
        ticks = [t for t in LOG_TICKS if values.min() / 1.3 <= t <= values.max() * 1.3]
        axis.set_ticks(ticks, [f"{t:g}" for t in ticks])
        axis.set_minor_formatter(NullFormatter())
    ax.set_xlabel(r"$\alpha$ p2p without jitter [deg]")
    ax.set_ylabel(r"$\alpha$ p2p with jitter [deg]")
    n_fell = int((~ok).sum())
    ax.set_title(
        f"pressure-aware LQG, {ok.size} plant sets ({n_fell} with a fall not shown);\n"
        "marker size: friction scale",
        fontsize=9,
    )
    ax.grid(which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")


def plot(columns: dict, summary: dict, path: Path) -> None:
    """Part A tables (one per base plant) and the part B scatter."""
    plt = pyplot()

    plants = list(dict.fromkeys(r["plant"] for r in summary["paper_lqg"]))
    fig, axes = plt.subplots(
        1, len(plants) + 1, figsize=(6.2 * (len(plants) + 1), 6.2), constrained_layout=True
    )
    for ax, plant in zip(axes, plants, strict=False):
        mesh = _plot_paper(ax, [r for r in summary["paper_lqg"] if r["plant"] == plant], plant)
    fig.colorbar(
        mesh,
        ax=axes[: len(plants)],
        label="alpha p2p without jitter [deg] (grey: a seed fell)",
        shrink=0.8,
    )
    _plot_aware(axes[-1], columns, summary)
    fig.savefig(path, dpi=100)
    plt.close(fig)
