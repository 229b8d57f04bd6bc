"""JSON-ready numbers of the identification results, in the units people read: C in
l/(s bar), k in rad/bar, friction in bar, phases in degrees; with the truth of a simulated
plant and the errors of the fits, and the frequency-response columns written to Parquet.

Shared by ``synthesize identify`` and the figure studies (Fig. 4, Fig. 6), so both report
the same keys.
"""

from __future__ import annotations

import numpy as np

from runtime.units import BAR, DEG_PER_RAD, LITRE_PER_SECOND_BAR
from synthesis.identify.arm import arm_errors, second_order_delay


def valve_summary(fit, data) -> dict:
    """JSON-ready numbers of a valve fit: C in l/(s bar) and SI, b, a0, a1 [s/kg], ..."""
    return {
        "C": fit.C / LITRE_PER_SECOND_BAR,
        "C_si": fit.C,
        "b": fit.b,
        "a0": fit.a0,
        "a1": fit.a1,
        "line_spread": fit.line_spread,
        "margin": fit.margin,
        "bilinear_rms": fit.bilinear_rms,
        "mdot_sigma": fit.mdot_sigma,
        "samples": int(data.dc.size),
        "full_open": int(np.count_nonzero(data.dc == 1.0)),
        "decided": int(np.count_nonzero(fit.decided)),
        "units": {"C": "l/(s*bar)", "C_si": "m3/(s*Pa)", "a1": "s/kg", "mdot_sigma": "kg/s"},
    }


def valve_truth(params) -> dict:
    """The plant valve's C [l/(s bar)], C_si [m^3/(s Pa)], b, a0, a1 [s/kg]."""
    v = params.valve
    return {"C": v.C / LITRE_PER_SECOND_BAR, "C_si": v.C, "b": v.b, "a0": v.a0, "a1": v.a1}


def _eq4(fit) -> dict:
    """k [rad/bar], omega0 [rad/s], delta [-], T [s] of a fit of eq. (4) or (5)."""
    return {"k": fit.k * BAR, "omega0": fit.omega0, "delta": fit.delta, "T": fit.T}


def arm_summary(result) -> dict:
    """JSON-ready numbers of an ``identify_arm`` result: the reported model's k [rad/bar],
    omega0 [rad/s], delta, T [s]; ``linear``: the frequency-domain eq. (4) fit with its
    residuals; ``friction_fit`` (model friction): the friction estimates [bar units]."""
    est = result.est
    linear = result.linear
    summary = _eq4(result.fit) | {
        "model": result.model,
        "crest_factor": est.crest_factor,
        "lines": int(est.freqs.size),
        "alpha_peak": est.alpha_peak,
        "linear": _eq4(linear)
        | {"rms_log_mag": linear.rms_log_mag, "rms_phase_deg": linear.rms_phase * DEG_PER_RAD},
        "units": {"k": "rad/bar", "omega0": "rad/s", "T": "s", "alpha_peak": "rad"},
    }
    if result.friction is not None:
        summary["friction_fit"] = _friction_summary(result.friction)
    return summary


def _friction_summary(fit) -> dict:
    """The friction estimates and residuals of a FrictionFit in bar units."""
    return {
        "Fc": fit.Fc / BAR,
        "sigma0": fit.sigma0 / BAR,
        "sigma1": fit.sigma1 / BAR,
        "offset": fit.offset,
        "rms": fit.rms,
        "rms_linear": fit.rms_linear,
        "nfev": fit.nfev,
        "converged": fit.converged,
        "fit_s": fit.fit_s,
        "units": {
            "Fc": "bar",
            "sigma0": "bar/rad",
            "sigma1": "bar*s/rad",
            "offset": "rad",
            "rms": "rad",
            "rms_linear": "rad",
            "fit_s": "s",
        },
    }


def arm_truth_and_errors(result, params) -> dict:
    """``truth``: the plant's eq. (4) and LuGre friction [bar units]; ``errors``: the
    reported fit minus truth (relative for k, omega0, delta; T [s]); ``errors_linear``:
    the same for the linear fit."""
    a, f = params.arm, params.friction
    truth = {"k": a.k * BAR, "omega0": a.omega0, "delta": a.delta, "T": a.delay}
    truth |= {
        "Fc": f.Fc / BAR,
        "Fs": f.Fs / BAR,
        "sigma0": f.sigma0 / BAR,
        "sigma1": f.sigma1 / BAR,
    }
    return {
        "truth": truth,
        "errors": arm_errors(result.fit, params),
        "errors_linear": arm_errors(result.linear, params),
    }


def eq4_response(freqs, values: dict):
    """Eq. (4) at freqs [Hz] from summary-style values (k in rad/bar): (L,) [rad/bar]."""
    eq4 = (values["k"], values["omega0"], values["delta"], values["T"])
    return second_order_delay(freqs, *eq4)


def frf_columns(est, summary: dict) -> dict[str, np.ndarray]:
    """The estimated response at the lines and the fits: f [Hz], G [rad/bar] re/im/abs/
    phase; fit_*: the reported model's eq. (4) (its linear part for model friction);
    linear_*: the frequency-domain eq. (4) fit."""
    measured = est.G * BAR
    columns = {
        "f_hz": est.freqs,
        "G_re": measured.real,
        "G_im": measured.imag,
        "G_abs": np.abs(measured),
        "G_phase_deg": np.unwrap(np.angle(measured)) * DEG_PER_RAD,
    }
    for name, values in (("fit", summary), ("linear", summary["linear"])):
        model = eq4_response(est.freqs, values)
        columns[f"{name}_abs"] = np.abs(model)
        columns[f"{name}_phase_deg"] = np.unwrap(np.angle(model)) * DEG_PER_RAD
    return columns
