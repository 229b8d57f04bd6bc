"""The 200 Hz inner loop (paper Sec. IV-A): pressure control of both bladders, set points
from the outer input, and the jitter signal.

One tick: low-pass the measured pressures (-3 dB at 32 Hz); add the jitter to the outer
input u; map u to bladder set points (eq. (15), or a bias/co-contraction mapping); compute
the desired mass flow of each bladder (eq. (10), plus the bypass compensation eq. (14));
invert the valve model for the duties (eq. (11), (12)) with each valve's own pressures;
zero the duties that fall in the dead band (eq. (13)). Only one valve of a bladder is ever
open (the sign of the desired flow picks it) and a valve is never pulsed when no flow is
possible through it. ``(init, update)`` on explicit state, array-namespace generic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

from runtime.physics.chamber import bladder_volumes
from runtime.physics.params import BladderParams, GasParams, PlantParams, ValveParams
from runtime.physics.valve import dead_band_duty, iso6358_flow
from runtime.xputil import clip

MAPPING_EQ15, MAPPING_BIAS = 0.0, 1.0
P_BAR = 1e5  # Pa, normalisation of u (paper Sec. III-C)
NO_FLOW = 1e-7  # kg/s: below this full-open flow a valve is not pulsed (no flow possible)


@dataclass(frozen=True)
class PressureLoopParams:
    """Settings of the inner loop (floats; SI units).

    Attributes:
        rate: loop rate [Hz] (paper: 200 Hz). tau_p: desired time constant eq. (9) [s].
        kappa: polytropic coefficient used by the controller (paper Sec. V: 1).
        filter_hz: -3 dB frequency of the pressure low-pass [Hz] (paper: 32 Hz).
        mapping: 0 = eq. (15) (ambient floor), 1 = bias p_A,B = p_m +- p_bar u / 2.
        p_bias: mid pressure p_m of the bias mapping [Pa absolute].
        p_max: upper bound of every set point [Pa absolute].
        bypass_on: 1 adds the compensation eq. (14) rho0 C_bypass p to the desired flow.
        c_bypass: C_bypass of eq. (14) [m^3/(s Pa)].
        jitter_amp: jitter amplitude [Pa] (paper: 0.04 bar). jitter_flips: sign changes of
            the binary jitter per second [1/s] ("switching at 60 Hz" read as 60 flips/s).
        gas, valve, bladder: the controller's models (identified; may differ from the plant).
    """

    rate: float
    tau_p: float
    kappa: float
    filter_hz: float
    mapping: float
    p_bias: float
    p_max: float
    bypass_on: float
    c_bypass: float
    jitter_amp: float
    jitter_flips: float
    gas: GasParams
    valve: ValveParams
    bladder: BladderParams


def default_pressure_params(plant: PlantParams, **overrides: float) -> PressureLoopParams:
    """The paper's inner loop with the controller's models taken from ``plant``."""
    values = {
        "rate": 200.0,
        "tau_p": 0.02,  # paper Sec. V
        "kappa": 1.0,  # paper Sec. V
        "filter_hz": 32.0,  # paper Sec. IV-A
        "mapping": MAPPING_EQ15,
        "p_bias": plant.gas.p0 + 1.0e5,
        "p_max": plant.gas.p0 + 3.0e5,
        "bypass_on": plant.bypass.enabled,
        "c_bypass": plant.bypass.C,
        "jitter_amp": 0.0,
        "jitter_flips": 60.0,  # paper Sec. V-B, read as flips per second (PLANT.md)
        "gas": plant.gas,
        "valve": plant.valve,
        "bladder": plant.bladder,
    }
    values.update(overrides)
    return PressureLoopParams(**values)


class PressureLoopState(NamedTuple):
    """Filter memories and the tick counter.

    p_in: (..., 2) last raw pressures (p_A, p_B) [Pa]; p_filt: (..., 2) filtered [Pa];
    alpha_prev: (...) last measured angle [rad]; alpha_rate: (...) filtered rate [rad/s];
    tick: (...) ticks since start (drives the jitter).
    """

    p_in: Any
    p_filt: Any
    alpha_prev: Any
    alpha_rate: Any
    tick: Any


class PressureLoopOutput(NamedTuple):
    """duty: (..., 4) valve duties; p_des: (..., 2) set points [Pa]; u_total: (...) input
    with jitter (normalised)."""

    duty: Any
    p_des: Any
    u_total: Any


def _lowpass_coefficients(params: PressureLoopParams, *, xp: Any):
    """First-order Butterworth by the prewarped Tustin map: exact -3 dB at filter_hz.

    Returns (k, a1) of y[n] = k (x[n] + x[n-1]) - a1 y[n-1].
    """
    w = xp.tan(math.pi * params.filter_hz / params.rate)
    return w / (1.0 + w), (w - 1.0) / (w + 1.0)


def pressure_init(params: PressureLoopParams, p_meas, alpha_meas, *, xp: Any) -> PressureLoopState:
    """Start the filters at the first measurement (p_meas: (..., 3) p_src, p_A, p_B)."""
    p = p_meas[..., 1:3]
    alpha = alpha_meas + 0.0 * p[..., 0]
    return PressureLoopState(p, p, alpha, 0.0 * alpha, 0.0 * alpha)


def jitter_value(params: PressureLoopParams, tick, *, xp: Any):
    """Binary jitter [normalised u]: +-A, sign changing ``jitter_flips`` times per second,
    sampled at the loop rate."""
    t = tick / params.rate
    parity = xp.floor(t * params.jitter_flips + 1e-9) % 2.0
    return params.jitter_amp / P_BAR * (1.0 - 2.0 * parity)


def set_points(params: PressureLoopParams, u, *, xp: Any):
    """(..., 2) bladder set points [Pa] for normalised input u, within [p0, p_max].

    eq. (15): p_A = max(p0, p0 + p_bar u), p_B = max(p0, p0 - p_bar u); bias mapping:
    p_A,B = p_m +- p_bar u / 2.
    """
    p0 = params.gas.p0
    eq15 = xp.stack([p0 + xp.maximum(P_BAR * u, 0.0), p0 + xp.maximum(-P_BAR * u, 0.0)], axis=-1)
    half = 0.5 * P_BAR * u
    bias = xp.stack([params.p_bias + half, params.p_bias - half], axis=-1)
    p_des = xp.where(params.mapping == MAPPING_BIAS, bias, eq15)
    return clip(p_des, p0, params.p_max, xp=xp)


def desired_mass_flow(params: PressureLoopParams, p, p_des, volume, volume_rate):
    """Eq. (10) plus eq. (14): (1/RT)(V/(kappa tau_p)(p_des - p) + p dV/dt) + rho0 C_bp p [kg/s]."""
    gas = params.gas
    tracking = volume / (params.kappa * params.tau_p) * (p_des - p) + p * volume_rate
    bypass = params.bypass_on * gas.rho0 * params.c_bypass * p
    return tracking / (gas.R * gas.T) + bypass


def flow_duties(params: PressureLoopParams, mdot, p, p_src, *, xp: Any):
    """Eq. (11)-(13): (inlet duties, exhaust duties) for desired flows ``mdot`` [kg/s].

    Args:
        mdot, p: desired flows and (filtered) pressures [Pa] of the bladders, (..., B) with
            B bladders (2 in the loop); p_src: source pressure [Pa], broadcastable.
    Each valve is inverted with its own full-open flow (inlet: p_src -> p, exhaust:
    p -> p0), all in one ISO 6358 evaluation; a duty inside the dead band, or for a valve
    through which no flow is possible, is set to zero.
    """
    v, gas = params.valve, params.gas
    up = xp.concatenate([p_src + 0.0 * p, p], axis=-1)
    down = xp.concatenate([p, gas.p0 + 0.0 * p], axis=-1)
    full = xp.maximum(iso6358_flow(up, down, v.C, v.b, v.r_lam, gas, xp=xp), 0.0)
    wanted = xp.concatenate([mdot, -mdot], axis=-1)
    possible = full > NO_FLOW
    dc = xp.where(
        (wanted > 0.0) & possible, xp.minimum(wanted / xp.where(possible, full, 1.0), 1.0), 0.0
    )
    dc = xp.where(dc >= dead_band_duty(full, v), dc, 0.0)
    n = p.shape[-1]
    return dc[..., :n], dc[..., n:]


def pressure_track(
    params: PressureLoopParams, state: PressureLoopState, p_meas, alpha_meas, p_des, *, xp: Any
) -> tuple[PressureLoopState, Any]:
    """One 200 Hz tick tracking given set points ``p_des`` (..., 2) [Pa]; returns the duties.

    Args:
        p_meas: (..., 3) measured (p_src, p_A, p_B) [Pa absolute].
        alpha_meas: (...) measured arm angle [rad] (for V(alpha) and dV/dt).
    Returns:
        (new state, duty (..., 4)).
    """
    k, a1 = _lowpass_coefficients(params, xp=xp)
    p_raw = p_meas[..., 1:3]
    p_filt = k * (p_raw + state.p_in) - a1 * state.p_filt
    rate_raw = (alpha_meas - state.alpha_prev) * params.rate
    alpha_rate = k * rate_raw + (1.0 - k) * state.alpha_rate  # exponential smoothing
    v_a, v_b, dv_a, dv_b = bladder_volumes(alpha_meas, params.bladder, xp=xp)
    volume = xp.stack([v_a, v_b], axis=-1)
    volume_rate = xp.stack([dv_a, dv_b], axis=-1) * alpha_rate[..., None]
    mdot = desired_mass_flow(params, p_filt, p_des, volume, volume_rate)
    dc_in, dc_out = flow_duties(params, mdot, p_filt, p_meas[..., 0:1], xp=xp)
    duty = xp.stack([dc_in[..., 0], dc_out[..., 0], dc_in[..., 1], dc_out[..., 1]], axis=-1)
    alpha = alpha_meas + 0.0 * alpha_rate
    return PressureLoopState(p_raw, p_filt, alpha, alpha_rate, state.tick + 1.0), duty


def pressure_update(
    params: PressureLoopParams, state: PressureLoopState, p_meas, alpha_meas, u, *, xp: Any
) -> tuple[PressureLoopState, PressureLoopOutput]:
    """One 200 Hz tick from the outer input ``u`` (...) (normalised Delta p_des / p_bar,
    held between outer ticks): add the jitter, map to set points, track them."""
    u_total = u + jitter_value(params, state.tick, xp=xp)
    p_des = set_points(params, u_total, xp=xp)
    state, duty = pressure_track(params, state, p_meas, alpha_meas, p_des, xp=xp)
    return state, PressureLoopOutput(duty, p_des, u_total)
