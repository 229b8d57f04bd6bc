"""The arm's frequency response and the linear fit of eq. (4) (paper Sec. III-B).

From a periodic experiment (t, dp, alpha): the transient periods are discarded, the next
ones averaged, the frequency response estimated at the excited lines (DFT of the averaged
input and output) and k, omega0, delta, T of eq. (4) fitted to the complex response
(log-magnitude and phase residuals): the "linear" fit. Joint friction makes the arm
nonlinear and this fit absorbs it as damping; ``synthesis.identify.friction`` refines it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import least_squares

from runtime.errors import ConfigError
from runtime.physics.params import PlantParams
from synthesis.identify.data import ArmData, finite_column

if TYPE_CHECKING:
    from synthesis.identify.friction import FrictionFit

MIN_LINES = 6  # excited lines needed for the four parameters of eq. (4)
EXCITED_FRACTION = 0.01  # a line is excited if its input amplitude exceeds 1 % of the largest
MAX_GAP = 2.5  # largest tolerated sampling gap, in median sampling intervals


def crest_factor(signal: np.ndarray) -> float:
    """max |x| / rms(x) of a zero-mean (M,) signal [-]."""
    return float(np.max(np.abs(signal)) / np.sqrt(np.mean(signal**2)))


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
        finite_column(name, values)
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
