"""The friction-aware grey-box refinement of the arm fit (paper Sec. III-B, eq. (5)).

Starts from the linear fit of eq. (4) and fits, in the time domain, eq. (5) with LuGre
friction (one level Fc, bristle stiffness sigma0 and damping sigma1; no Stribeck term)
driven by the averaged Delta p period, delayed by T, to the averaged alpha period in its
periodic steady state. The model is a jax scan of RK4 steps; its Jacobian is exact
(forward mode), the least squares scipy's.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from scipy.optimize import least_squares

from runtime.errors import ConfigError
from runtime.units import BAR
from synthesis.identify.arm import ArmFit, PeriodAverage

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
