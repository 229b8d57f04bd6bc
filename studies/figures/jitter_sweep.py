"""Jitter sweep (paper Sec. IV-B, V-B): jitter amplitude x flip frequency against the arm's
limit cycle and the air used.

Every cell (amplitude, flips per second) runs ``seeds`` noise seeds of the closed loop
(outer LQG from ``synthesis.candidates``, the 200 Hz pressure loop with the binary jitter,
nonlinear plant, resolved PWM) from beta0 with no disturbance; the limit cycle is the
alpha peak-to-peak over the second half of the run (``synthesis.metrics``). The runs are
grouped into chunks of ``chunk`` runs, each one vmapped call of one compiled function over
(pressure-loop parameters x seeds): ``PressureLoopParams`` is a pytree whose jitter
amplitude and flip rate are leaves. The flips are sampled by the 200 Hz loop, so rates
above 100 flips/s alias.

Also holds the batched closed-loop runner the calibration study reuses.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from runtime.control.pressure import PressureLoopParams, default_pressure_params
from runtime.physics.params import PlantParams
from runtime.physics.plant import initial_state
from runtime.units import BAR
from studies.common import load_plant, number_list, pwm_setting, step_config
from synthesis.candidates import outer_design
from synthesis.closed_loop import LoopConfig, lqg_outer, simulate_closed_loop, standard_noise
from synthesis.config import get_choice, get_integer, get_number, get_table
from synthesis.evaluate import stack
from synthesis.metrics import MetricWindows, run_metrics
from synthesis.plots import pyplot
from synthesis.study import CANDIDATE_DESIGNS, Candidate

KEYS = {
    "params",
    "design",
    "jitter_bar",
    "jitter_flips",
    "seeds",
    "duration_s",
    "beta0_deg",
    "substeps",
    "pwm",
    "chunk",
}
LOG_TICKS = (0.5, 1, 1.5, 2, 3, 5, 8, 10, 20, 30, 50, 100)  # deg, labelled log-scale ticks
QUICK_CHUNK = 18  # runs per call in --quick mode (calibration's quick mode uses it too, so
# the two share one compilation of the aware-LQG batch within a process)
QUICK_DURATION = 8.0  # s, run length in --quick mode (same reason)


# ----------------------------------------------------------------------------- runner


@dataclass(frozen=True)
class Run:
    """One closed-loop run: the plant, its 200 Hz loop settings and the noise seed."""

    plant: PlantParams
    pressure: PressureLoopParams
    seed: int


@partial(jax.jit, static_argnames=("config", "windows"))
def _chunk(plants, pressures, keys, outer, s0, config, windows):
    """Metrics of a vmapped chunk of runs (no disturbances)."""
    kicks = jnp.zeros(config.n_ticks)

    def one(plant, pressure, key):
        noise = standard_noise(key, config)
        tr = simulate_closed_loop(plant, pressure, outer, s0, noise, kicks, config)
        m = run_metrics(
            tr.x,
            tr.duty,
            tr.p_des,
            windows,
            p0=plant.gas.p0,
            alpha_limit=plant.arm.alpha_stop,
            p_limit=pressure.p_max,
        )
        m["status"] = tr.status.astype(jnp.float64)
        return m

    return jax.vmap(one)(plants, pressures, keys)


def loop_config(duration: float, substeps: int, pwm: str, compute_delay_ticks: int = 1):
    """50 Hz outer loop over ``duration`` [s] with the study integration settings."""
    return LoopConfig(
        step=step_config(substeps, pwm),
        compute_delay_ticks=compute_delay_ticks,
        n_outer=int(round(duration * 50)),
    )


def run_batch(runs: list[Run], law, config: LoopConfig, *, beta0: float, chunk: int):
    """Metrics (dict of (len(runs),) arrays) of every run, ``chunk`` runs per vmapped call.

    The last chunk is padded with copies of its last run, and the plants' provenance (pytree
    metadata) is dropped, so every call has the same structure and shapes and the function
    compiles once, whatever files the plants came from. Also returns the wall times of the
    calls [s] (the first includes compilation).
    """
    windows = MetricWindows(
        rate=config.step.tick_rate, n_ticks=config.n_ticks, disturbance_ticks=()
    )
    s0 = initial_state(runs[0].plant, config.step, xp=jnp, beta=beta0)
    outer = lqg_outer(law)
    parts, times = [], []
    for start in range(0, len(runs), chunk):
        part = runs[start : start + chunk]
        part = part + [part[-1]] * (chunk - len(part))
        keys = jnp.stack([jax.random.PRNGKey(r.seed) for r in part])
        t0 = time.perf_counter()
        out = _chunk(
            stack([dataclasses.replace(r.plant, provenance=()) for r in part]),
            stack([r.pressure for r in part]),
            keys,
            outer,
            s0,
            config,
            windows,
        )
        parts.append({k: np.asarray(v) for k, v in out.items()})
        times.append(time.perf_counter() - t0)
    metrics = {k: np.concatenate([p[k] for p in parts])[: len(runs)] for k in parts[0]}
    return metrics, times


def timing_summary(times: list[float], n_runs: int, chunk: int) -> dict:
    """Wall times: first call (with compilation), the others, and runs per second after it."""
    rest = times[1:]
    per_chunk = float(np.mean(rest)) if rest else times[0]
    return {
        "runs": n_runs,
        "chunk": chunk,
        "calls": len(times),
        "first_call_s": times[0],
        "compile_s_estimate": max(times[0] - per_chunk, 0.0) if rest else None,
        "other_calls_mean_s": float(np.mean(rest)) if rest else None,
        "runs_per_s_after_compile": chunk / per_chunk if rest else None,
        "batch_total_s": float(np.sum(times)),
    }


def design_law(design: str):
    """The outer law of a study candidate with this design and default settings."""
    return outer_design(Candidate(name=design, design=design)).law


# ----------------------------------------------------------------------------- study


def validate(settings: dict) -> dict:
    """Grid (jitter_bar [bar], jitter_flips [1/s]), seeds, run settings; SI settings out."""
    t = get_table({"figure": settings}, "figure", KEYS)
    design = get_choice(t, "figure", "design", CANDIDATE_DESIGNS, default="lqg-aware")
    amps = number_list(t, "jitter_bar", lo=0.0, hi=0.5)
    out = {
        "params": t.get("params", "reference"),
        "design": design,
        "jitter_amp": [a * BAR for a in amps],
        "jitter_flips": number_list(t, "jitter_flips", lo=0.0, hi=200.0),
        "seeds": get_integer(t, "figure", "seeds", lo=1, hi=64, default=8),
        "duration": get_number(t, "figure", "duration_s", lo=2.0, hi=60.0, default=12.0),
        "beta0": np.radians(get_number(t, "figure", "beta0_deg", lo=-20.0, hi=20.0, default=5.0)),
        "substeps": get_integer(t, "figure", "substeps", lo=1, hi=100, default=10),
        "pwm": pwm_setting(t),
        "chunk": get_integer(t, "figure", "chunk", lo=1, hi=4096, default=240),
    }
    load_plant(out["params"])
    return out


def quick(settings: dict) -> dict:
    """A 3 x 3 grid (ends and middle of each axis), 2 seeds, 8 s runs, one chunk."""

    def three(values):
        return sorted({values[0], values[len(values) // 2], values[-1]})

    return {
        **settings,
        "jitter_amp": three(settings["jitter_amp"]),
        "jitter_flips": three(settings["jitter_flips"]),
        "seeds": 2,
        "duration": QUICK_DURATION,
        "chunk": QUICK_CHUNK,
    }


def finite_mean(values, axis: int):
    """Mean over the finite entries along ``axis`` (NaN where there are none)."""
    finite = np.isfinite(values)
    total = np.where(finite, values, 0.0).sum(axis=axis)
    count = finite.sum(axis=axis)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _cell_stats(metrics: dict, n_cells: int, seeds: int) -> dict[str, np.ndarray]:
    """Per-cell means over seeds; alpha p2p and beta rms over the balanced runs only."""
    shaped = {k: v.reshape(n_cells, seeds) for k, v in metrics.items()}
    p2p = shaped["alpha_p2p_deg"]
    worst = np.max(np.where(np.isfinite(p2p), p2p, -np.inf), axis=1)
    return {
        "alpha_p2p_deg": finite_mean(p2p, 1),
        "alpha_p2p_deg_worst": np.where(np.isfinite(worst), worst, np.nan),
        "balanced_rate": shaped["balanced_rate"].mean(axis=1),
        "beta_rms_deg": finite_mean(shaped["beta_rms_deg"], 1),
        "air_g": shaped["air_g"].mean(axis=1),
    }


def compute(settings: dict, *, seed: int):
    """One row per (amplitude, flips) cell; timings of the batch in the summary."""
    plant = load_plant(settings["params"])
    config = loop_config(settings["duration"], settings["substeps"], settings["pwm"])
    cells = [(a, f) for a in settings["jitter_amp"] for f in settings["jitter_flips"]]
    distinct = sorted({(a, f if a > 0.0 else 0.0) for a, f in cells})  # no jitter: one cell
    runs = [
        Run(plant, default_pressure_params(plant, jitter_amp=a, jitter_flips=f), seed + s)
        for a, f in distinct
        for s in range(settings["seeds"])
    ]
    t0 = time.perf_counter()
    law = design_law(settings["design"])
    chunk = settings["chunk"]
    metrics, times = run_batch(runs, law, config, beta0=settings["beta0"], chunk=chunk)
    per_distinct = _cell_stats(metrics, len(distinct), settings["seeds"])
    index = [distinct.index((a, f if a > 0.0 else 0.0)) for a, f in cells]
    stats = {k: v[index] for k, v in per_distinct.items()}
    columns = {
        "jitter_bar": np.array([a for a, _ in cells]) / BAR,
        "jitter_flips": np.array([f for _, f in cells]),
        **stats,
    }
    summary = {
        "design": settings["design"],
        "params": settings["params"],
        "grid": [len(settings["jitter_amp"]), len(settings["jitter_flips"])],
        "seeds": settings["seeds"],
        "duration_s": settings["duration"],
        "steady_window_s": [settings["duration"] / 2, settings["duration"]],
        "timing": timing_summary(times, len(runs), chunk)
        | {"sweep_wall_s": time.perf_counter() - t0},
        "no_jitter": _row(columns, lambda a, f: a == 0.0)[:1],
        "paper_jitter": _row(columns, lambda a, f: abs(a - 0.04) < 1e-9 and f == 60.0),
        "smallest_p2p": _row(columns, _best(columns)),
    }
    return columns, summary


def _best(columns):
    """Selector of the balanced cell with the smallest mean alpha p2p."""
    p2p = np.where(columns["balanced_rate"] == 1.0, columns["alpha_p2p_deg"], np.inf)
    i = int(np.argmin(p2p))
    return lambda a, f: a == columns["jitter_bar"][i] and f == columns["jitter_flips"][i]


def _row(columns, pick) -> list[dict]:
    """The cells chosen by ``pick(jitter_bar, flips)`` as dicts (empty if none)."""
    rows = [
        i
        for i, (a, f) in enumerate(zip(columns["jitter_bar"], columns["jitter_flips"], strict=True))
        if pick(a, f)
    ]
    return [{k: float(v[i]) for k, v in columns.items()} for i in rows]


# ----------------------------------------------------------------------------- plot


def _grid(columns, key):
    """(n_amp, n_flips) image of ``key`` with the axis values."""
    amps, flips = np.unique(columns["jitter_bar"]), np.unique(columns["jitter_flips"])
    image = np.full((amps.size, flips.size), np.nan)
    for a, f, v in zip(columns["jitter_bar"], columns["jitter_flips"], columns[key], strict=True):
        image[np.searchsorted(amps, a), np.searchsorted(flips, f)] = v
    return amps, flips, image


def _edges(values):
    """Cell edges around sorted centre values (for pcolormesh)."""
    if values.size == 1:
        return np.array([values[0] - 0.5, values[0] + 0.5])
    mid = 0.5 * (values[1:] + values[:-1])
    return np.concatenate([[2 * values[0] - mid[0]], mid, [2 * values[-1] - mid[-1]]])


def _mark_falls(ax, columns) -> None:
    """Write the balanced fraction into every cell where a run fell (red)."""
    amps, flips, bal = _grid(columns, "balanced_rate")
    for i, j in zip(*np.nonzero(bal < 1.0), strict=True):
        ax.text(
            flips[j], amps[i], f"{bal[i, j]:.0%}", ha="center", va="center", fontsize=7, color="red"
        )


def plot(columns: dict, summary: dict, path: Path) -> None:
    """Heatmaps of the alpha limit cycle (log colour scale) and the air used; the balanced
    fraction is written into cells where a run fell; the paper's jitter is marked."""
    from matplotlib.colors import LogNorm

    plt = pyplot()

    fig, axes = plt.subplots(1, 2, figsize=(14, 5.8), constrained_layout=True)
    p2p = columns["alpha_p2p_deg"][np.isfinite(columns["alpha_p2p_deg"])]
    panels = (
        (
            "alpha_p2p_deg",
            r"$\alpha$ limit cycle p2p [deg] (log scale)",
            "viridis",
            LogNorm(vmin=p2p.min(), vmax=p2p.max()) if p2p.size else None,
        ),
        ("air_g", f"air drawn in {summary['duration_s']:g} s [g]", "magma", None),
    )
    for ax, (key, label, cmap, norm) in zip(axes, panels, strict=True):
        amps, flips, image = _grid(columns, key)
        mesh = ax.pcolormesh(
            _edges(flips), _edges(amps), image, cmap=cmap, norm=norm, shading="flat"
        )
        bar = fig.colorbar(mesh, ax=ax, label=label)
        if norm is not None:
            ticks = [t for t in LOG_TICKS if norm.vmin <= t <= norm.vmax]
            bar.set_ticks(ticks, labels=[f"{t:g}" for t in ticks])
            bar.ax.minorticks_off()
        _mark_falls(ax, columns)
        paper = summary["paper_jitter"]
        text = f" ({paper[0][key]:.2g})" if paper else ""
        ax.plot([60.0], [0.04], "wx", ms=10, mew=2.5, label=f"paper: 0.04 bar, 60/s{text}")
        ax.set_xlabel("jitter sign flips per second [1/s] (sampled at 200 Hz)")
        ax.set_ylabel("jitter amplitude [bar]")
        ax.legend(loc="upper right", fontsize=8, facecolor="0.8")
    axes[0].set_title(
        f"{summary['design']}, {summary['seeds']} seeds per cell, window "
        f"{summary['steady_window_s'][0]:g}-{summary['steady_window_s'][1]:g} s; "
        f"no jitter: {summary['no_jitter'][0]['alpha_p2p_deg']:.2g} deg",
        fontsize=10,
    )
    axes[1].set_title(f"plant: {summary['params']}", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)
