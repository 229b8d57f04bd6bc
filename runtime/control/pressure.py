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

from runtime import paper
from runtime.paper import U_SCALE_PA
from runtime.physics.chamber import bladder_volumes
from runtime.physics.params import BladderParams, GasParams, PlantParams, ValveParams
from runtime.physics.valve import dead_band_duty, iso6358_flow
from runtime.units import BAR
from runtime.xputil import clip

MAPPING_EQ15, MAPPING_BIAS = 0.0, 1.0  # set-point mapping codes (numbers: jax leaves)
MAPPINGS = {"eq15": MAPPING_EQ15, "bias": MAPPING_BIAS}  # study-file names of the codes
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
        "rate": paper.INNER_RATE_HZ,
        "tau_p": paper.TAU_P,
        "kappa": paper.KAPPA,
        "filter_hz": paper.FILTER_HZ,
        "mapping": MAPPING_EQ15,
        "p_bias": plant.gas.p0 + 1.0 * BAR,
        "p_max": plant.gas.p0 + 3.0 * BAR,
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

    p_in: pair (p_A, p_B) of (...) last raw pressures [Pa]; p_filt: pair of (...) filtered
    pressures [Pa]; alpha_prev: (...) last measured angle [rad]; alpha_rate: (...) filtered
    rate [rad/s]; tick: (...) ticks since start (drives the jitter).
    """

    p_in: Any
    p_filt: Any
    alpha_prev: Any
    alpha_rate: Any
    tick: Any


class PressureLoopOutput(NamedTuple):
    """duty: 4-tuple of (...) valve duties (inlet A, exhaust A, inlet B, exhaust B);
    p_des: pair of (...) set points [Pa]; u_total: (...) input with jitter (normalised)."""

    duty: Any
    p_des: Any
    u_total: Any


def _lowpass_coefficients(params: PressureLoopParams, *, xp: Any):
    """First-order Butterworth by the prewarped Tustin map: exact -3 dB at filter_hz.

    Returns (k, a1) of y[n] = k (x[n] + x[n-1]) - a1 y[n-1].
    """
    w = xp.tan(math.pi * params.filter_hz / params.rate)
    return w / (1.0 + w), (w - 1.0) / (w + 1.0)


def _split_measurement(p_meas):
    """(p_src, p_A, p_B) from a 3-tuple or a (3,) array (one sample; batch with vmap).

    Raises ValueError for an array of another shape, e.g. a batch (N, 3) outside vmap.
    """
    shape = getattr(p_meas, "shape", (3,))
    if tuple(shape) != (3,):
        raise ValueError(f"p_meas: expected (p_src, p_A, p_B) of shape (3,), got {shape}")
    return p_meas[0], p_meas[1], p_meas[2]


def pressure_init(params: PressureLoopParams, p_meas, alpha_meas, *, xp: Any) -> PressureLoopState:
    """Start the filters at the first measurement.

    p_meas: the measured (p_src, p_A, p_B) [Pa absolute], a (3,) array or a 3-tuple of (...)
    values; alpha_meas: (...) measured arm angle [rad].
    """
    _, p_a, p_b = _split_measurement(p_meas)
    p = (p_a, p_b)
    alpha = alpha_meas + 0.0 * p[0]
    return PressureLoopState(p, p, alpha, 0.0 * alpha, 0.0 * alpha)


def jitter_value(params: PressureLoopParams, tick, *, xp: Any):
    """Binary jitter [normalised u]: +-A, sign changing ``jitter_flips`` times per second,
    sampled at the loop rate."""
    t = tick / params.rate
    parity = xp.floor(t * params.jitter_flips + 1e-9) % 2.0
    return params.jitter_amp / U_SCALE_PA * (1.0 - 2.0 * parity)


def set_points(params: PressureLoopParams, u, *, xp: Any):
    """Bladder set points (p_A, p_B), each (...) [Pa], for the normalised input u (...),
    within [p0, p_max].

    eq. (15): p_A = max(p0, p0 + p_bar u), p_B = max(p0, p0 - p_bar u); bias mapping:
    p_A,B = p_m +- p_bar u / 2.
    """
    p0 = params.gas.p0
    bias = params.mapping == MAPPING_BIAS
    half = 0.5 * U_SCALE_PA * u
    p_a = xp.where(bias, params.p_bias + half, p0 + xp.maximum(U_SCALE_PA * u, 0.0))
    p_b = xp.where(bias, params.p_bias - half, p0 + xp.maximum(-U_SCALE_PA * u, 0.0))
    return clip(p_a, p0, params.p_max, xp=xp), clip(p_b, p0, params.p_max, xp=xp)


def desired_mass_flow(params: PressureLoopParams, p, p_des, volume, volume_rate):
    """Eq. (10) plus eq. (14): (1/RT)(V/(kappa tau_p)(p_des - p) + p dV/dt) + rho0 C_bp p [kg/s]."""
    gas = params.gas
    tracking = volume / (params.kappa * params.tau_p) * (p_des - p) + p * volume_rate
    bypass = params.bypass_on * gas.rho0 * params.c_bypass * p
    return tracking / (gas.R * gas.T) + bypass


def _valve_duty(valve: ValveParams, wanted, full, *, xp: Any):
    """Eq. (11)-(13) for one valve: wanted / full [kg/s / kg/s] bounded to [0, 1]; zero for
    no wanted flow, inside the dead band, or when no flow is possible (full <= NO_FLOW)."""
    possible = full > NO_FLOW
    dc = xp.where(
        (wanted > 0.0) & possible, xp.minimum(wanted / xp.where(possible, full, 1.0), 1.0), 0.0
    )
    return xp.where(dc >= dead_band_duty(full, valve), dc, 0.0)


def flow_duties(params: PressureLoopParams, mdot, p, p_src, *, xp: Any):
    """Eq. (11)-(13): (inlet duty, exhaust duty) for desired flows ``mdot`` [kg/s].

    Args:
        mdot, p: desired flows and (filtered) pressures [Pa] of bladders, broadcastable
            (...); p_src: source pressure [Pa], broadcastable.
    Each valve is inverted with its own full-open flow (inlet: p_src -> p, exhaust:
    p -> p0); only the valve whose direction matches the sign of ``mdot`` opens.
    """
    v, gas = params.valve, params.gas
    full_in = xp.maximum(iso6358_flow(p_src, p, v.C, v.b, v.r_lam, gas, xp=xp), 0.0)
    full_out = xp.maximum(iso6358_flow(p, gas.p0, v.C, v.b, v.r_lam, gas, xp=xp), 0.0)
    return _valve_duty(v, mdot, full_in, xp=xp), _valve_duty(v, -mdot, full_out, xp=xp)


def pressure_track(
    params: PressureLoopParams, state: PressureLoopState, p_meas, alpha_meas, p_des, *, xp: Any
) -> tuple[PressureLoopState, tuple]:
    """One 200 Hz tick tracking given set points ``p_des`` (pair of (...) values [Pa]).

    Args:
        p_meas: measured (p_src, p_A, p_B) [Pa absolute], a (3,) array or a 3-tuple.
        alpha_meas: (...) measured arm angle [rad] (for V(alpha) and dV/dt).
    Returns:
        (new state, duty: 4-tuple (inlet A, exhaust A, inlet B, exhaust B)).
    """
    k, a1 = _lowpass_coefficients(params, xp=xp)
    p_src, p_a, p_b = _split_measurement(p_meas)
    p_raw = (p_a, p_b)
    p_filt = tuple(
        k * (raw + old) - a1 * filt
        for raw, old, filt in zip(p_raw, state.p_in, state.p_filt, strict=True)
    )
    rate_raw = (alpha_meas - state.alpha_prev) * params.rate
    alpha_rate = k * rate_raw + (1.0 - k) * state.alpha_rate  # exponential smoothing
    v_a, v_b, dv_a, dv_b = bladder_volumes(alpha_meas, params.bladder, xp=xp)
    duty = ()
    for p, target, volume, dv_dalpha in zip(p_filt, p_des, (v_a, v_b), (dv_a, dv_b), strict=True):
        mdot = desired_mass_flow(params, p, target, volume, dv_dalpha * alpha_rate)
        duty += flow_duties(params, mdot, p, p_src, xp=xp)
    alpha = alpha_meas + 0.0 * alpha_rate
    return PressureLoopState(p_raw, p_filt, alpha, alpha_rate, state.tick + 1.0), duty


def pressure_update(
    params: PressureLoopParams, state: PressureLoopState, p_meas, alpha_meas, u, *, xp: Any
) -> tuple[PressureLoopState, PressureLoopOutput]:
    """One 200 Hz tick from the outer input ``u`` (...) (normalised Delta p_des / p_bar,
    held between outer ticks): add the jitter, map to set points, track them.

    ``xp`` is numpy, jax.numpy, or :mod:`runtime.scalarxp` when every input is a float
    (the runtime: a 3-tuple ``p_meas``), which is an order of magnitude faster."""
    u_total = u + jitter_value(params, state.tick, xp=xp)
    p_des = set_points(params, u_total, xp=xp)
    state, duty = pressure_track(params, state, p_meas, alpha_meas, p_des, xp=xp)
    return state, PressureLoopOutput(duty, p_des, u_total)
