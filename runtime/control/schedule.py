"""The whole controller as one multi-rate schedule, written once for every driver.

Each 200 Hz tick runs the pressure loop and jitter on the measured pressures and arm
angle; every ``outer_every``-th tick the outer law runs first on the motion-capture
measurement and the filtered Delta p, and its input takes effect ``compute_delay_ticks``
ticks later (the one-sample computation delay). Per outer period a driver calls
:func:`outer_tick` once, then :func:`inner_tick` for each of the period's ticks, with
``phase`` = 0 .. outer_every - 1. The jax simulation (``synthesis.closed_loop``) drives it
in ``lax.scan``; the runtime loop (``runtime.loop``) in its paced ``for`` loop, adding only
pacing, the supervisor, I/O and telemetry around it. Array-namespace generic: numpy,
jax.numpy, or :mod:`runtime.scalarxp` floats for the pressure loop.

Outer laws plug in as ``update(params, state, y, *, xp) -> (state, u, ok)``: ``y`` is
(alpha [rad], beta [rad], Delta p [Pa], p_A [Pa], p_B [Pa]) as measured (pressures
filtered by the pressure loop; a law reads the first entries its measurement matrix has,
the MPC with the flow slew the bladder pressures too), ``u`` the normalised input
Delta p_des / p_bar (scalar), ``ok`` False when the law fell back (an MPC whose solve
failed used the LQG's input). :func:`lqg_law` and :func:`mpc_law` are the two laws; the MPC
is given its QP solver, which differs by driver (the jax interior point; DAQP or OSQP).
A law that tracks an arm reference also takes ``ref``, the operating point of its model
(``runtime.control.lqg.Reference``), which the driver passes to :func:`outer_tick`
(both laws here do; the NMPC does not).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from runtime.control.lqg import (
    LqgParams,
    LqgState,
    Reference,
    lqg_estimate,
    lqg_feedback,
    lqg_update,
)
from runtime.control.pressure import (
    PressureLoopOutput,
    PressureLoopParams,
    PressureLoopState,
    pressure_init,
    pressure_update,
)


class ScheduleState(NamedTuple):
    """The controller between ticks.

    pressure: the pressure loop's filters and jitter. law: the outer law's state.
    u_held: the input in force until the compute delay of the latest outer tick has
    passed; u_next: the latest outer input (both normalised scalars).
    """

    pressure: PressureLoopState
    law: Any
    u_held: Any
    u_next: Any


def schedule_init(
    pressure: PressureLoopParams, law_state, p_meas, alpha_meas, *, xp: Any
) -> ScheduleState:
    """The controller at rest, its filters started at the first measurement (p_src, p_A,
    p_B) [Pa] and ``alpha_meas`` [rad]; no input yet."""
    zero = xp.zeros(()) if hasattr(xp, "zeros") else 0.0
    return ScheduleState(pressure_init(pressure, p_meas, alpha_meas, xp=xp), law_state, zero, zero)


def outer_tick(
    law_update: Callable,
    law_params,
    state: ScheduleState,
    alpha,
    beta,
    *,
    xp: Any,
    ref: Reference | None = None,
) -> tuple[ScheduleState, Any]:
    """Run the outer law on (alpha, beta) [rad] and the filtered pressures (Delta p, p_A,
    p_B); queue its input.

    ``xp`` is the law's namespace; ``ref`` the operating point to regulate to (None: the
    upright trim, and the law is called without it). Returns the new state and the law's
    ``ok``.
    """
    p_filt = state.pressure.p_filt
    p_a, p_b = (xp.asarray(p) for p in p_filt)
    y = xp.stack([xp.asarray(alpha), xp.asarray(beta), p_a - p_b, p_a, p_b])
    extra = {} if ref is None else {"ref": ref}
    law_state, u, ok = law_update(law_params, state.law, y, xp=xp, **extra)
    return ScheduleState(state.pressure, law_state, state.u_next, u), ok


def inner_tick(
    pressure: PressureLoopParams,
    state: ScheduleState,
    p_meas,
    alpha_meas,
    phase,
    compute_delay_ticks: int,
    *,
    xp: Any,
) -> tuple[ScheduleState, PressureLoopOutput]:
    """One 200 Hz tick at ``phase`` ticks after the latest outer tick: the input in force,
    then the pressure loop on (p_src, p_A, p_B) [Pa] and ``alpha_meas`` [rad]."""
    u = xp.where(phase < compute_delay_ticks, state.u_held, state.u_next)
    pls, out = pressure_update(pressure, state.pressure, p_meas, alpha_meas, u, xp=xp)
    return state._replace(pressure=pls), out


def _normalised(params: LqgParams, y):
    return y[: params.C.shape[0]] / params.y_scale


def lqg_law(params: LqgParams, state: LqgState, y, *, xp: Any, ref: Reference | None = None):
    """The LQG (runtime.control.lqg) as an outer law; it never falls back."""
    state, u = lqg_update(params, state, _normalised(params, y), xp=xp, ref=ref)
    return state, u[0], True


def mpc_law(
    params: tuple[LqgParams, Callable],
    state: LqgState,
    y,
    *,
    xp: Any,
    ref: Reference | None = None,
):
    """The MPC on the LQG's current estimate, the LQG's own input when the solve fails.

    ``params`` is (law, solve) with ``solve(x_hat (n,), u_prev) -> (u, ok)``, or with a
    reference ``solve(x_hat, u_prev, r) -> (u, ok)``, r = ``ref.x[0]`` the normalised arm
    reference (alpha_ref / pi; the solver derives the operating point from its own model).
    With a third entry ``slew(y) -> (du_up, du_down)`` (``runtime.control.slew``, the
    flow slew) the solve also takes this tick's rate bounds, ``solve(..., slew=...)``.
    """
    law, solve, *slew = params
    x_hat = lqg_estimate(law, state, _normalised(law, y), xp=xp)
    extra = () if ref is None else (ref.x[0],)
    bounds = {"slew": slew[0](y)} if slew else {}
    u_mpc, ok = solve(x_hat, state.u_prev[0], *extra, **bounds)
    u_lqg = lqg_feedback(law, x_hat, xp=xp, ref=ref)[1][0]
    u = xp.where(ok, u_mpc, u_lqg)
    return LqgState(x_hat=x_hat, u_prev=xp.reshape(u, (1,))), u, ok
