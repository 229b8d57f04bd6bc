"""The MPC's valve slew limit from the flow capacity at the current bladder pressures.

The linear MPC (:mod:`runtime.control.mpc`) bounds the change of its input u = Delta p_des
/ p_bar between outer ticks, -du_down <= u_k - u_{k-1} <= du_up. With ``slew = "constant"``
(the default) du_up = du_down = du_max, one choked inlet filling V0 from the source over a
tick (``synthesis.candidates.du_max``). With ``slew = "flow"`` the two bounds are computed
at each outer tick by :func:`flow_slew` and held over the horizon: the largest rise and
the largest fall of Delta p = p_A - p_B that the valves, held fully open for one outer
tick, give from the measured (filtered) bladder pressures, at the measured arm angle's
volumes V_A(alpha), V_B(alpha):

* rise: inlet A (source -> A) and exhaust B (B -> ambient) open, the other two shut;
* fall: exhaust A and inlet B open.

The pressure loop tracks each bladder's set point on its own valves (eq. (10)-(13)), so
when u crosses 0 under eq. (15) the bladder that was pressurised vents while the other
fills, at the same time; with the bias mapping both bladders sit above ambient and both
valves of a direction work too. The measured pressures carry the mapping: a bladder at
ambient vents nothing, and its exhaust adds nothing to the bound. Each bladder is one
volume (eq. (1) on the controller's gas model, the arm held at its angle, dV/dt = 0) filled
or vented through an ISO 6358 valve (``runtime.physics.valve.iso6358_flow``,
``runtime.physics.chamber``), integrated with :data:`SLEW_STEPS` RK4 steps
(``runtime.physics.integrate.rk4_step``). Left out: the bypass throttle (off in the
studies' candidates) and the arm's motion during the tick (with the arm free the plant's
change over one tick differed by 5-25 %, README "Disturbance envelope"); the supply is
the stored nominal one, not the measured p_src.

Array-namespace generic (``xp``): :mod:`runtime.scalarxp` on floats in the runtime loop,
``jax.numpy`` in the vmapped closed loop, numpy in tests; the same arithmetic in each.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from runtime.control.pressure import PressureLoopParams
from runtime.paper import U_SCALE_PA
from runtime.physics.chamber import bladder_volumes, pressure_rate
from runtime.physics.integrate import rk4_step
from runtime.physics.params import BladderParams, GasParams, ValveParams
from runtime.physics.valve import iso6358_flow

SLEW_MODES = ("constant", "flow")  # MpcParams.slew
# RK4 steps over one outer tick (5 ms at 50 Hz). Measured against solve_ivp (DOP853, rtol
# 1e-12) on a grid of 0-3 bar_g and 0.05-0.15 l: worst 8 mbar (filling the smallest
# volume close to the source); 2 steps gave 41 mbar, 8 gave 0.7 mbar.
SLEW_STEPS = 4


class FlowSlew(NamedTuple):
    """What :func:`flow_slew` needs (a pytree: vmappable in synthesis).

    Attributes:
        dt: outer tick [s] (the MPC's sampling period).
        p_src: supply pressure the bound assumes [Pa, absolute].
        gas, valve, bladder: the controller's models (those of its pressure loop).
    """

    dt: Any
    p_src: Any
    gas: GasParams
    valve: ValveParams
    bladder: BladderParams


def flow_slew_model(mpc, pressure: PressureLoopParams, dt: float) -> FlowSlew | None:
    """The :class:`FlowSlew` of an MPC (``runtime.control.mpc.MpcParams``: its ``slew``
    and ``slew_p_src``), None for the constant slew; ``pressure`` supplies the controller's
    gas, valve and bladder models, ``dt`` [s] is the outer tick."""
    if mpc.slew == "constant":
        return None
    return FlowSlew(dt, mpc.slew_p_src, pressure.gas, pressure.valve, pressure.bladder)


def _fill_rate(model: FlowSlew, p, volume, xp: Any):
    """dp/dt [Pa/s] of a bladder at p [Pa] and ``volume`` [m^3], inlet open, exhaust shut."""
    v = model.valve
    mdot = iso6358_flow(model.p_src, p, v.C, v.b, v.r_lam, model.gas, xp=xp)
    return pressure_rate(p, volume, 0.0, mdot, model.gas)


def _vent_rate(model: FlowSlew, p, volume, xp: Any):
    """dp/dt [Pa/s] of a bladder at p [Pa] and ``volume`` [m^3], exhaust open, inlet shut."""
    v = model.valve
    mdot = iso6358_flow(p, model.gas.p0, v.C, v.b, v.r_lam, model.gas, xp=xp)
    return pressure_rate(p, volume, 0.0, -mdot, model.gas)


def _after_one_tick(rate, model: FlowSlew, p, volume, xp: Any):
    """Pressure [Pa] one outer tick after p [Pa] under ``rate`` (:func:`_fill_rate` or
    :func:`_vent_rate`), :data:`SLEW_STEPS` RK4 steps."""
    h = model.dt / SLEW_STEPS

    def f(x, _theta):
        return rate(model, x, volume, xp)

    for _ in range(SLEW_STEPS):
        p = rk4_step(f, p, h)
    return p


def flow_slew(model: FlowSlew, p_a, p_b, alpha, *, xp: Any):
    """Per-tick rate bounds (du_up, du_down) of u [Delta p / p_bar per outer tick], each >= 0.

    Args:
        model: :class:`FlowSlew`.
        p_a, p_b: the bladder pressures now [Pa, absolute] (the pressure loop's filtered
            measurements). alpha: the arm angle now [rad] (for V_A, V_B).

    Returns:
        du_up: the rise of Delta p in one tick with inlet A and exhaust B fully open;
        du_down: the fall with exhaust A and inlet B fully open (module docstring), both
        divided by p_bar and floored at 0 (a pressure above the supply cannot rise).
    """
    v_a, v_b, _, _ = bladder_volumes(alpha, model.bladder, xp=xp)
    fill_a = _after_one_tick(_fill_rate, model, p_a, v_a, xp) - p_a
    vent_a = p_a - _after_one_tick(_vent_rate, model, p_a, v_a, xp)
    fill_b = _after_one_tick(_fill_rate, model, p_b, v_b, xp) - p_b
    vent_b = p_b - _after_one_tick(_vent_rate, model, p_b, v_b, xp)
    up = xp.maximum((fill_a + vent_b) / U_SCALE_PA, 0.0)
    down = xp.maximum((vent_a + fill_b) / U_SCALE_PA, 0.0)
    return up, down
