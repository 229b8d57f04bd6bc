"""Paper Fig. 6: Bode plot of the arm, estimated frequency response against eq. (4).

The multisine experiment of ``synthesis.identify`` on the simulated plant (Sec. III-B):
Delta p imposed (ideal actuator, pendulum detached) as a Newman-phase multisine over
``f_min`` ... ``f_max`` on lines 1/period apart, ``n_discard`` periods dropped as the
transient and ``n_average`` averaged, with sensor noise; the response at the excited lines
is fitted with eq. (4) (k, omega0, delta, T) and, with ``model = "friction"`` (default), that
fit refined in the time domain with eq. (5) plus joint friction (``identify_arm``). The
picture is ``synthesis.plots.identify.plot_bode`` with the true plant's eq. (4) dashed.
"""

from __future__ import annotations

from pathlib import Path

from runtime.errors import ConfigError
from runtime.units import BAR
from studies.common import flag, load_plant
from synthesis import identify as ident
from synthesis.config import get_choice, get_integer, get_number, get_table
from synthesis.identify.summary import arm_summary, arm_truth_and_errors, frf_columns

KEYS = {
    "params",
    "model",
    "friction",
    "period_s",
    "n_average",
    "n_discard",
    "f_min_hz",
    "f_max_hz",
    "dp_peak_bar",
    "noise",
}
FRICTION = ("reference", "negligible")


def validate(settings: dict) -> dict:
    """Experiment settings (period [s], band [Hz], peak [bar], periods) and the plant."""
    t = get_table({"figure": settings}, "figure", KEYS)
    friction = get_choice(t, "figure", "friction", FRICTION, default="reference")
    model = get_choice(t, "figure", "model", ident.ARM_MODELS, default="friction")
    noise = flag(t, "noise", True)
    out = {
        "params": t.get("params", "reference"),
        "friction": friction,
        "model": model,
        "noise": noise,
        "period": get_number(t, "figure", "period_s", lo=1.0, hi=100.0, default=10.0),
        "n_average": get_integer(t, "figure", "n_average", lo=1, hi=100, default=12),
        "n_discard": get_integer(t, "figure", "n_discard", lo=0, hi=10, default=1),
        "f_min": get_number(t, "figure", "f_min_hz", lo=0.01, hi=50.0, default=0.1),
        "f_max": get_number(t, "figure", "f_max_hz", lo=0.02, hi=50.0, default=4.0),
        "dp_peak": get_number(t, "figure", "dp_peak_bar", lo=0.01, hi=1.0, default=0.3) * BAR,
    }
    if out["f_min"] >= out["f_max"]:
        raise ConfigError("figure.f_min_hz", "must be below f_max_hz")
    load_plant(out["params"])
    ident.newman_multisine(f_min=out["f_min"], f_max=out["f_max"], period=out["period"])
    return out


def quick(settings: dict) -> dict:
    """One discarded and three averaged periods."""
    return {**settings, "n_discard": 1, "n_average": 3}


def compute(settings: dict, *, seed: int):
    """FRF at the excited lines (columns), the reported and the linear fit of eq. (4), with
    truth and errors."""
    plant = load_plant(settings["params"])
    if settings["friction"] == "negligible":
        plant = ident.negligible_friction(plant)
    band = {"f_min": settings["f_min"], "f_max": settings["f_max"]}
    excitation = ident.newman_multisine(period=settings["period"], peak=settings["dp_peak"], **band)
    periods = {"n_average": settings["n_average"], "n_discard": settings["n_discard"]}
    data = ident.simulate_arm_experiment(
        plant, excitation, n_periods=sum(periods.values()), noise=settings["noise"], seed=seed
    )
    result = ident.identify_arm(
        data, model=settings["model"], period=settings["period"], **periods, **band
    )
    summary = (
        arm_summary(result)
        | arm_truth_and_errors(result, plant)
        | {
            "paper": {"k": 1.86, "omega0": 22.36, "delta": 0.40, "T": 0.006},
            "alpha_peak_over_stop": result.est.alpha_peak / plant.arm.alpha_stop,
            "excitation_crest_factor": excitation.crest_factor,
            "friction": settings["friction"],
            "params": settings["params"],
            "seed": seed,
        }
    )
    return frf_columns(result.est, summary), summary


def plot(columns: dict, summary: dict, path: Path) -> None:
    """Fig. 6 through ``plot_bode`` from the stored lines and fits."""
    from synthesis.plots.identify import plot_bode

    est = ident.FrfEstimate(
        freqs=columns["f_hz"],
        G=(columns["G_re"] + 1j * columns["G_im"]) / BAR,
        crest_factor=summary["crest_factor"],
        alpha_peak=summary["alpha_peak"],
    )
    plot_bode(est, summary, path)
