"""The arm multisine experiment (paper Sec. III-B, Fig. 6) as a calibration source.

``synthesis.identify``'s procedure: the frequency response at the excited lines, eq. (4)
fitted to it, then the friction-aware time-domain refinement (eq. (5) with LuGre, one
level Fc). Identifies arm.k, arm.omega0, arm.delta, arm.delay and friction.Fc, sigma0,
sigma1.

Interval: delete-one jackknife over the averaged periods (each left out in turn, the
refinement refitted to the mean of the others). The periods are independent replicates,
while the residuals of one averaged period are not white (the arm low-passes the pressure
noise), so a Gauss-Newton covariance from them would be too narrow. sigma0 and sigma1
(bounded, skewed) get their interval in log space.

What it does not pin down, left to the prior:
- the capture latency: the measured T of eq. (4) is transport delay plus motion-capture
  latency, so arm.delay = T - sensors.mocap_latency (prior); the closed loop separates them;
- friction.Fs and vs: the multisine does not excite the Stribeck term; Fs keeps the
  prior's ratio Fs/Fc (so that Fs >= Fc holds), with no interval;
- the end stops (never reached by design).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.errors import ConfigError
from runtime.physics.params import PlantParams
from runtime.units import BAR
from synthesis import identify as ident
from synthesis.calibrate.checks import check_not_stuck, check_range
from synthesis.calibrate.estimate import Estimate, jackknife_interval

METHOD = (
    "eq. (4) FRF fit refined with eq. (5) + LuGre in time "
    "(95% interval: delete-one-period jackknife)"
)
# (key, FrictionFit attribute, interval in log space)
FITTED = (
    ("arm.k", "k", False),
    ("arm.omega0", "omega0", False),
    ("arm.delta", "delta", False),
    ("arm.delay", "T", False),
    ("friction.Fc", "Fc", False),
    ("friction.sigma0", "sigma0", True),
    ("friction.sigma1", "sigma1", True),
)
MIN_DP_PEAK = 500.0  # Pa: a multisine peak below 5 mbar is a unit error (bar for Pa)


@dataclass(frozen=True)
class ArmSettings:
    """The multisine experiment: period [s], periods averaged and discarded, band [Hz]."""

    period: float = 10.0
    n_average: int = 12
    n_discard: int = 1
    f_min: float = 0.1
    f_max: float = 4.0


@dataclass(frozen=True)
class ArmCalibration:
    """The arm source: file, identify result (FRF, linear and friction fit), the
    leave-one-out fits (P,) and the estimates."""

    path: Path
    result: ident.ArmIdentification
    replicates: tuple[ident.FrictionFit, ...]
    estimates: tuple[Estimate, ...]


def read_arm(path: Path) -> ident.ArmData:
    """Fig. 6 data as ``synthesize identify arm`` reads it: CSV (t, dp, alpha) or MCAP."""
    if path.suffix.lower() == ".mcap":
        return ident.read_arm_mcap(path)
    return ident.read_arm_csv(path)


def _periods(data: ident.ArmData, s: ArmSettings) -> tuple[np.ndarray, np.ndarray]:
    """(P, M) input [Pa] and output [rad] periods after the discarded ones, on the uniform
    grid of ``identify.estimate_frf`` (which has already checked the time axis)."""
    step = float(np.median(np.diff(data.t)))
    m = round(s.period / step)
    grid = data.t[0] + s.n_discard * s.period + np.arange(s.n_average * m) * (s.period / m)
    u = np.interp(grid, data.t, data.dp).reshape(s.n_average, m)
    y = np.interp(grid, data.t, data.alpha).reshape(s.n_average, m)
    return u, y


def _check(path: Path, data: ident.ArmData) -> None:
    check_range(f"{path}:dp", data.dp, -10.0 * BAR, 10.0 * BAR, "Pa")
    check_range(f"{path}:alpha", data.alpha, -math.pi, math.pi, "rad")
    if np.max(np.abs(data.dp)) < MIN_DP_PEAK:
        raise ConfigError(
            f"{path}:dp",
            f"peak {np.max(np.abs(data.dp)):.3g} below {MIN_DP_PEAK:g} Pa: inconsistent units? "
            "(expected Pa)",
        )
    for name in ("dp", "alpha"):
        check_not_stuck(f"{path}:{name}", getattr(data, name))


def calibrate_arm(path: Path, prior: PlantParams, settings: ArmSettings) -> ArmCalibration:
    """Fit the arm and friction to the multisine data at ``path``; jackknife intervals.

    Raises:
        ConfigError: naming the file and the column: bad units, stuck sensor, time axis
            with gaps, too few periods or lines, or a refinement that did not converge.
    """
    data = read_arm(path)
    _check(path, data)
    s = settings
    band = {"f_min": s.f_min, "f_max": s.f_max}
    periods = {"period": s.period, "n_average": s.n_average, "n_discard": s.n_discard}
    try:
        if s.n_average < 3:
            raise ConfigError("t", "need >= 3 averaged periods for the jackknife interval")
        result = ident.identify_arm(data, model="friction", **periods, **band)
    except ConfigError as exc:
        raise ConfigError(f"{path}:{exc.key}", exc.message) from None
    u, y = _periods(data, s)
    replicates = []
    for j in range(s.n_average):
        keep = np.arange(s.n_average) != j
        avg = ident.PeriodAverage(s.period, u[keep].mean(axis=0), y[keep].mean(axis=0))
        replicates.append(ident.fit_friction_model(avg, result.linear))
    fits = (result.friction, *replicates)
    if not all(f.converged for f in fits):
        raise ConfigError(f"{path}:alpha", "the friction-aware arm fit did not converge")
    latency = prior.sensors.mocap_latency
    estimates = []
    for key, attr, log in FITTED:
        value = getattr(result.friction, attr)
        reps = np.array([getattr(f, attr) for f in replicates])
        if log:
            lo, hi = (math.exp(v) for v in jackknife_interval(math.log(value), np.log(reps)))
        else:
            lo, hi = jackknife_interval(value, reps)
        source = f"identified from {path.name} by {METHOD}"
        if key == "arm.delay":  # T holds the capture latency: subtract the prior's
            value, lo, hi = value - latency, lo - latency, hi - latency
            source += (
                f"; T = {1e3 * (value + latency):.3g} ms minus the prior capture latency "
                f"{1e3 * latency:.3g} ms (sensors.mocap_latency)"
            )
            if value < 0.0:
                raise ConfigError(
                    f"{path}:alpha",
                    f"identified T = {1e3 * (value + latency):.3g} ms is below the prior "
                    f"capture latency {1e3 * latency:.3g} ms",
                )
        estimates.append(Estimate(key, value, (min(lo, value), max(hi, value)), source))
    ratio = prior.friction.Fs / prior.friction.Fc
    fc = result.friction.Fc
    estimates.append(
        Estimate(
            "friction.Fs",
            ratio * fc,
            None,
            f"prior ratio Fs/Fc = {ratio:.3g} times friction.Fc identified from {path.name}"
            ": not identified (the multisine does not pin the stiction level), no interval",
        )
    )
    return ArmCalibration(path, result, tuple(replicates), tuple(estimates))
