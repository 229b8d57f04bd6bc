"""Bypass throttle sweep (paper Sec. IV-A, V-A): C_bypass against pressure tracking.

For each throttle C_bypass (the plant's bypass conductance, equal to the controller's
compensation of eq. (14); 0 = bypass off) both bladders track the 0.1 bar staircase of
Fig. 8 (``studies.figures.fig8``). The steady errors of the steps at low (0.1-0.3 bar)
and high (0.7-1.0 bar) pressure are averaged in magnitude; the air drawn is reported too.

With ``tuned_at_bar`` a second series runs each throttle with the compensation tuned by
hand as in the paper: the C_bypass of eq. (14) that matches the throttle's ISO 6358 flow
at that pressure (smaller than the throttle's C where the throttle flow is subsonic),
so eq. (14) underestimates the leak above it. All runs are one vmapped batch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.errors import ConfigError
from runtime.physics.params import PlantParams
from runtime.physics.valve import iso6358_flow
from runtime.units import BAR, LITRE_PER_SECOND_BAR
from studies.common import number_list
from studies.figures.fig8 import HIGH_BAND, LOW_BAND, band_mean, simulate_steps, step_experiment
from studies.figures.fig8 import validate as validate_steps
from synthesis.config import get_number
from synthesis.plots import pyplot

KEYS = {"c_bypass_lsbar", "tuned_at_bar"}


def validate(settings: dict) -> dict:
    """The Fig. 8 settings (``studies.figures.fig8``) with a list ``c_bypass_lsbar``
    [l/(s*bar)] instead of one value, and optionally ``tuned_at_bar`` [bar gauge]; returns
    SI settings."""
    if not isinstance(settings, dict):
        raise ConfigError("figure", "expected a table")
    values = number_list(settings, "c_bypass_lsbar", lo=0.0, hi=2.0)
    out = validate_steps({k: v for k, v in settings.items() if k not in KEYS})
    out.pop("c_bypass")
    top = out["top"] / BAR
    if top < HIGH_BAND[1] - 1e-9:
        raise ConfigError("figure.top_bar", f"must reach {HIGH_BAND[1]} bar (the high band)")
    tuned = settings.get("tuned_at_bar")
    if tuned is not None:
        tuned = get_number(settings, "figure", "tuned_at_bar", lo=0.01, hi=top) * BAR
    return {**out, "c_bypass": [v * LITRE_PER_SECOND_BAR for v in values], "tuned_at": tuned}


def tuning_factor(plant: PlantParams, p_gauge: float) -> float:
    """C_bypass of eq. (14) per unit throttle C that reproduces the throttle's ISO 6358
    flow to ambient at ``p_gauge`` [Pa gauge] [-]."""
    gas, bp, p = plant.gas, plant.bypass, plant.gas.p0 + p_gauge
    flow = iso6358_flow(p, gas.p0, 1.0, bp.b, plant.valve.r_lam, gas, xp=np)
    return float(flow / (gas.rho0 * p))


def quick(settings: dict) -> dict:
    """At most four throttles, each step held 0.6 s."""
    c = settings["c_bypass"]
    keep = sorted({c[0], c[len(c) // 3], c[(2 * len(c)) // 3], c[-1]})
    return {**settings, "c_bypass": keep, "hold_s": 0.6}


def compute(settings: dict, *, seed: int):
    """One row per throttle: mean |steady error| [bar] at low and high pressure, air [g]."""
    ex = step_experiment(settings)
    plant, levels = ex.plant, ex.levels
    c = np.asarray(settings["c_bypass"])
    tuned = settings["tuned_at"]
    factor = tuning_factor(plant, tuned) if tuned is not None else None
    throttles = np.concatenate([c, c]) if tuned is not None else c
    comp = np.concatenate([c, c * factor]) if tuned is not None else c
    p_a, air = simulate_steps(
        plant, throttles, ex.gauge, step=ex.step, seed=seed, compensation=comp
    )
    err = ex.errors_bar(p_a)
    low, high = band_mean(err, levels, LOW_BAND), band_mean(err, levels, HIGH_BAND)
    n = c.size
    columns = {
        "c_bypass_lsbar": c / LITRE_PER_SECOND_BAR,
        "abs_error_low_bar": low[:n],
        "abs_error_high_bar": high[:n],
        "air_g": 1e3 * air[:n],
    }
    if tuned is not None:
        columns |= {"abs_error_low_bar_tuned": low[n:], "abs_error_high_bar_tuned": high[n:]}
    best = int(np.argmin(low[:n] + high[:n]))
    summary = {
        "low_band_bar": LOW_BAND,
        "high_band_bar": HIGH_BAND,
        "levels_bar": levels[1:] / BAR,
        "errors_bar": {f"{v:g}": e for v, e in zip(c / LITRE_PER_SECOND_BAR, err[:n], strict=True)},
        "tuned_at_bar": None if tuned is None else tuned / BAR,
        "tuning_factor": factor,
        "best_c_bypass_lsbar": float(c[best] / LITRE_PER_SECOND_BAR),
        "improvement_low": float(1.0 - low[best] / low[0]) if c[0] == 0.0 else None,
        "improvement_high": float(1.0 - high[best] / high[0]) if c[0] == 0.0 else None,
        "duration_s": ex.gauge.size / ex.step.tick_rate,
        "params": settings["params"],
        "seed": seed,
    }
    if tuned is not None:
        tuned_err = zip(c / LITRE_PER_SECOND_BAR, err[n:], strict=True)
        summary["errors_tuned_bar"] = {f"{v:g}": e for v, e in tuned_err}
    return columns, summary


def plot(columns: dict, summary: dict, path: Path) -> None:
    """Mean |steady error| at low and high pressure against C_bypass; air drawn below."""
    plt = pyplot()

    c = columns["c_bypass_lsbar"]
    fig, (ax, ax_air) = plt.subplots(
        2,
        1,
        figsize=(8, 7),
        sharex=True,
        gridspec_kw={"height_ratios": [3, 1.4]},
        constrained_layout=True,
    )
    lo, hi = summary["low_band_bar"], summary["high_band_bar"]
    ax.plot(c, columns["abs_error_low_bar"] * 1e3, "C0o-", label=f"low: {lo[0]}-{lo[1]} bar")
    ax.plot(c, columns["abs_error_high_bar"] * 1e3, "C3s-", label=f"high: {hi[0]}-{hi[1]} bar")
    if "abs_error_low_bar_tuned" in columns:
        at = summary["tuned_at_bar"]
        ax.plot(
            c,
            columns["abs_error_low_bar_tuned"] * 1e3,
            "C0o--",
            mfc="none",
            label=f"low, eq. (14) tuned at {at:g} bar",
        )
        ax.plot(
            c,
            columns["abs_error_high_bar_tuned"] * 1e3,
            "C3s--",
            mfc="none",
            label=f"high, eq. (14) tuned at {at:g} bar",
        )
    ax.set_ylabel("mean |steady error| of 0.1 bar steps [mbar]")
    ax.set_title(
        r"bypass throttle $C_{bypass}$; solid: compensation eq. (14) = throttle C", fontsize=10
    )
    ax.set_ylim(bottom=0.0)
    ax.legend()
    ax.grid(alpha=0.3)
    ax_air.plot(c, columns["air_g"], "ko-", ms=4)
    ax_air.set_ylabel(f"air drawn in {summary['duration_s']:.0f} s [g]\n(solid series)")
    ax_air.set_xlabel(r"$C_{bypass}$ [l/(s bar)]")
    ax_air.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
