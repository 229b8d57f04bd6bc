"""The static valve model from flow samples (paper Sec. III-A, Fig. 4, eq. (2), (3)).

1. C and b of ISO 6358 (standard form, with the square of the subsonic term that the seed's
   eq. (2) drops) by nonlinear least squares on the fully open (dc = 1) samples;
2. the bilinear model mdot = dc * mdot_f0 of eq. (3) outside the dead band, whose boundary
   is the straight line dc = a0 + a1 * mdot_f0 (Fig. 4). Every sample is classified as
   flowing (mdot above half of dc * mdot_f0, the midpoint between the two hypotheses) or
   blocked; the line is the one that separates the two classes with the largest margin in
   duty (a linear programme). Samples whose open flow dc * mdot_f0 is below 8 sigma of the
   flow noise (estimated from the data) cannot be told apart from a blocked valve and are
   left out of the line fit. Why a max-margin line and not "smallest flowing duty per
   level, then a line": the duty is stepped in 0.01, so each pressure level only brackets
   its boundary between its largest blocked and smallest flowing duty; every line that
   separates the classes passes through all brackets, so it is within one step of the
   true line wherever the data are, and the max-margin line runs near their middles. The
   smallest flowing duty alone is biased upwards by up to one step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares, linprog

from runtime.errors import ConfigError
from runtime.physics.params import GasParams, PlantParams
from synthesis.identify.data import ValveData, finite_column

MIN_FULL_OPEN = 3  # dc = 1 samples needed for C and b
MIN_SUBSONIC = 2  # of them with p_down/p_up > b (b is invisible in choked flow)
DECIDABLE_SIGMAS = 8.0  # a sample enters the dead band fit if dc * mdot_f0 > 8 sigma_mdot
MAX_LINE_SPREAD = 0.03  # duty; separating lines further apart than this: line not determined


def iso6358_standard(p_up, p_down, C, b, gas: GasParams):
    """ISO 6358 flow of a fully open valve [kg/s], standard form, broadcastable arrays.

    mdot = C rho0 p_up sqrt(T0/T) phi, phi = 1 for r = p_down/p_up <= b (choked), else
    sqrt(1 - ((r - b)/(1 - b))**2). C [m^3/(s Pa)], pressures absolute [Pa].
    """
    r = np.asarray(p_down) / np.asarray(p_up)
    x = np.clip((r - b) / (1.0 - b), 0.0, 1.0)
    return C * gas.rho0 * p_up * np.sqrt(gas.T0 / gas.T) * np.sqrt(1.0 - x * x)


@dataclass(frozen=True)
class ValveFit:
    """Identified static valve model (eq. (2), (3)).

    C [m^3/(s Pa)], b [-]; dead band dc < a0 + a1 mdot_f0 with a0 [-], a1 [s/kg];
    margin: half the duty gap between the classes along the line [-];
    line_spread: largest duty difference between two lines that both separate the
    classes, over the data's mdot_f0 range (the boundary's uncertainty) [-];
    bilinear_rms: rms of mdot - dc mdot_f0 over the flowing samples, relative to the
    largest mdot_f0 [-]; mdot_sigma: flow noise estimated from the residuals of eq. (3)
    [kg/s]; mdot_f0, flowing, decided: (n,) model full-open flow [kg/s], class, and
    whether the sample entered the dead band fit.
    """

    C: float
    b: float
    a0: float
    a1: float
    margin: float
    line_spread: float
    bilinear_rms: float
    mdot_sigma: float
    mdot_f0: np.ndarray
    flowing: np.ndarray
    decided: np.ndarray


def _check_valve_data(data: ValveData) -> None:
    n = {name: np.shape(v) for name, v in data.columns().items()}
    if len(set(n.values())) != 1 or len(n["dc"]) != 1:
        raise ConfigError("valve", f"columns must be 1-D of equal length, got shapes {n}")
    for name, values in data.columns().items():
        finite_column(name, values)
    if np.any((data.dc < 0.0) | (data.dc > 1.0)):
        raise ConfigError("dc", "duty cycles must lie in [0, 1]")
    if np.any(data.p_down <= 0.0) or np.any(data.p_up <= data.p_down):
        raise ConfigError("p_up", "pressures must be absolute [Pa] with p_up > p_down > 0")


def fit_iso6358(p_up, p_down, mdot, *, gas: GasParams) -> tuple[float, float]:
    """C [m^3/(s Pa)] and b [-] of ISO 6358 from full-open samples, each (n,).

    For a fixed b the flow is linear in C, so a scan over b with C in closed form gives
    the start; bounded nonlinear least squares (scipy) refines both on the absolute flow
    residual (flow-meter noise is additive).
    """
    scale = float(np.max(mdot))

    def residual(theta):
        C, b = theta[0] * 1e-8, theta[1]
        return (iso6358_standard(p_up, p_down, C, b, gas) - mdot) / scale

    grid = np.linspace(0.01, 0.95, 95)
    unit = [iso6358_standard(p_up, p_down, 1e-8, b, gas) for b in grid]
    c_best = [float(u @ mdot / (u @ u)) for u in unit]
    costs = [np.sum((c * u - mdot) ** 2) for c, u in zip(c_best, unit, strict=True)]
    i = int(np.argmin(costs))
    sol = least_squares(
        residual, [c_best[i], grid[i]], bounds=([1e-6, 1e-3], [np.inf, 0.999]), x_scale="jac"
    )
    return float(sol.x[0] * 1e-8), float(sol.x[1])


def _separating_lp(dc, m, flowing, objective, *, margin_bounds=(None, None)):
    """linprog over (a0, a1', t), a1' = a1 * max(m): flowing dc >= line + t, blocked dc <=
    line - t, t within ``margin_bounds``. ``objective``: cost vector (3,). Returns the
    scipy result."""
    sign = np.where(flowing, 1.0, -1.0)
    # flowing:  a0 + a1' m - dc + t <= 0 ; blocked: -a0 - a1' m + dc + t <= 0
    a_ub = np.column_stack([sign, sign * m, np.ones_like(m)])
    bounds = [(None, None), (None, None), margin_bounds]
    return linprog(objective, A_ub=a_ub, b_ub=sign * dc, bounds=bounds)


def fit_dead_band(dc, mdot_f0, flowing) -> tuple[float, float, float, float]:
    """Max-margin straight line dc = a0 + a1 mdot_f0 between blocked and flowing samples.

    Args: dc, mdot_f0 [kg/s], flowing (bool): (n,) each.
    Returns: a0 [-], a1 [s/kg], margin [-], and the spread [-]: how far apart in duty
    the lines that separate the classes can be, at either end of the data's mdot_f0 range.

    Raises:
        ConfigError: no blocked or no flowing sample, no separating line, or a spread
            above MAX_LINE_SPREAD (the boundary is bracketed at too few pressure levels).
    """
    if flowing.all() or not flowing.any():
        raise ConfigError("mdot", "need both zero-flow (dead band) and flowing samples")
    m_scale = float(np.max(mdot_f0))
    m = mdot_f0 / m_scale
    best = _separating_lp(dc, m, flowing, [0.0, 0.0, -1.0])
    if best.status != 0 or best.x[2] <= 0.0:
        raise ConfigError(
            "dc", "blocked and flowing samples are not separated by a straight dead band line"
        )
    spread = 0.0
    for end in (float(np.min(m)), 1.0):
        low, high = (
            _separating_lp(dc, m, flowing, [s, s * end, 0.0], margin_bounds=(0.0, 0.0))
            for s in (1.0, -1.0)
        )
        bounded = low.status == 0 and high.status == 0
        spread = max(spread, -high.fun - low.fun if bounded else np.inf)
    if spread > MAX_LINE_SPREAD:
        raise ConfigError(
            "dc",
            f"the dead band line is not determined: separating lines differ by {spread:.3g} "
            "in duty; bracket the boundary (blocked and flowing duties) at two or more "
            "source pressures",
        )
    return float(best.x[0]), float(best.x[1] / m_scale), float(best.x[2]), float(spread)


def identify_valve(data: ValveData, *, gas: GasParams) -> ValveFit:
    """Fit ISO 6358 (C, b) to the dc = 1 samples, then the dead band line to all of them.

    Raises:
        ConfigError: malformed columns, fewer than 3 full-open samples or fewer than 2 of
            them subsonic, or a dead band that the samples do not pin down.
    """
    _check_valve_data(data)
    full = data.dc == 1.0
    if np.count_nonzero(full) < MIN_FULL_OPEN:
        raise ConfigError("dc", f"need >= {MIN_FULL_OPEN} samples at dc = 1 for C and b")
    if np.max(data.mdot[full]) <= 0.0:
        raise ConfigError("mdot", "no flow in the dc = 1 samples")
    C, b = fit_iso6358(data.p_up[full], data.p_down[full], data.mdot[full], gas=gas)
    subsonic = np.count_nonzero(data.p_down[full] / data.p_up[full] > b)
    if subsonic < MIN_SUBSONIC:
        raise ConfigError(
            "p_up",
            f"need >= {MIN_SUBSONIC} full-open samples with p_down/p_up > b = {b:.3g} "
            "(b is not observable in choked flow); add lower source pressures",
        )
    mdot_f0 = iso6358_standard(data.p_up, data.p_down, C, b, gas)
    open_flow = data.dc * mdot_f0
    flowing = data.mdot > 0.5 * open_flow
    residual = data.mdot - np.where(flowing, open_flow, 0.0)
    sigma = float(1.4826 * np.median(np.abs(residual)))
    decided = open_flow > DECIDABLE_SIGMAS * sigma
    a0, a1, margin, spread = fit_dead_band(data.dc[decided], mdot_f0[decided], flowing[decided])
    miss = residual[flowing]
    return ValveFit(
        C=C,
        b=b,
        a0=a0,
        a1=a1,
        margin=margin,
        line_spread=spread,
        bilinear_rms=float(np.sqrt(np.mean(miss**2)) / np.max(mdot_f0)),
        mdot_sigma=sigma,
        mdot_f0=mdot_f0,
        flowing=flowing,
        decided=decided,
    )


def valve_model_flow(dc, mdot_f0, fit: ValveFit):
    """Eq. (3) with the fitted dead band: dc mdot_f0 outside it, 0 inside [kg/s]."""
    return np.where(dc >= fit.a0 + fit.a1 * mdot_f0, dc * mdot_f0, 0.0)


def valve_errors(fit: ValveFit, params: PlantParams) -> dict[str, float]:
    """Fit minus truth: relative for C and b, absolute for a0, a1, and the largest duty
    error of the dead band line over the mdot_f0 range of the data (``line_max``)."""
    v = params.valve
    m = np.array([fit.mdot_f0.min(), fit.mdot_f0.max()])
    line = (fit.a0 - v.a0) + (fit.a1 - v.a1) * m
    return {
        "C_rel": fit.C / v.C - 1.0,
        "b_rel": fit.b / v.b - 1.0,
        "a0": fit.a0 - v.a0,
        "a1": fit.a1 - v.a1,
        "line_max": float(np.max(np.abs(line))),
    }
