"""Paper Fig. 4: the static valve model over duty and full-open flow (Sec. III-A).

The identification experiment of ``synthesis.identify`` run on the simulated plant's valve
(outlet at ambient, source 0.2 ... 3 bar gauge, duties 0.01 ... 0.2 in 0.01 and 0.3 ... 1
in 0.1, resolved PWM, flow-meter and pressure-sensor noise), then the fit: ISO 6358 C and
b from the dc = 1 samples and the dead band line dc < a0 + a1 mdot_f0 of eq. (3). The
picture is ``synthesis.plots.identify.plot_valve``: the model over (dc, mdot_f0) with
the dead band in red, a zoom on the dead band, and the dc = 1 samples against ISO 6358.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.units import BAR
from studies.common import flag, load_plant, number_list
from synthesis import identify as ident
from synthesis.config import get_table
from synthesis.identify.summary import valve_summary, valve_truth

KEYS = {"params", "noise", "source_bar"}


def validate(settings: dict) -> dict:
    """``params`` (plant), ``noise`` (bool), ``source_bar``: source pressures [bar gauge]."""
    t = get_table({"figure": settings}, "figure", KEYS)
    noise = flag(t, "noise", True)
    default = list(ident.VALVE_SOURCE_GAUGE / BAR)
    source = number_list(t, "source_bar", lo=0.05, hi=5.0, default=default)
    out = {"params": t.get("params", "reference"), "noise": noise, "source": source}
    load_plant(out["params"])
    return out


def compute(settings: dict, *, seed: int):
    """Samples with their fitted mdot_f0, class and model flow; fit, truth, errors."""
    plant = load_plant(settings["params"])
    data = ident.simulate_valve_experiment(
        plant, source_gauge=np.asarray(settings["source"]) * BAR, noise=settings["noise"], seed=seed
    )
    fit = ident.identify_valve(data, gas=plant.gas)
    columns = data.columns() | {
        "mdot_f0": fit.mdot_f0,
        "flowing": fit.flowing,
        "decided": fit.decided,
        "mdot_model": ident.valve_model_flow(data.dc, fit.mdot_f0, fit),
    }
    summary = valve_summary(fit, data) | {
        "truth": valve_truth(plant),
        "errors": ident.valve_errors(fit, plant),
        "params": settings["params"],
        "noise": settings["noise"],
        "seed": seed,
    }
    return columns, summary


def plot(columns: dict, summary: dict, path: Path) -> None:
    """Fig. 4 through ``plot_valve`` from the stored samples and fit."""
    from synthesis.plots.identify import plot_valve

    data = ident.ValveData(**{k: columns[k] for k in ident.VALVE_COLUMNS})
    fit = ident.ValveFit(
        C=summary["C_si"],
        b=summary["b"],
        a0=summary["a0"],
        a1=summary["a1"],
        margin=summary["margin"],
        line_spread=summary["line_spread"],
        bilinear_rms=summary["bilinear_rms"],
        mdot_sigma=summary["mdot_sigma"],
        mdot_f0=columns["mdot_f0"],
        flowing=columns["flowing"].astype(bool),
        decided=columns["decided"].astype(bool),
    )
    gas = load_plant(summary["params"]).gas
    plot_valve(data, fit, path, gas=gas, truth=summary["truth"])
