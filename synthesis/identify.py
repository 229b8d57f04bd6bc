"""System identification of the valve (paper Sec. III-A, Fig. 4) and the arm (Sec. III-B).

Valve, from static samples (dc, p_up, p_down, mdot):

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

Arm, from a periodic experiment (t, dp, alpha): a Newman-phase multisine in Delta p over
0.1-4 Hz; the transient periods are discarded, 12 periods averaged, the frequency response
estimated at the excited lines (DFT of the averaged input and output) and k, omega0, delta,
T of eq. (4) fitted to the complex response (log-magnitude and phase residuals): the
"linear" fit. Joint friction makes the arm nonlinear and that fit absorbs it as damping
(on the reference plant delta +16 %, T +2.9 ms). The friction-aware grey-box refinement
starts from it and fits, in the time domain, eq. (5) with LuGre friction (one level Fc,
bristle stiffness sigma0 and damping sigma1; no Stribeck term) driven by the averaged
Delta p period, delayed by T, to the averaged alpha period in its periodic steady state.

Experiments on the simulated plant (``simulate_*``) use the plant's own valve functions and
the jax rollout with the ideal actuator, so the fits can be checked against known truth.
Sources: CSV files and the runtime's MCAP telemetry (``/tick``). Units are SI throughout
(Pa absolute, kg/s, rad, s) unless a name says otherwise.
"""

from __future__ import annotations

import csv
import functools
import io
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from scipy.optimize import least_squares, linprog

from runtime.errors import ConfigError
from runtime.fileio import read_text
from runtime.physics.params import GasParams, PlantParams
from runtime.physics.plant import ALPHA, StepConfig
from runtime.physics.valve import averaged_open_fraction, iso6358_flow, resolved_open_fraction
from runtime.telemetry import MCAP_MAGIC, TICK_TOPIC, read_log
from runtime.units import BAR

VALVE_COLUMNS = ("dc", "p_up", "p_down", "mdot")
ARM_COLUMNS = ("t", "dp", "alpha")
MCAP_FIELDS = ("t", "p_a", "p_b", "alpha")

# Paper Sec. III-A / Fig. 4: duty steps of 0.01 for small duty, 0.1 above 0.2.
PAPER_DUTIES = np.concatenate([np.arange(1, 21) / 100.0, np.arange(3, 11) / 10.0])
# Source pressures of the simulated valve experiment [Pa gauge]: 0.2 ... 3 bar in 0.1 bar
# (the paper gives none; with 0.25 bar steps the noisy fit of b scatters 2.6 % rms).
VALVE_SOURCE_GAUGE = np.arange(2, 31) * 0.1 * BAR
MDOT_SIGMA = 1.0e-5  # kg/s, assumed flow-meter noise (0.2 % of the 3 bar full-open flow)

MIN_FULL_OPEN = 3  # dc = 1 samples needed for C and b
MIN_SUBSONIC = 2  # of them with p_down/p_up > b (b is invisible in choked flow)
DECIDABLE_SIGMAS = 8.0  # a sample enters the dead band fit if dc * mdot_f0 > 8 sigma_mdot
MAX_LINE_SPREAD = 0.03  # duty; separating lines further apart than this: line not determined
MIN_LINES = 6  # excited lines needed for the four parameters of eq. (4)
EXCITED_FRACTION = 0.01  # a line is excited if its input amplitude exceeds 1 % of the largest
MAX_GAP = 2.5  # largest tolerated sampling gap, in median sampling intervals


# ----------------------------------------------------------------------------- data


@dataclass(frozen=True)
class ValveData:
    """Static valve samples, each (n,): duty [-], p_up, p_down [Pa abs], mdot [kg/s]."""

    dc: np.ndarray
    p_up: np.ndarray
    p_down: np.ndarray
    mdot: np.ndarray

    def columns(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in VALVE_COLUMNS}


@dataclass(frozen=True)
class ArmData:
    """Arm time series, each (n,): time [s], Delta p = p_A - p_B [Pa], alpha [rad]."""

    t: np.ndarray
    dp: np.ndarray
    alpha: np.ndarray

    def columns(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in ARM_COLUMNS}


def _finite_column(name: str, values) -> np.ndarray:
    """(n,) float array, or ConfigError naming the column if a value is missing/non-finite."""
    array = np.asarray(values, dtype=float)
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        raise ConfigError(name, f"{bad.size} missing or non-finite value(s), first at row {bad[0]}")
    return array


def read_csv_columns(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The ``required`` columns of a CSV file with a header row, as (n,) float arrays.

    Extra columns are ignored. Raises ConfigError naming the file (missing, empty) or the
    first missing column or the column holding a value that is not a finite number.
    """
    if path.is_file() and path.read_bytes()[:8] == MCAP_MAGIC:
        raise ConfigError(str(path), "is an MCAP telemetry log, not CSV: give it a .mcap name")
    text = read_text(path)
    try:
        rows = [row for row in csv.reader(io.StringIO(text, newline="")) if row]
    except csv.Error as exc:
        raise ConfigError(str(path), f"not a CSV file: {exc}") from None
    if not rows:
        raise ConfigError(str(path), "empty file (expected a header row)")
    header = [h.strip() for h in rows[0]]
    missing = [name for name in required if name not in header]
    if missing:
        raise ConfigError(
            f"{path.name}:{missing[0]}", f"missing column(s) {missing}; header is {header}"
        )
    out = {}
    for name in required:
        j = header.index(name)
        try:
            values = [float(row[j]) for row in rows[1:]]
        except (ValueError, IndexError):
            raise ConfigError(f"{path.name}:{name}", "a value is not a number") from None
        out[name] = _finite_column(f"{path.name}:{name}", values)
    return out


def write_csv(path: Path, columns: dict[str, np.ndarray]) -> None:
    """Write equal-length (n,) columns with a header row (full float precision)."""
    names = list(columns)
    table = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    np.savetxt(path, table, delimiter=",", header=",".join(names), comments="", fmt="%.17g")


def read_valve_csv(path: Path) -> ValveData:
    """Valve samples from CSV columns dc [-], p_up, p_down [Pa abs], mdot [kg/s]."""
    return ValveData(**read_csv_columns(path, VALVE_COLUMNS))


def read_arm_csv(path: Path) -> ArmData:
    """Arm series from CSV columns t [s], dp [Pa], alpha [rad]."""
    return ArmData(**read_csv_columns(path, ARM_COLUMNS))


def read_arm_mcap(path: Path) -> ArmData:
    """Arm series from a runtime telemetry log: channel ``/tick`` with t, p_a, p_b, alpha.

    Raises:
        ConfigError: the file is not a telemetry log, has no ``/tick`` channel, or its
            ticks lack one of the fields or hold non-finite values in them.
    """
    log = read_log(path)
    missing = [name for name in MCAP_FIELDS if name not in log.fields]
    if missing:
        raise ConfigError(f"{TICK_TOPIC}.{missing[0]}", f"field(s) {missing} not in the log")
    ticks = {name: _finite_column(f"{TICK_TOPIC}.{name}", log.ticks[name]) for name in MCAP_FIELDS}
    return ArmData(t=ticks["t"], dp=ticks["p_a"] - ticks["p_b"], alpha=ticks["alpha"])


# ----------------------------------------------------------------------------- valve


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
        _finite_column(name, values)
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


def simulate_valve_experiment(
    params: PlantParams,
    *,
    duties: np.ndarray = PAPER_DUTIES,
    source_gauge: np.ndarray = VALVE_SOURCE_GAUGE,
    pwm: str = "resolved",
    noise: bool = True,
    seed: int = 0,
) -> ValveData:
    """Static flow test of one plant valve (Sec. III-A): outlet at ambient, the source set to
    each of ``source_gauge`` [Pa gauge], every duty of ``duties`` held for one PWM period.

    The mean flow over the period is the plant's ISO 6358 flow times its open fraction:
    ``resolved`` integrates the pulse with its switching delay (steady PWM: the previous
    period had the same duty), ``averaged`` uses eq. (3) directly. With ``noise`` the
    pressures carry the sensor noise of ``params.sensors`` and the flow MDOT_SIGMA.
    Returns (n_duties * n_pressures,) samples.
    """
    v, gas = params.valve, params.gas
    dc, p_g = (a.ravel() for a in np.meshgrid(duties, source_gauge))
    p_up, p_down = p_g + gas.p0, np.full_like(p_g, gas.p0)
    mdot_f0 = iso6358_flow(p_up, p_down, v.C, v.b, v.r_lam, gas, xp=np)
    if pwm == "resolved":
        fraction = resolved_open_fraction(dc, dc, mdot_f0, 0.0, 1.0 / v.f_pwm, v, xp=np)
    elif pwm == "averaged":
        fraction = averaged_open_fraction(dc, mdot_f0, v, xp=np)
    else:
        raise ConfigError("pwm", f"{pwm!r} is not 'resolved' or 'averaged'")
    mdot = fraction * mdot_f0
    if noise:
        rng = np.random.default_rng(seed)
        sigma = params.sensors.pressure_sigma
        p_up = p_up + sigma * rng.standard_normal(p_up.shape)
        p_down = p_down + sigma * rng.standard_normal(p_down.shape)
        mdot = mdot + MDOT_SIGMA * rng.standard_normal(mdot.shape)
    return ValveData(dc=dc, p_up=p_up, p_down=p_down, mdot=mdot)


# ----------------------------------------------------------------------------- arm


@dataclass(frozen=True)
class Multisine:
    """A periodic sum of cosines with Newman phases, sampled over one period.

    freqs: (N,) line frequencies [Hz] (multiples of 1/period); phases: (N,) [rad],
    phi_k = pi k^2 / N; signal: (M,) one period at ``sample_rate`` [Pa]; crest_factor:
    max |signal| / rms(signal) [-].
    """

    period: float
    sample_rate: float
    freqs: np.ndarray
    phases: np.ndarray
    signal: np.ndarray
    crest_factor: float


def crest_factor(signal: np.ndarray) -> float:
    """max |x| / rms(x) of a zero-mean (M,) signal [-]."""
    return float(np.max(np.abs(signal)) / np.sqrt(np.mean(signal**2)))


def newman_multisine(
    *,
    f_min: float = 0.1,
    f_max: float = 4.0,
    period: float = 10.0,
    sample_rate: float = 200.0,
    peak: float = 0.3 * BAR,
) -> Multisine:
    """Flat-spectrum multisine on every line k/period in [f_min, f_max] Hz, Newman phases,
    scaled to the ``peak`` [Pa] of its samples (one period, period * sample_rate samples).

    The default 0.3 bar keeps the reference arm at |alpha| <= 0.70 rad, clear of the end
    stops at 0.96 rad; at 0.5 bar it reaches them and the fit is off by 6 % in omega0
    even without friction. Smaller peaks let the joint friction weigh more.
    """
    n_samples = round(period * sample_rate)
    if abs(n_samples - period * sample_rate) > 1e-9 * n_samples:
        raise ConfigError("period", f"{period} s is not a whole number of samples")
    harmonics = np.arange(math.ceil(f_min * period - 1e-9), math.floor(f_max * period + 1e-9) + 1)
    harmonics = harmonics[harmonics > 0]
    if harmonics.size < MIN_LINES:
        raise ConfigError(
            "fmin", f"{harmonics.size} lines in [{f_min}, {f_max}] Hz; need >= {MIN_LINES}"
        )
    k = np.arange(1, harmonics.size + 1)
    phases = np.pi * k**2 / harmonics.size
    t = np.arange(n_samples) / sample_rate
    freqs = harmonics / period
    signal = np.cos(2.0 * np.pi * freqs[:, None] * t[None, :] + phases[:, None]).sum(axis=0)
    signal *= peak / np.max(np.abs(signal))
    return Multisine(period, sample_rate, freqs, phases, signal, crest_factor(signal))


def simulate_arm_experiment(
    params: PlantParams,
    excitation: Multisine,
    *,
    n_periods: int = 13,
    config: StepConfig | None = None,
    noise: bool = True,
    seed: int = 0,
) -> ArmData:
    """The arm driven by the ideal actuator (Delta p imposed) with the multisine repeated
    ``n_periods`` times, from rest, with the plant's friction and end stops (jax rollout).

    As in the paper the pendulum is detached: eq. (5) has no back-coupling, so alpha does
    not depend on it, but the plant's pendulum would fall from upright and spin out of the
    rollout's envelope. It is made massless (m2 scaled by 1e-9) and laid flat (beta =
    pi/2), where neither the coupling (cos beta) nor the centrifugal term (sin 2 beta)
    moves it. The tick rate of ``config`` must equal the multisine's sample rate. With
    ``noise`` the recorded Delta p carries two pressure sensors' noise and alpha the mocap
    noise (no mocap latency: a real log's T includes it). Returns n_periods * M + 1
    samples.

    Raises:
        ConfigError: the rates differ, or the rollout failed (non-finite or diverged).
    """
    import jax
    import jax.numpy as jnp

    from synthesis.simulate import STATUS_NAMES, STATUS_OK, initial_state_jax, rollout

    config = config or StepConfig()
    if config.tick_rate != excitation.sample_rate:
        raise ConfigError("tick_rate", "the multisine must be sampled at the tick rate")
    dp = np.concatenate([np.tile(excitation.signal, n_periods), excitation.signal[:1]])
    detached = params.replace(**{"pendulum.m2": params.pendulum.m2 * 1e-9})

    def run(p, drive):
        state0 = initial_state_jax(p, config, beta=0.5 * np.pi)
        return rollout(p, state0, drive, config, ideal_actuator=True)

    result = jax.jit(run)(detached, jnp.asarray(dp))
    if int(result.status) != STATUS_OK:
        raise ConfigError(
            "simulate",
            f"arm rollout {STATUS_NAMES[int(result.status)]} at tick {int(result.failed_tick)}",
        )
    t = np.arange(dp.size) / config.tick_rate
    alpha = np.asarray(result.x)[:, ALPHA]
    if noise:
        rng = np.random.default_rng(seed)
        s = params.sensors
        dp = dp + math.sqrt(2.0) * s.pressure_sigma * rng.standard_normal(dp.shape)
        alpha = alpha + s.mocap_sigma * rng.standard_normal(alpha.shape)
    return ArmData(t=t, dp=dp, alpha=alpha)


@dataclass(frozen=True)
class FrfEstimate:
    """Frequency response at the excited lines: freqs (L,) [Hz], G (L,) [rad/Pa] complex;
    crest_factor of the averaged input period [-]; alpha_peak: max |alpha| over the
    averaged periods [rad]."""

    freqs: np.ndarray
    G: np.ndarray
    crest_factor: float
    alpha_peak: float


def _uniform_periods(data: ArmData, *, period: float, n_average: int, n_discard: int):
    """(n_average, M) input and output periods on a uniform grid (linear interpolation).

    Raises ConfigError: time not strictly increasing, a sampling gap, or too few periods.
    """
    for name, values in data.columns().items():
        _finite_column(name, values)
    t = np.asarray(data.t, dtype=float)
    dt = np.diff(t)
    if t.size < 2:
        raise ConfigError("t", f"{t.size} sample(s): not a time series")
    if np.any(dt <= 0.0):
        first = int(np.argmax(dt <= 0.0)) + 1
        raise ConfigError("t", f"time must be strictly increasing (fails at row {first})")
    step = float(np.median(dt))
    if np.max(dt) > MAX_GAP * step:
        gap = int(np.argmax(dt))
        raise ConfigError("t", f"sampling gap of {dt[gap]:.4g} s at t = {t[gap]:.4g} s")
    m = round(period / step)
    needed = (n_discard + n_average) * period
    held = t[-1] - t[0] + step
    if held < needed - 0.5 * step:
        raise ConfigError(
            "t",
            f"{held / period:.2f} periods of {period} s in the data; need {n_discard} "
            f"discarded + {n_average} averaged = {n_discard + n_average}",
        )
    grid = t[0] + n_discard * period + np.arange(n_average * m) * (period / m)
    u = np.interp(grid, t, data.dp).reshape(n_average, m)
    y = np.interp(grid, t, data.alpha).reshape(n_average, m)
    return u, y


def check_experiment(
    *, period: float, n_average: int, n_discard: int, f_min: float, f_max: float
) -> None:
    """Raise ConfigError naming the first option of a periodic experiment that is invalid:
    period [s] > 0, n_average >= 1, n_discard >= 0, 0 < f_min < f_max [Hz]."""
    checks = (
        ("period", period > 0.0, "must be > 0 s"),
        ("average", n_average >= 1, "must be >= 1 period"),
        ("discard", n_discard >= 0, "must be >= 0 periods"),
        ("fmin", 0.0 < f_min < f_max, "need 0 < fmin < fmax"),
    )
    for key, ok, message in checks:
        if not ok:
            raise ConfigError(key, message)


def estimate_frf(
    data: ArmData,
    *,
    period: float = 10.0,
    n_average: int = 12,
    n_discard: int = 1,
    f_min: float = 0.1,
    f_max: float = 4.0,
) -> FrfEstimate:
    """Empirical transfer function Delta p -> alpha at the excited multisine lines.

    The first ``n_discard`` periods (the transient) are dropped, the next ``n_average``
    averaged; G(f_k) = Y_k / U_k from the DFT of the averaged periods at the lines k/period
    in [f_min, f_max] whose input amplitude is at least 1 % of the largest one there.

    Raises:
        ConfigError: bad time axis, too few periods, or fewer than 6 excited lines.
    """
    check_experiment(
        period=period, n_average=n_average, n_discard=n_discard, f_min=f_min, f_max=f_max
    )
    u, y = _uniform_periods(data, period=period, n_average=n_average, n_discard=n_discard)
    u_mean, y_mean = u.mean(axis=0), y.mean(axis=0)
    freqs = np.fft.rfftfreq(u_mean.size, d=period / u_mean.size)
    U, Y = np.fft.rfft(u_mean), np.fft.rfft(y_mean)
    band = (freqs >= f_min - 1e-9) & (freqs <= f_max + 1e-9) & (freqs > 0.0)
    amplitude = np.abs(U)
    lines = band & (amplitude >= EXCITED_FRACTION * np.max(amplitude[band], initial=0.0))
    if np.count_nonzero(lines) < MIN_LINES:
        raise ConfigError(
            "dp",
            f"{np.count_nonzero(lines)} excited lines in [{f_min}, {f_max}] Hz with period "
            f"{period} s; need >= {MIN_LINES}",
        )
    G = Y[lines] / U[lines]
    if np.any(G == 0.0):
        raise ConfigError("alpha", "no response at the excited lines (alpha constant?)")
    return FrfEstimate(
        freqs=freqs[lines],
        G=G,
        crest_factor=crest_factor(u_mean - u_mean.mean()),
        alpha_peak=float(np.max(np.abs(y))),
    )


@dataclass(frozen=True)
class ArmFit:
    """Eq. (4): G(s) = k w0^2 / (s^2 + 2 delta w0 s + w0^2) e^{-sT}.

    k [rad/Pa], omega0 [rad/s], delta [-], T [s]; rms_log_mag [-] and rms_phase [rad] of
    the final residuals.
    """

    k: float
    omega0: float
    delta: float
    T: float
    rms_log_mag: float
    rms_phase: float


def second_order_delay(freqs, k, omega0, delta, T):
    """Eq. (4) at ``freqs`` [Hz], (L,) complex [rad/Pa]."""
    s = 2j * np.pi * np.asarray(freqs)
    return k * omega0**2 / (s**2 + 2.0 * delta * omega0 * s + omega0**2) * np.exp(-s * T)


def _levy_start(freqs, G) -> tuple[float, float, float]:
    """(k, omega0, delta) from the linear least-squares fit of G (s^2 + a1 s + a0) = b0."""
    s = 2j * np.pi * freqs
    a = np.column_stack([np.ones_like(G), -s * G, -G])
    rhs = s**2 * G
    theta = np.linalg.lstsq(np.vstack([a.real, a.imag]), np.hstack([rhs.real, rhs.imag]))[0]
    b0, a1, a0 = theta
    if min(b0, a1, a0) <= 0.0:  # not a stable positive-gain second order: a neutral start
        return float(np.abs(G[0])), float(2.0 * np.pi * freqs[-1]), 0.5
    omega0 = math.sqrt(a0)
    return float(b0 / a0), omega0, float(a1 / (2.0 * omega0))


def fit_second_order_delay(freqs, G) -> ArmFit:
    """Fit eq. (4) to a measured response (L,) complex at freqs (L,) [Hz].

    Residual per line: log(G_model / G), i.e. log-magnitude ratio (real part) and phase
    difference wrapped to (-pi, pi] (imaginary part), equally weighted; bounded nonlinear
    least squares (scipy) from Levy's linear fit, delay from 0.
    """
    k0, w0, d0 = _levy_start(freqs, G)

    def residual(theta):
        ratio = np.log(second_order_delay(freqs, *theta) / G)
        return np.concatenate([ratio.real, ratio.imag])

    sol = least_squares(
        residual,
        [k0, w0, min(max(d0, 0.01), 4.0), 0.0],
        bounds=([0.0, 0.0, 0.0, 0.0], [np.inf, np.inf, 5.0, 0.1]),
        x_scale=[k0, w0, 0.1, 1e-3],
    )
    r = residual(sol.x).reshape(2, -1)
    k, omega0, delta, T = (float(v) for v in sol.x)
    rms = np.sqrt(np.mean(r**2, axis=1))
    return ArmFit(k, omega0, delta, T, float(rms[0]), float(rms[1]))


def arm_errors(fit: ArmFit | FrictionFit, params: PlantParams) -> dict[str, float]:
    """Fit minus truth: relative for k, omega0, delta; absolute for T [s]."""
    a = params.arm
    return {
        "k_rel": fit.k / a.k - 1.0,
        "omega0_rel": fit.omega0 / a.omega0 - 1.0,
        "delta_rel": fit.delta / a.delta - 1.0,
        "T": fit.T - a.delay,
    }


def negligible_friction(params: PlantParams) -> PlantParams:
    """The plant with joint friction 1e6 times below the reference (LuGre kept, inert)."""
    f = params.friction
    return params.replace(
        **{"friction.Fs": f.Fs * 1e-6, "friction.Fc": f.Fc * 1e-6, "friction.sigma1": 0.0}
    )


# ----------------------------------------------------------------------------- arm, grey box

ARM_MODELS = ("linear", "friction")
RK4_STEP = 1e-3  # s, longest integration step of the grey-box model (5 per 200 Hz sample)
WARMUP_DECAYS = 15.0  # warm-up before the compared period: 15 time constants 1/(delta omega0)
MAX_WARMUP_PERIODS = 2.0
# Start of the friction parameters, relative to the arm: Coulomb level 2 % of the input rms;
# bristle stiffness 10 times the arm's 1/k; bristle damping for a presliding mode damping
# ratio of 0.5 (the presliding mode: eq. (5) with the stiffness 1/k + sigma0).
FC_START_OF_RMS = 0.02
BRISTLE_STIFFNESS_START = 10.0
BRISTLE_DAMPING_START = 0.5
# Bristle bounds: the presliding mode's frequency and its damping rate times the RK4 step
# at most 1 (resolved, and well inside RK4's stability region); at least 1e-9 of that.
BRISTLE_RANGE = 1e-9


@dataclass(frozen=True)
class PeriodAverage:
    """The averaged periodic steady state on a uniform grid: period [s]; dp (M,) [Pa] and
    alpha (M,) [rad], sample m at m * period / M after the discarded periods."""

    period: float
    dp: np.ndarray
    alpha: np.ndarray


def average_period(
    data: ArmData, *, period: float = 10.0, n_average: int = 12, n_discard: int = 1
) -> PeriodAverage:
    """Mean of the ``n_average`` periods after the first ``n_discard`` (see estimate_frf).

    Raises ConfigError: time not strictly increasing, a sampling gap, or too few periods.
    """
    u, y = _uniform_periods(data, period=period, n_average=n_average, n_discard=n_discard)
    return PeriodAverage(period, u.mean(axis=0), y.mean(axis=0))


@dataclass(frozen=True)
class FrictionFit:
    """Eq. (5) with joint friction, fitted in the time domain to the averaged period.

    Arm (eq. (4)/(5)): k [rad/Pa], omega0 [rad/s], delta [-], T [s]. Friction, an
    equivalent pressure subtracted from the delayed Delta p: LuGre without the Stribeck
    term (g(v) = Fc): Coulomb level Fc [Pa], bristle stiffness sigma0 [Pa/rad] and damping
    sigma1 [Pa s/rad]. offset: constant added to the simulated alpha [rad]. rms: residual
    alpha rms [rad]; rms_linear: the same for the linear fit (eq. (4) without friction,
    offset removed) [rad]; nfev: model evaluations; converged: least squares met a
    tolerance; fit_s: wall time of the refinement (with compilation) [s].
    """

    k: float
    omega0: float
    delta: float
    T: float
    Fc: float
    sigma0: float
    sigma1: float
    offset: float
    rms: float
    rms_linear: float
    nfev: int
    converged: bool
    fit_s: float


class _Arm(NamedTuple):
    """Eq. (5) coefficients for ``arm_acceleration``: k [rad/bar], omega0 [rad/s], delta."""

    k: Any
    omega0: Any
    delta: Any


class _Friction(NamedTuple):
    """LuGre coefficients for ``lugre`` in bar: Fs = Fc (no Stribeck term, vs unused)."""

    Fs: Any
    Fc: Any
    sigma0: Any
    sigma1: Any
    vs: float = 1.0


def _delayed_stage_inputs(dp_bar, t_samples, *, n_warm: int, substeps: int):
    """Delta p [bar] at the RK4 stage times, delayed by ``t_samples`` (T in samples).

    The period ``dp_bar`` (M,) repeats; the run starts ``n_warm`` samples before the
    compared period. Linear interpolation between samples (the fractional delay), as the
    plant ramps the imposed Delta p over a tick. Returns ((n_warm + M) * substeps, 3): per
    RK4 step the input at its start, middle and end.
    """
    import jax.numpy as jnp

    m = dp_bar.shape[0]
    n_steps = (n_warm + m) * substeps
    pos = jnp.arange(2 * n_steps + 1) / (2.0 * substeps) - n_warm - t_samples
    j = jnp.floor(pos)
    w = pos - j
    j = j.astype(int) % m
    u = dp_bar[j] * (1.0 - w) + dp_bar[(j + 1) % m] * w
    taps = 2 * np.arange(n_steps)[:, None] + np.arange(3)[None, :]
    return u[taps]


def _simulate_period(theta, dp_bar, *, n_warm: int, substeps: int, sample_time: float):
    """Alpha (M,) [rad] of eq. (5) + friction over the period, after a warm-up from rest.

    theta (8,): k [rad/bar], omega0 [rad/s], delta, T [ms], Fc [bar], ln sigma0
    [ln bar/rad], ln sigma1 [ln bar s/rad], offset [mrad]. State (alpha, alpha', z);
    ``substeps`` RK4 steps per sample, the LuGre relaxation bounded by the step (``lugre``).
    """
    import jax
    import jax.numpy as jnp

    from runtime.physics.integrate import rk4_step
    from runtime.physics.mechanics import arm_acceleration, lugre

    k, omega0, delta, t_ms, fc, log_s0, log_s1, offset = theta
    arm = _Arm(k, omega0, delta)
    friction = _Friction(fc, fc, jnp.exp(log_s0), jnp.exp(log_s1))
    h = sample_time / substeps
    inputs = _delayed_stage_inputs(
        dp_bar, 1e-3 * t_ms / sample_time, n_warm=n_warm, substeps=substeps
    )

    def rhs(x, u):
        force, z_rate = lugre(x[1], x[2], friction, xp=jnp, dt=h)
        return jnp.stack([x[1], arm_acceleration(x[0], x[1], u - force, arm), z_rate])

    def step(x, u):
        stages = {0.0: u[0], 0.5: u[1], 1.0: u[2]}
        return rk4_step(lambda xs, theta_s: rhs(xs, stages[theta_s]), x, h), x[0]

    _, alpha = jax.lax.scan(step, jnp.zeros(3), inputs)
    alpha = alpha[::substeps]
    return alpha[n_warm:] + 1e-3 * offset


@functools.lru_cache(maxsize=8)
def _period_model(n_warm: int, substeps: int, sample_time: float):
    """Jitted (simulate, jacobian) of ``_simulate_period`` for these static settings."""
    import jax

    def simulate(theta, dp_bar):
        return _simulate_period(
            theta, dp_bar, n_warm=n_warm, substeps=substeps, sample_time=sample_time
        )

    return jax.jit(simulate), jax.jit(jax.jacfwd(simulate))


def _warmup_samples(start: ArmFit, avg: PeriodAverage) -> int:
    """Warm-up [samples] before the compared period: WARMUP_DECAYS time constants
    1/(delta omega0) of the start, rounded up to quarter periods (so that runs of similar
    arms share one compiled model), at most MAX_WARMUP_PERIODS periods."""
    m = avg.dp.size
    quarter = max(m // 4, 1)
    decay = WARMUP_DECAYS / max(start.delta * start.omega0, 1e-9) / avg.period * m
    return min(quarter * math.ceil(decay / quarter), round(MAX_WARMUP_PERIODS * m))


def _bristle_limits(start: ArmFit, h: float) -> tuple[float, float]:
    """Largest sigma0 [bar/rad] and sigma1 [bar s/rad] that the RK4 step h [s] resolves:
    presliding frequency omega0 sqrt(1 + k sigma0) <= 1/h, damping rate omega0^2 k sigma1
    <= 1/h, for the start's k and omega0.

    Raises ConfigError when h omega0 >= 0.5: the step would not resolve the arm itself.
    """
    k_bar, omega0 = start.k * BAR, start.omega0
    if not h * omega0 < 0.5:
        raise ConfigError(
            "omega0",
            f"the linear fit's {omega0:.4g} rad/s is beyond what the grey-box model's "
            f"{1e3 * h:g} ms step resolves; use the linear model (--model linear)",
        )
    sigma0 = (1.0 / (h * omega0) ** 2 - 1.0) / k_bar
    return sigma0, 1.0 / (h * omega0**2 * k_bar)


def _friction_start(avg: PeriodAverage, start: ArmFit) -> np.ndarray:
    """theta (8,) of ``_simulate_period`` from the linear fit and the FC/BRISTLE starts."""
    k_bar = start.k * BAR
    sigma0 = BRISTLE_STIFFNESS_START / k_bar
    presliding_omega = start.omega0 * math.sqrt(1.0 + k_bar * sigma0)
    sigma1 = 2.0 * BRISTLE_DAMPING_START * presliding_omega / (start.omega0**2 * k_bar)
    fc = FC_START_OF_RMS * float(np.std(avg.dp)) / BAR
    return np.array(
        [
            k_bar,
            start.omega0,
            start.delta,
            1e3 * start.T,
            fc,
            math.log(sigma0),
            math.log(sigma1),
            0.0,
        ]
    )


def fit_friction_model(avg: PeriodAverage, start: ArmFit) -> FrictionFit:
    """Refine eq. (5) plus joint friction on the averaged period, from the linear fit.

    Output error in alpha [rad], all samples equally weighted: the model (``_simulate_period``)
    is driven by the measured averaged Delta p, delayed by T, and run for a warm-up of 15
    time constants 1/(delta omega0) of the start (at most two periods, the period repeated)
    before the compared period, so it is compared in its periodic steady state. Bounded
    nonlinear least squares (scipy, trust region) with the exact Jacobian (jax forward
    mode). The friction is LuGre with one level: the Stribeck term (a static level above Fc
    below a velocity vs) is left out, the multisine does not pin it down.
    """
    began = time.perf_counter()
    sample_time = avg.period / avg.dp.size
    substeps = math.ceil(sample_time / RK4_STEP - 1e-9)
    simulate, jacobian = _period_model(_warmup_samples(start, avg), substeps, sample_time)
    dp_bar = avg.dp / BAR
    theta0 = _friction_start(avg, start)
    fc_max = float(np.max(np.abs(dp_bar)))
    s0_max, s1_max = (math.log(v) for v in _bristle_limits(start, sample_time / substeps))
    floor = math.log(BRISTLE_RANGE)
    lower = [0.0, 0.0, 0.0, 0.0, 1e-6 * fc_max, s0_max + floor, s1_max + floor, -np.inf]
    upper = [np.inf, np.inf, 5.0, 100.0, fc_max, s0_max, s1_max, np.inf]
    sol = least_squares(
        lambda th: np.asarray(simulate(th, dp_bar)) - avg.alpha,
        np.clip(theta0, lower, upper),
        jac=lambda th: np.asarray(jacobian(th, dp_bar)),
        bounds=(lower, upper),
        x_scale="jac",
    )
    k_bar, omega0, delta, t_ms, fc, log_s0, log_s1, offset = (float(v) for v in sol.x)
    frictionless = np.concatenate([theta0[:4], [lower[4]], theta0[5:]])
    linear_miss = np.asarray(simulate(frictionless, dp_bar)) - avg.alpha
    return FrictionFit(
        k=k_bar / BAR,
        omega0=omega0,
        delta=delta,
        T=1e-3 * t_ms,
        Fc=fc * BAR,
        sigma0=math.exp(log_s0) * BAR,
        sigma1=math.exp(log_s1) * BAR,
        offset=1e-3 * offset,
        rms=float(np.sqrt(np.mean(sol.fun**2))),
        rms_linear=float(np.std(linear_miss)),
        nfev=int(sol.nfev),
        converged=bool(sol.status > 0),
        fit_s=time.perf_counter() - began,
    )


@dataclass(frozen=True)
class ArmIdentification:
    """One arm identification: model (``"linear"`` or ``"friction"``, the reported one);
    est: the frequency response at the excited lines; linear: eq. (4) fitted to it (the
    start of the refinement); friction: the friction-aware refinement (None for linear)."""

    model: str
    est: FrfEstimate
    linear: ArmFit
    friction: FrictionFit | None

    @property
    def fit(self) -> ArmFit | FrictionFit:
        """The reported model's fit (k [rad/Pa], omega0 [rad/s], delta [-], T [s])."""
        return self.linear if self.friction is None else self.friction


def check_arm_model(model: str, *, key: str = "model") -> None:
    """Raise ConfigError naming ``key`` unless ``model`` is one of ARM_MODELS."""
    if model not in ARM_MODELS:
        raise ConfigError(key, f"{model!r} is not one of {', '.join(ARM_MODELS)}")


def identify_arm(
    data: ArmData,
    *,
    model: str = "friction",
    period: float = 10.0,
    n_average: int = 12,
    n_discard: int = 1,
    f_min: float = 0.1,
    f_max: float = 4.0,
) -> ArmIdentification:
    """FRF estimate and eq. (4) fit (``estimate_frf``, ``fit_second_order_delay``); with
    ``model="friction"`` refined by ``fit_friction_model`` on the averaged period.

    Raises:
        ConfigError: ``model`` not in ARM_MODELS, or the data or experiment settings (see
            estimate_frf).
    """
    check_arm_model(model)
    periods = {"period": period, "n_average": n_average, "n_discard": n_discard}
    est = estimate_frf(data, **periods, f_min=f_min, f_max=f_max)
    linear = fit_second_order_delay(est.freqs, est.G)
    friction = None
    if model == "friction":
        friction = fit_friction_model(average_period(data, **periods), linear)
    return ArmIdentification(model, est, linear, friction)
