"""The valve static experiment (paper Sec. III-A, Fig. 4) as a calibration source.

Identifies valve.C and valve.b (ISO 6358, eq. (2) in its standard form) and the dead band
line valve.a0, valve.a1 of eq. (3) with ``synthesis.identify``'s fit. Intervals:

- C, b: Gauss-Newton covariance of the full-open (dc = 1) flow residuals, which are the
  flow meter's white noise;
- a0, a1: the dead band line is a max-margin separation (a linear programme), not a
  smooth least squares estimate, so it has no Jacobian. Its interval is set membership:
  the range of a0 (and of a1) over every straight line that separates the blocked from the
  flowing samples. Every such line lies within one duty step of the data's brackets; the
  truth is one of them as long as the classes are right.

Leaves to the prior: r_lam (the laminar band near r = 1 is below the flow meter's
resolution) and f_pwm (an experiment setting).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linprog

from runtime.errors import ConfigError
from runtime.physics.params import PlantParams
from synthesis import identify as ident
from synthesis.calibrate.checks import check_range
from synthesis.calibrate.estimate import Estimate, gauss_newton_covariance, gauss_newton_interval

METHOD_ISO = "ISO 6358 least squares on the dc = 1 samples (Gauss-Newton 95% interval)"
METHOD_LINE = "max-margin dead band line (95% interval: range of all separating lines)"


@dataclass(frozen=True)
class ValveCalibration:
    """The valve source: its file, data, the identify fit and the estimates."""

    path: Path
    data: ident.ValveData
    fit: ident.ValveFit
    estimates: tuple[Estimate, ...]


def _iso_covariance(data: ident.ValveData, fit: ident.ValveFit, prior: PlantParams, where: str):
    """(2, 2) covariance of (C [m^3/(s Pa)], b) from the dc = 1 residuals (central
    differences for the Jacobian)."""
    full = data.dc == 1.0
    p_up, p_down, mdot = data.p_up[full], data.p_down[full], data.mdot[full]

    def model(C, b):
        return ident.iso6358_standard(p_up, p_down, C, b, prior.gas)

    steps = (fit.C * 1e-6, 1e-6)
    cols = []
    for i, h in enumerate(steps):
        up = [fit.C, fit.b]
        down = [fit.C, fit.b]
        up[i] += h
        down[i] -= h
        cols.append((model(*up) - model(*down)) / (2.0 * h))
    jac = np.column_stack(cols)
    return gauss_newton_covariance(jac, model(fit.C, fit.b) - mdot, where=where), mdot.size - 2


def _line_ranges(fit: ident.ValveFit, dc: np.ndarray) -> tuple[tuple[float, float], ...]:
    """(lo, hi) of a0 [-] and of a1 [s/kg] over the lines dc = a0 + a1 mdot_f0 that
    separate the decided flowing and blocked samples (linear programmes)."""
    m_all, flow = fit.mdot_f0[fit.decided], fit.flowing[fit.decided]
    scale = float(np.max(m_all))
    m = m_all / scale
    sign = np.where(flow, 1.0, -1.0)
    a_ub = np.column_stack([sign, sign * m])
    b_ub = sign * dc[fit.decided]
    ranges = []
    for i, unit in ((0, 1.0), (1, 1.0 / scale)):
        ends = []
        for s in (1.0, -1.0):
            c = np.zeros(2)
            c[i] = s
            res = linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=[(None, None)] * 2)
            if res.status != 0:
                raise ConfigError("dc", "the dead band line is not bounded by the samples")
            ends.append(float(res.x[i]) * unit)
        ranges.append((min(ends), max(ends)))
    return tuple(ranges)


def calibrate_valve(path: Path, prior: PlantParams) -> ValveCalibration:
    """Read the Fig. 4 CSV (``synthesis identify valve``'s columns) at ``path``, fit it and
    return the estimates of valve.C, b, a0, a1.

    Raises:
        ConfigError: naming the file and the column (see ``identify.identify_valve``).
    """
    data = ident.read_valve_csv(path)
    for name in ("p_up", "p_down"):
        check_range(f"{path}:{name}", getattr(data, name), 1e4, 2e6, "Pa absolute")
    check_range(f"{path}:mdot", data.mdot, -1.0, 1.0, "kg/s")
    try:
        fit = ident.identify_valve(data, gas=prior.gas)
        cov, dof = _iso_covariance(data, fit, prior, "mdot")
        (a0_lo, a0_hi), (a1_lo, a1_hi) = _line_ranges(fit, data.dc)
    except ConfigError as exc:
        raise ConfigError(f"{path}:{exc.key}", exc.message) from None
    iso = f"identified from {path.name} by {METHOD_ISO}"
    line = f"identified from {path.name} by {METHOD_LINE}"
    estimates = (
        Estimate("valve.C", fit.C, gauss_newton_interval(fit.C, cov[0, 0], dof), iso),
        Estimate("valve.b", fit.b, gauss_newton_interval(fit.b, cov[1, 1], dof), iso),
        Estimate("valve.a0", fit.a0, (min(a0_lo, fit.a0), max(a0_hi, fit.a0)), line),
        Estimate("valve.a1", fit.a1, (min(a1_lo, fit.a1), max(a1_hi, fit.a1)), line),
    )
    return ValveCalibration(path, data, fit, estimates)
