"""The closed loop in JAX at the true rates: the plant around the controller's schedule.

Integrator sub-steps (dt = 0.25 ms) inside 200 Hz ticks; the controller is the runtime's
own multi-rate schedule (``runtime.control.schedule``: pressure loop and jitter every
tick, the outer law every ``outer_every``-th tick with its compute delay), driven here in
``lax.scan`` over outer ticks with an inner scan over each period's ticks. Motion capture
is seen through its latency (interpolated between tick states). The rollout is vmappable
over plant parameters, controller parameters and noise, and differentiable in the
continuous controller parameters of an LQG (reverse mode; the MPC's interior point runs
in a ``lax.while_loop``, which only forward mode differentiates).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from runtime.control.lqg import lqg_init, reference_point, reference_unit
from runtime.control.pressure import PressureLoopParams, pressure_init, pressure_track
from runtime.control.schedule import inner_tick, lqg_law, mpc_law, outer_tick, schedule_init
from runtime.control.slew import flow_slew
from runtime.physics.params import PlantParams
from runtime.physics.plant import (
    ALPHA_RATE,
    BETA_RATE,
    PlantState,
    StepConfig,
    mocap_measurement,
    pressure_measurement,
)
from synthesis.jaxsetup import require_float64
from synthesis.mpc import jax_solve
from synthesis.pytrees import register_pytrees
from synthesis.simulate import STATUS_OK, _health, make_tick

register_pytrees()  # PlantParams and the law parameters as pytrees

N_NOISE = 5  # per tick: mocap alpha, beta; pressure p_src, p_A, p_B


@dataclass(frozen=True)
class LoopConfig:
    """Static settings of a closed-loop rollout.

    step: plant integration; outer_every: inner ticks per outer tick (200 Hz / 50 Hz = 4);
    compute_delay_ticks: inner ticks between an outer measurement and the application of
    its input (0 .. outer_every); n_outer: outer ticks simulated.
    """

    step: StepConfig = StepConfig()
    outer_every: int = 4
    compute_delay_ticks: int = 1
    n_outer: int = 500

    def __post_init__(self):
        if not 0 <= self.compute_delay_ticks <= self.outer_every:
            raise ValueError("compute_delay_ticks must lie in [0, outer_every]")

    @property
    def n_ticks(self) -> int:
        return self.n_outer * self.outer_every


@dataclass(frozen=True)
class OuterController:
    """An outer law as data: ``update(params, state, y, *, xp) -> (state, u, ok)`` of
    :mod:`runtime.control.schedule`, with its parameters and initial state (pytree leaves;
    ``update`` is static, module level, so jit caches one compilation per law shape).
    ``ref_unit``: the operating point per radian of arm reference
    (``runtime.control.lqg.reference_unit``) of a law that tracks one (its ``update`` takes
    ``ref``), None for one that does not."""

    params: Any
    state: Any
    update: Any
    ref_unit: Any = None


jax.tree_util.register_dataclass(
    OuterController, data_fields=["params", "state", "ref_unit"], meta_fields=["update"]
)


class Trace(NamedTuple):
    """Per inner tick (leading axis n_ticks): state after the tick (NX), duties (4),
    set points (2) [Pa], input with jitter (normalised). Plus run status and first bad tick."""

    x: Any
    duty: Any
    p_des: Any
    u: Any
    status: Any
    failed_tick: Any


class _LoopCarry(NamedTuple):
    """The scan carry: plant state, the state one tick earlier (for the mocap latency),
    the controller's schedule state, run status, first bad tick, and the tick index."""

    plant: PlantState
    x_prev: Any
    ctrl: Any
    status: Any
    failed: Any
    k: Any


def _seen_state(x_now, x_prev, latency_ticks):
    """State as seen through a latency of ``latency_ticks`` (<= 1): linear interpolation."""
    w = jnp.clip(latency_ticks, 0.0, 1.0)
    return x_now + w * (x_prev - x_now)


def _measure(plant: PlantParams, x_now, x_prev, nz, latency_ticks):
    """Motion capture (alpha, beta) seen through its latency, and pressures (p_src, p_A, p_B)."""
    seen = _seen_state(x_now, x_prev, latency_ticks)
    return (
        mocap_measurement(plant, seen, nz[0:2], xp=jnp),
        pressure_measurement(plant, x_now, nz[2:5], xp=jnp),
    )


def _advance_guarded(tick, plant, ps: PlantState, duty, status, failed, k):
    """One plant tick; a run that turns non-finite or diverges is frozen and flagged."""
    new = tick(plant, ps, duty)
    health = _health(new.x)
    good = (status == STATUS_OK) & (health == STATUS_OK)
    newly_bad = (status == STATUS_OK) & (health != STATUS_OK)
    ps_next = jax.tree_util.tree_map(lambda a, b: jnp.where(good, a, b), new, ps)
    return ps_next, jnp.where(newly_bad, health, status), jnp.where(newly_bad, k, failed)


def simulate_closed_loop(
    plant: PlantParams,
    pressure: PressureLoopParams,
    outer: OuterController,
    state0: PlantState,
    noise,
    kicks,
    config: LoopConfig,
    *,
    pushes=None,
    supply=None,
    reference=None,
) -> Trace:
    """Roll the closed loop out for ``config.n_outer`` outer ticks (wrap in jit/vmap).

    Args:
        noise: (n_ticks, 5) standard normals (mocap alpha, beta; p_src, p_A, p_B).
        kicks: (n_ticks,) impulsive changes of the pendulum rate [rad/s] applied at the
            start of each tick (manual disturbances, paper Fig. 9).
        pushes: None or (n_ticks,) impulsive changes of the arm rate [rad/s], likewise.
        supply: None (the plant's own source) or (n_ticks,) source pressure [Pa absolute]
            during each tick (a regulator sag); the pressure sensors see it too.
        reference: None (regulate to the upright trim) or (n_ticks,) arm reference
            alpha_ref [rad]; each outer tick regulates to the operating point of the value
            at its own tick (``outer.ref_unit``: a law that tracks one).
    """
    require_float64()
    tracked = reference is not None
    if tracked and outer.ref_unit is None:
        raise ValueError("this outer law does not track an arm reference (no ref_unit)")
    reference = jnp.zeros(config.n_ticks) if reference is None else reference
    tick = make_tick(config.step)
    latency = plant.sensors.mocap_latency * config.step.tick_rate
    pushes = jnp.zeros(config.n_ticks) if pushes is None else pushes
    sourced = supply is not None
    supply = jnp.zeros(config.n_ticks) if supply is None else supply

    def at_source(p_src):
        """The plant with source pressure ``p_src`` (the plant itself without a schedule)."""
        if not sourced:
            return plant
        return dataclasses.replace(plant, supply=dataclasses.replace(plant.supply, p_src=p_src))

    def measure(x_now, x_prev, nz, p_src):
        return _measure(at_source(p_src), x_now, x_prev, nz, latency)

    mocap0, p_meas0 = measure(state0.x, state0.x, noise[0], supply[0])
    carry0 = _LoopCarry(
        plant=state0,
        x_prev=state0.x,
        ctrl=schedule_init(pressure, outer.state, p_meas0, mocap0[0], xp=jnp),
        status=jnp.int32(STATUS_OK),
        failed=jnp.int32(-1),
        k=jnp.int32(0),
    )
    phases = jnp.arange(config.outer_every)

    def one_tick(c: _LoopCarry, inputs):
        nz, kick, push, p_src, phase = inputs
        mocap, p_meas = measure(c.plant.x, c.x_prev, nz, p_src)
        ctrl, out = inner_tick(
            pressure, c.ctrl, p_meas, mocap[0], phase, config.compute_delay_ticks, xp=jnp
        )
        ps = c.plant
        x = ps.x.at[BETA_RATE].add(kick).at[ALPHA_RATE].add(push)
        kicked = PlantState(x, ps.dp_history, ps.duty_prev)
        duty = jnp.stack(out.duty)
        ps_next, status, failed = _advance_guarded(
            tick, at_source(p_src), kicked, duty, c.status, c.failed, c.k
        )
        record = (ps_next.x, duty, jnp.stack(out.p_des), out.u_total)
        return _LoopCarry(ps_next, ps.x, ctrl, status, failed, c.k + 1), record

    def one_period(c: _LoopCarry, inputs):
        nz, kicks_j, pushes_j, supply_j, reference_j = inputs
        mocap, _ = measure(c.plant.x, c.x_prev, nz[0], supply_j[0])
        ref = reference_point(outer.ref_unit, reference_j[0]) if tracked else None
        ctrl, _ = outer_tick(
            outer.update, outer.params, c.ctrl, mocap[0], mocap[1], xp=jnp, ref=ref
        )
        return jax.lax.scan(
            one_tick, c._replace(ctrl=ctrl), (nz, kicks_j, pushes_j, supply_j, phases)
        )

    shape = (config.n_outer, config.outer_every)
    xs = (
        noise.reshape(shape + (N_NOISE,)),
        kicks.reshape(shape),
        pushes.reshape(shape),
        supply.reshape(shape),
        reference.reshape(shape),
    )
    carry, records = jax.lax.scan(one_period, carry0, xs)
    flat = [r.reshape((config.n_ticks,) + r.shape[2:]) for r in records]
    return Trace(
        x=flat[0], duty=flat[1], p_des=flat[2], u=flat[3], status=carry.status,
        failed_tick=carry.failed,
    )  # fmt: skip


def simulate_pressure_schedule(
    plant: PlantParams,
    pressure: PressureLoopParams,
    state0: PlantState,
    p_des,
    noise,
    step: StepConfig,
) -> Trace:
    """The pressure loop alone tracking imposed set points ``p_des`` (n_ticks, 2) [Pa]
    (paper Fig. 8); ``noise`` (n_ticks, 5) standard normals. ``u`` in the trace is zero."""
    tick = make_tick(step)
    latency = plant.sensors.mocap_latency * step.tick_rate
    mocap0, p_meas0 = _measure(plant, state0.x, state0.x, noise[0], latency)
    pls0 = pressure_init(pressure, p_meas0, mocap0[0], xp=jnp)

    def body(carry, inputs):
        ps, x_prev, pls, status, failed, k = carry
        nz, target = inputs
        mocap, p_meas = _measure(plant, ps.x, x_prev, nz, latency)
        pls, duty = pressure_track(pressure, pls, p_meas, mocap[0], (target[0], target[1]), xp=jnp)
        duty = jnp.stack(duty)
        ps_next, status, failed = _advance_guarded(tick, plant, ps, duty, status, failed, k)
        return (ps_next, ps.x, pls, status, failed, k + 1), (ps_next.x, duty)

    carry0 = (state0, state0.x, pls0, jnp.int32(STATUS_OK), jnp.int32(-1), jnp.int32(0))
    carry, (x, duty) = jax.lax.scan(body, carry0, (noise, p_des))
    return Trace(
        x=x,
        duty=duty,
        p_des=p_des,
        u=jnp.zeros(p_des.shape[0]),
        status=carry[3],
        failed_tick=carry[4],
    )


def _mpc_with_jax_qp(params, state, y, *, xp, **extra):
    """:func:`runtime.control.schedule.mpc_law` with the jax interior point as its solver:
    a solve that does not converge falls back to the LQG's input, as at run time
    (``extra``: the reference ``ref``, when tracking one). ``params`` is (law, qp) or,
    with the flow slew, (law, qp, FlowSlew): the rate bounds then come from the measured
    bladder pressures and arm angle in ``y`` (``runtime.control.slew.flow_slew``)."""
    law, qp, *model = params

    def solve(x_hat, u_prev, ref=0.0, slew=None):
        result = jax_solve(qp, x_hat, u_prev, ref, slew)
        return result.u0, result.converged

    if not model:
        return mpc_law((law, solve), state, y, xp=xp, **extra)

    def slew(y_):
        return flow_slew(model[0], y_[3], y_[4], y_[0], xp=jnp)

    return mpc_law((law, solve, slew), state, y, xp=xp, **extra)


def _unit(law):
    """``reference_unit`` of a law (jax arrays: a traced law's too)."""
    return reference_unit(law, xp=jnp)


def mpc_outer(law, qp, slew=None) -> OuterController:
    """The MPC (``synthesis.mpc.jax_qp``) on the LQG's current estimate, as an outer law;
    ``slew``: None (the QP's constant rate bounds) or the flow-slew model
    (``runtime.control.slew.flow_slew_model``)."""
    params = (law, qp) if slew is None else (law, qp, slew)
    return OuterController(params, lqg_init(law, xp=jnp), _mpc_with_jax_qp, _unit(law))


def lqg_outer(law) -> OuterController:
    """The LQG law (runtime.control.lqg) as an outer controller on (alpha, beta, Delta p)."""
    return OuterController(law, lqg_init(law, xp=jnp), lqg_law, _unit(law))


def standard_noise(key, config: LoopConfig):
    """(n_ticks, 5) standard normal sensor noise from a PRNG key."""
    return jax.random.normal(key, (config.n_ticks, N_NOISE), dtype=jnp.float64)


def kick_sequence(times, magnitudes, config: LoopConfig):
    """(n_ticks,) pendulum-rate kicks [rad/s] at the ticks nearest to ``times`` [s]."""
    kicks = jnp.zeros(config.n_ticks)
    for t, m in zip(times, magnitudes, strict=True):
        kicks = kicks.at[int(round(t * config.step.tick_rate))].add(m)
    return kicks
