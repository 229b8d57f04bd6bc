"""Paper Fig. 8: 0.1 bar pressure steps with and without the bypass (Sec. IV-A, V-A).

Both bladders track the same staircase of set points (0, 0.1, ..., 1 bar gauge, each held
``hold_s``), so Delta p stays near zero and the arm near alpha = 0; bladder A is shown as
in the paper. The plant's bypass throttle (``bypass.C``) is set to the controller's
compensation ``c_bypass`` of eq. (14) when the bypass is on and closed when it is off.
The steady error of a step is the mean of p_A - p_des over the last ``settle_s`` of it.

Also holds the staircase simulation that ``bypass_sweep`` reuses.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from runtime.control.pressure import default_pressure_params
from runtime.errors import ConfigError
from runtime.physics.params import PlantParams
from runtime.physics.plant import M_SRC, P_A, StepConfig, initial_state
from runtime.units import BAR, LITRE_PER_SECOND_BAR
from studies.common import load_plant, pwm_setting, step_config
from synthesis.closed_loop import simulate_pressure_schedule
from synthesis.config import get_integer, get_number, get_table
from synthesis.evaluate import stack
from synthesis.plots import pyplot

KEYS = {"params", "step_bar", "top_bar", "hold_s", "settle_s", "c_bypass_lsbar", "substeps", "pwm"}
LOW_BAND, HIGH_BAND = (0.1, 0.3), (0.7, 1.0)  # bar gauge: the paper's "lower", "higher" pressures


# ----------------------------------------------------------------------------- settings


def validate(settings: dict) -> dict:
    """Check the ``[figure]`` table; returns SI settings (Pa, s, m^3/(s Pa))."""
    t = get_table({"figure": settings}, "figure", KEYS)
    out = {
        "params": t.get("params", "reference"),
        "step": get_number(t, "figure", "step_bar", lo=0.01, hi=1.0, default=0.1) * BAR,
        "top": get_number(t, "figure", "top_bar", lo=0.02, hi=2.5, default=1.0) * BAR,
        "hold_s": get_number(t, "figure", "hold_s", lo=0.2, hi=10.0, default=1.0),
        "settle_s": get_number(t, "figure", "settle_s", lo=0.01, hi=5.0, default=0.25),
        "c_bypass": get_number(t, "figure", "c_bypass_lsbar", lo=0.0, hi=2.0, default=0.3)
        * LITRE_PER_SECOND_BAR,
        "substeps": get_integer(t, "figure", "substeps", lo=1, hi=100, default=10),
        "pwm": pwm_setting(t),
    }
    if out["settle_s"] >= out["hold_s"]:
        raise ConfigError("figure.settle_s", "must be shorter than hold_s")
    if out["step"] > out["top"]:
        raise ConfigError("figure.step_bar", "must not exceed top_bar")
    load_plant(out["params"])
    return out


def quick(settings: dict) -> dict:
    """Every step, each held 0.6 s (the error window stays 0.25 s)."""
    return {**settings, "hold_s": 0.6}


# ----------------------------------------------------------------------------- compute


def staircase(step: float, top: float, hold_ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """Set-point levels 0, step, ..., top [Pa gauge] (L,) and the per-tick set point (n,)."""
    levels = np.arange(int(np.floor(top / step + 1e-9)) + 1) * step
    return levels, np.repeat(levels, hold_ticks)


class StepExperiment(NamedTuple):
    """The staircase experiment a study's settings describe.

    plant; step: its StepConfig; hold: ticks per level; settle: ticks of the steady-state
    window at the end of each level; levels: (L,) set-point levels [Pa gauge]; gauge:
    (n,) per-tick set point [Pa gauge].
    """

    plant: PlantParams
    step: StepConfig
    hold: int
    settle: int
    levels: np.ndarray
    gauge: np.ndarray

    def errors_bar(self, p_a) -> np.ndarray:
        """Steady error per step [bar] of the bladder pressures p_a (runs, n) [Pa]."""
        return step_errors(p_a, self.plant.gas.p0, self.levels, self.hold, self.settle) / BAR


def step_experiment(settings: dict) -> StepExperiment:
    """Plant, integration settings and staircase from validated settings."""
    step = step_config(settings["substeps"], settings["pwm"])
    hold = int(round(settings["hold_s"] * step.tick_rate))
    levels, gauge = staircase(settings["step"], settings["top"], hold)
    settle = int(round(settings["settle_s"] * step.tick_rate))
    return StepExperiment(load_plant(settings["params"]), step, hold, settle, levels, gauge)


@partial(jax.jit, static_argnames=("step",))
def _batch(plants, pressures, s0, p_des, noise, step):
    def one(plant, pressure):
        tr = simulate_pressure_schedule(plant, pressure, s0, p_des, noise, step)
        return tr.x[:, P_A], tr.x[-1, M_SRC]

    return jax.vmap(one)(plants, pressures)


def bypass_plant(plant: PlantParams, c_bypass: float) -> PlantParams:
    """The plant with its throttle open at ``c_bypass`` [m^3/(s Pa)] (closed for 0)."""
    on = 1.0 if c_bypass > 0.0 else 0.0
    return plant.replace(**{"bypass.enabled": on, "bypass.C": c_bypass})


def simulate_steps(
    plant: PlantParams, c_values, gauge_des, *, step: StepConfig, seed: int, compensation=None
):
    """p_A (B, n) [Pa abs] and air drawn (B,) [kg] for each throttle c of ``c_values``
    (m^3/(s Pa); 0 = bypass off), both bladders tracking ``gauge_des`` (n,) [Pa gauge].

    The controller compensates with eq. (14) the throttle it is given, or, where
    ``compensation`` (B,) is given, with those C_bypass values [m^3/(s Pa)]; one vmapped call.
    """
    plants = [bypass_plant(plant, c) for c in c_values]
    comp = c_values if compensation is None else compensation
    return simulate_plant_steps(plants, comp, gauge_des, step=step, seed=seed)


def simulate_plant_steps(plants, compensation, gauge_des, *, step: StepConfig, seed: int):
    """p_A (B, n) [Pa abs] and air drawn (B,) [kg] of each plant of ``plants`` (B, with
    the same gas; its bypass throttle as set), each controller compensating by eq. (14)
    with its C_bypass of ``compensation`` (B,) [m^3/(s Pa)], both bladders tracking
    ``gauge_des`` (n,) [Pa gauge]; one vmapped call, the same noise for every plant."""
    pressures = stack(
        [default_pressure_params(p, c_bypass=c) for p, c in zip(plants, compensation, strict=True)]
    )
    p0 = plants[0].gas.p0
    target = jnp.asarray(np.repeat((gauge_des + p0)[:, None], 2, axis=1))
    noise = jax.random.normal(jax.random.PRNGKey(seed), (gauge_des.size, 5), dtype=jnp.float64)
    s0 = initial_state(plants[0], step, xp=jnp)
    p_a, air = _batch(stack(plants), pressures, s0, target, noise, step)
    return np.asarray(p_a), np.asarray(air)


def step_errors(p_a, p0: float, levels, hold_ticks: int, settle_ticks: int) -> np.ndarray:
    """(B, L-1) mean p_A - set point [Pa] over the last ``settle_ticks`` of steps 1..L-1."""
    ends = hold_ticks * np.arange(2, levels.size + 1)
    windows = [p_a[:, e - settle_ticks : e].mean(axis=1) - p0 for e in ends]
    return np.stack(windows, axis=1) - levels[1:]


def band_mean(errors, levels, band) -> np.ndarray:
    """(B,) mean |error| [same unit] over the steps whose level [Pa] lies in ``band`` [bar]."""
    lo, hi = band
    pick = (levels[1:] >= lo * BAR - 1.0) & (levels[1:] <= hi * BAR + 1.0)
    return np.mean(np.abs(errors[:, pick]), axis=1)


def _off_on(pair) -> dict[str, float]:
    """(bypass off, bypass on) values as a labelled dict."""
    return {"off": float(pair[0]), "on": float(pair[1])}


def compute(settings: dict, *, seed: int):
    """Two runs (bypass off, on); columns per tick, steady errors per step in the summary."""
    ex = step_experiment(settings)
    plant, step, levels, gauge = ex.plant, ex.step, ex.levels, ex.gauge
    p_a, air = simulate_steps(plant, [0.0, settings["c_bypass"]], gauge, step=step, seed=seed)
    err = ex.errors_bar(p_a)
    columns = {
        "t": np.arange(1, gauge.size + 1) / step.tick_rate,
        "p_des_bar": gauge / BAR,
        "p_a_off_bar": (p_a[0] - plant.gas.p0) / BAR,
        "p_a_on_bar": (p_a[1] - plant.gas.p0) / BAR,
    }
    summary = {
        "levels_bar": levels[1:] / BAR,
        "error_off_bar": err[0],
        "error_on_bar": err[1],
        "low_band_bar": LOW_BAND,
        "high_band_bar": HIGH_BAND,
        "mean_abs_error_low_bar": _off_on(band_mean(err, levels, LOW_BAND)),
        "mean_abs_error_high_bar": _off_on(band_mean(err, levels, HIGH_BAND)),
        "air_g": _off_on(1e3 * air),
        "c_bypass_lsbar": settings["c_bypass"] / LITRE_PER_SECOND_BAR,
        "params": settings["params"],
        "pwm": settings["pwm"],
        "substeps": settings["substeps"],
        "seed": seed,
    }
    return columns, summary


# ----------------------------------------------------------------------------- plot


def plot(columns: dict, summary: dict, path: Path) -> None:
    """Top: set point and p_A without (blue) and with (red) bypass; bottom: steady errors."""
    plt = pyplot()

    fig, (ax, ax_e) = plt.subplots(
        2, 1, figsize=(10, 7.5), gridspec_kw={"height_ratios": [3, 2]}, constrained_layout=True
    )
    t = columns["t"]
    ax.plot(t, columns["p_des_bar"], "k-", lw=1.2, label="set point")
    ax.plot(t, columns["p_a_off_bar"], "C0-", lw=0.9, label="bypass off")
    c = summary["c_bypass_lsbar"]
    ax.plot(t, columns["p_a_on_bar"], "C3-", lw=0.9, label=f"bypass on ({c:g} l/(s bar))")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(r"$p_A$ [bar gauge]")
    ax.set_title("pressure steps of 0.1 bar, both bladders tracking the same set point")
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3)
    levels = np.asarray(summary["levels_bar"])
    ax_e.axhline(0.0, color="k", lw=0.8)
    ax_e.plot(levels, np.asarray(summary["error_off_bar"]) * 1e3, "C0o-", label="bypass off")
    ax_e.plot(levels, np.asarray(summary["error_on_bar"]) * 1e3, "C3s-", label="bypass on")
    ax_e.set_xlabel("set point [bar gauge]")
    ax_e.set_ylabel(r"steady error $p_A - p_{des}$ [mbar]")
    ax_e.legend(loc="center right")
    ax_e.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
