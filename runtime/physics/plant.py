"""The full plant: state layout, right-hand side, one integrator sub-step, sensors.

State vector ``x`` (last axis, SI units, absolute pressures):

====  ===========  =========================================================
idx   name         meaning
====  ===========  =========================================================
0     p_a          pressure in bladder A [Pa]
1     p_b          pressure in bladder B [Pa]
2     alpha        arm angle [rad]
3     alpha_rate   arm angular velocity [rad/s]
4     beta         pendulum deflection from upright [rad]
5     beta_rate    pendulum angular velocity [rad/s]
6     z            LuGre bristle deflection [rad]
7     m_a          net air mass into bladder A since t = 0 [kg]
8     m_b          net air mass into bladder B since t = 0 [kg]
9     m_src        air mass drawn from the source since t = 0 [kg]
====  ===========  =========================================================

Valves: 1 source->A, 2 A->ambient, 3 source->B, 4 B->ambient (paper Fig. 3). Duties are
held over one PWM period (= one 200 Hz tick), which is split into ``substeps`` RK4 steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from runtime.paper import INNER_RATE_HZ
from runtime.physics.chamber import bladder_volumes, pressure_rate
from runtime.physics.integrate import rk4_step
from runtime.physics.mechanics import (
    arm_acceleration,
    end_stop_acceleration,
    lugre,
    pendulum_acceleration,
)
from runtime.physics.params import PlantParams
from runtime.physics.valve import averaged_open_fraction, iso6358_flow, resolved_open_fraction
from runtime.xputil import clip

NX = 10
P_A, P_B, ALPHA, ALPHA_RATE, BETA, BETA_RATE, Z, M_A, M_B, M_SRC = range(NX)
STATE_NAMES = ("p_a", "p_b", "alpha", "alpha_rate", "beta", "beta_rate", "z", "m_a", "m_b", "m_src")
PWM_MODES = ("averaged", "resolved")
MIN_COVERED_DELAY = 0.010  # s, transport delay every StepConfig.covering buffers
# column masks of restriction_flows: four valves, then the two bypass throttles
_BYPASS_COLUMNS = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 1.0])
_VALVE_COLUMNS = 1.0 - _BYPASS_COLUMNS


@dataclass(frozen=True)
class StepConfig:
    """Static integration settings (not traced, not batched).

    Attributes:
        tick_rate: PWM and pressure-loop rate [Hz] (paper: 200 Hz).
        substeps: RK4 steps per tick; dt = 1 / (tick_rate * substeps).
        history: length of the delayed-Delta-p buffer in sub-steps (covers the largest delay).
        pwm: ``"averaged"`` (eq. (3)) or ``"resolved"`` (each pulse with switching delay).
    """

    tick_rate: float = INNER_RATE_HZ
    substeps: int = 20
    history: int = 64
    pwm: str = "averaged"

    @classmethod
    def covering(cls, substeps: int, *, pwm: str = "averaged", delay: float = 0.0) -> StepConfig:
        """``substeps`` per 200 Hz tick with a Delta-p history covering ``delay`` [s], and
        at least :data:`MIN_COVERED_DELAY` (the plant files' delays stay below it)."""
        covered = max(delay, MIN_COVERED_DELAY)
        return cls(
            substeps=substeps, history=math.ceil(covered * INNER_RATE_HZ * substeps) + 2, pwm=pwm
        )

    def __post_init__(self):
        if self.pwm not in PWM_MODES:
            raise ValueError(f"pwm: {self.pwm!r} is not one of {PWM_MODES}")
        if self.substeps < 1 or self.history < 2:
            raise ValueError("substeps must be >= 1 and history >= 2")

    @property
    def dt(self) -> float:
        return 1.0 / (self.tick_rate * self.substeps)

    def max_delay(self) -> float:
        """Largest transport delay [s] the history buffer can represent."""
        return (self.history - 1) * self.dt


class PlantState(NamedTuple):
    """Everything the plant carries from one sub-step to the next.

    x: (..., NX) continuous state; dp_history: (..., history) actual Delta p [Pa] at the
    last sub-step boundaries, newest first; duty_prev: (..., 4) duties of the previous
    PWM period (a resolved pulse may run into the next period).
    """

    x: Any
    dp_history: Any
    duty_prev: Any


def restriction_flows(params: PlantParams, p_a, p_b, *, xp: Any):
    """Flows through all six restrictions when fully open, (..., 6) [kg/s].

    Columns: valves 1-4 (source->A, A->ambient, source->B, B->ambient), then the bypass
    throttles of A and B to ambient (zero when the bypass is disabled) together with the
    bladder leaks (``bypass.C_leak``, in parallel, same critical ratio); each is positive
    along its path and reverses with the pressures. One vectorised ISO 6358 evaluation.
    """
    v, bp, gas = params.valve, params.bypass, params.gas
    src = params.supply.p_src + 0.0 * p_a
    amb = gas.p0 + 0.0 * p_a
    upstream = xp.stack([src, p_a, src, p_b, p_a, p_b], axis=-1)
    downstream = xp.stack([p_a, amb, p_b, amb, amb, amb], axis=-1)
    to_ambient = bp.enabled * bp.C + bp.C_leak  # exactly bp.enabled * bp.C at C_leak = 0
    conductance = v.C * _VALVE_COLUMNS + to_ambient * _BYPASS_COLUMNS
    ratio = v.b * _VALVE_COLUMNS + bp.b * _BYPASS_COLUMNS
    return iso6358_flow(upstream, downstream, conductance, ratio, v.r_lam, gas, xp=xp)


def plant_rhs(
    params: PlantParams, x, open_fraction, dp_delayed, *, xp: Any, dt: float, pneumatics=True
):
    """dx/dt of the full plant.

    Args:
        x: (..., NX) state. open_fraction: (..., 4) valve open fractions in [0, 1].
        dp_delayed: (...) pressure difference acting on the arm now, i.e. p_a - p_b taken
            one transport delay ago [Pa].
        pneumatics: False freezes the pressures (ideal actuator: Delta p imposed).
        dt: integrator step [s] bounding the LuGre relaxation rate (see ``lugre``); 0: the
            continuous rate (for an adaptive integrator such as solve_ivp).
    """
    alpha, alpha_rate = x[..., ALPHA], x[..., ALPHA_RATE]
    beta, beta_rate = x[..., BETA], x[..., BETA_RATE]
    zero = 0.0 * alpha
    if pneumatics:
        p_a, p_b = x[..., P_A], x[..., P_B]
        full = restriction_flows(params, p_a, p_b, xp=xp)
        flows = open_fraction * full[..., :4]
        mdot_a = flows[..., 0] - flows[..., 1] - full[..., 4]
        mdot_b = flows[..., 2] - flows[..., 3] - full[..., 5]
        v_a, v_b, dv_a, dv_b = bladder_volumes(alpha, params.bladder, xp=xp)
        dp_a = pressure_rate(p_a, v_a, dv_a * alpha_rate, mdot_a, params.gas)
        dp_b = pressure_rate(p_b, v_b, dv_b * alpha_rate, mdot_b, params.gas)
        mdot_src = flows[..., 0] + flows[..., 2]
    else:
        dp_a = dp_b = mdot_a = mdot_b = mdot_src = zero
    friction, z_rate = lugre(alpha_rate, x[..., Z], params.friction, xp=xp, dt=dt)
    alpha_acc = arm_acceleration(alpha, alpha_rate, dp_delayed - friction, params.arm)
    alpha_acc = alpha_acc + end_stop_acceleration(alpha, alpha_rate, params.arm, xp=xp)
    beta_acc = pendulum_acceleration(beta, beta_rate, alpha_rate, alpha_acc, params.pendulum, xp=xp)
    return xp.stack(
        [dp_a, dp_b, alpha_rate, alpha_acc, beta_rate, beta_acc, z_rate, mdot_a, mdot_b, mdot_src],
        axis=-1,
    )


def _history_value(dp_history, steps_back, *, xp: Any):
    """Linear interpolation of the Delta-p buffer at a fractional number of sub-steps back.

    Written with floor and one-hot taps (no ``abs``) so the derivative with respect to the
    delay is the slope of the interpolant (one-sided, from above, at whole sub-steps).
    """
    n = dp_history.shape[-1]
    pos = clip(steps_back, 0.0, n - 1.0 - 1e-9, xp=xp)
    j = xp.floor(pos)
    w = pos - j
    taps = xp.arange(n, dtype=dp_history.dtype)
    weights = xp.where(taps == j[..., None], 1.0 - w[..., None], 0.0) + xp.where(
        taps == j[..., None] + 1.0, w[..., None], 0.0
    )
    return xp.sum(dp_history * weights, axis=-1)


def open_fractions(params: PlantParams, state: PlantState, duty, k_sub, config: StepConfig, *, xp):
    """(..., 4) open fraction of each valve over sub-step ``k_sub`` of the current tick."""
    x = state.x
    mdot_f0 = xp.abs(restriction_flows(params, x[..., P_A], x[..., P_B], xp=xp)[..., :4])
    if config.pwm == "averaged":
        return averaged_open_fraction(duty, mdot_f0, params.valve, xp=xp)
    t0 = k_sub * config.dt
    return resolved_open_fraction(
        duty, state.duty_prev, mdot_f0, t0, t0 + config.dt, params.valve, xp=xp
    )


def plant_substep(
    params: PlantParams,
    state: PlantState,
    duty,
    k_sub,
    config: StepConfig,
    *,
    xp: Any,
    imposed_dp=None,
) -> PlantState:
    """Advance the plant by one sub-step dt = config.dt.

    Args:
        duty: (..., 4) valve duties of the current PWM period, in [0, 1].
        k_sub: index of this sub-step within the tick (0 .. substeps-1), sets the PWM phase.
        imposed_dp: ``None`` (valves drive the bladders) or a pair (dp_start, dp_end) [Pa],
            an imposed Delta p ramping linearly over the sub-step (ideal actuator).
    """
    x, dt = state.x, config.dt
    lag_steps = params.arm.delay / dt
    if imposed_dp is None:
        fraction = open_fractions(params, state, duty, k_sub, config, xp=xp)
    else:
        fraction = 0.0 * duty
        dp_start, dp_end = imposed_dp

    def stage_dp(x_stage, theta):
        if imposed_dp is None:
            return x_stage[..., P_A] - x_stage[..., P_B]
        return dp_start + theta * (dp_end - dp_start)

    def f(x_stage, theta):
        dp_now = stage_dp(x_stage, theta)
        steps_back = lag_steps - theta
        delayed = xp.where(
            steps_back <= 0.0, dp_now, _history_value(state.dp_history, steps_back, xp=xp)
        )
        return plant_rhs(
            params, x_stage, fraction, delayed, xp=xp, pneumatics=imposed_dp is None, dt=dt
        )

    x_next = rk4_step(f, x, dt)
    newest = stage_dp(x_next, 1.0)
    history = xp.concatenate([newest[..., None], state.dp_history[..., :-1]], axis=-1)
    return PlantState(x_next, history, state.duty_prev)


def end_tick(state: PlantState, duty) -> PlantState:
    """Close a PWM period: its duties become the previous period's for the next tick."""
    return PlantState(state.x, state.dp_history, duty + 0.0 * state.duty_prev)


def initial_state(
    params: PlantParams,
    config: StepConfig,
    *,
    xp: Any,
    alpha=0.0,
    beta=0.0,
    p_a=None,
    p_b=None,
    batch=(),
) -> PlantState:
    """Plant at rest: given angles [rad] and bladder pressures [Pa] (ambient by default).

    The Delta-p history is filled with the initial difference (the arm has been at rest).
    """
    p_a = params.gas.p0 if p_a is None else p_a
    p_b = params.gas.p0 if p_b is None else p_b
    ones = xp.ones(batch)
    zeros = 0.0 * ones
    x = xp.stack(
        [
            p_a * ones,
            p_b * ones,
            alpha * ones,
            zeros,
            beta * ones,
            zeros,
            zeros,
            zeros,
            zeros,
            zeros,
        ],
        axis=-1,
    )
    dp0 = x[..., P_A] - x[..., P_B]
    history = dp0[..., None] * xp.ones(tuple(batch) + (config.history,))
    return PlantState(x, history, xp.zeros(tuple(batch) + (4,)))


def stored_air_mass(params: PlantParams, x, *, xp: Any):
    """Air mass in both bladders, p V / (R T) summed [kg] (isothermal reference, kappa = 1)."""
    v_a, v_b, _, _ = bladder_volumes(x[..., ALPHA], params.bladder, xp=xp)
    gas = params.gas
    return (x[..., P_A] * v_a + x[..., P_B] * v_b) / (gas.R * gas.T)


def mocap_measurement(params: PlantParams, x_latent, noise, *, xp: Any):
    """Motion capture (alpha, beta) [rad], (..., 2): the state taken ``mocap_latency`` ago
    (the caller supplies it) plus white noise; ``noise`` is (..., 2) standard normal."""
    sigma = params.sensors.mocap_sigma
    return xp.stack([x_latent[..., ALPHA], x_latent[..., BETA]], axis=-1) + sigma * noise


def pressure_measurement(params: PlantParams, x, noise, *, xp: Any):
    """Pressure sensors (p_src, p_a, p_b) [Pa], (..., 3), with white noise (standard normal)."""
    truth = xp.stack([params.supply.p_src + 0.0 * x[..., P_A], x[..., P_A], x[..., P_B]], axis=-1)
    return truth + params.sensors.pressure_sigma * noise


def advance_tick_unrolled(
    params: PlantParams, state: PlantState, duty, config: StepConfig, *, xp: Any
):
    """One PWM period (tick) as a Python loop over its sub-steps (the numpy path)."""
    for k in range(config.substeps):
        state = plant_substep(params, state, duty, k, config, xp=xp)
    return end_tick(state, duty)
