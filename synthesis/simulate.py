"""Jitted open-loop rollouts of the full plant in JAX (float64, vmappable, differentiable).

The structure is an outer ``lax.scan`` over 200 Hz ticks (one PWM period each) around an
inner ``lax.scan`` over the RK4 sub-steps of ``runtime.physics.plant.plant_substep``: the
same code the runtime runs with numpy. Failures are values: a run whose state becomes
non-finite or leaves the physical envelope is frozen at its last good state and flagged
in ``status`` instead of raising.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from runtime.physics.params import PlantParams
from runtime.physics.plant import (
    ALPHA,
    BETA,
    P_A,
    P_B,
    PlantState,
    StepConfig,
    end_tick,
    initial_state,
    plant_substep,
)
from synthesis.jaxsetup import require_float64
from synthesis.pytrees import register_pytrees

register_pytrees()  # PlantParams and the law parameters as pytrees

STATUS_OK, STATUS_NONFINITE, STATUS_DIVERGED = 0, 1, 2
STATUS_NAMES = {STATUS_OK: "ok", STATUS_NONFINITE: "non-finite", STATUS_DIVERGED: "diverged"}

# The physical envelope: outside it a run is flagged as diverged (not a plant state).
P_MAX_ENVELOPE = 20e5  # Pa
ANGLE_MAX_ENVELOPE = 50.0  # rad (a pendulum may spin; an unbounded blow-up may not)


@dataclass(frozen=True)
class Rollout:
    """Result of an open-loop rollout (leading batch axes, if any, come first).

    x: (..., n_ticks + 1, NX) state at every tick boundary, x[..., 0, :] the initial one.
    status: (...) int, one of STATUS_*; failed_tick: (...) first bad tick or -1.
    """

    x: Any
    status: Any
    failed_tick: Any


jax.tree_util.register_dataclass(
    Rollout, data_fields=["x", "status", "failed_tick"], meta_fields=[]
)


def _health(x):
    finite = jnp.all(jnp.isfinite(x))
    inside = (
        (jnp.abs(x[P_A]) < P_MAX_ENVELOPE)
        & (jnp.abs(x[P_B]) < P_MAX_ENVELOPE)
        & (jnp.abs(x[ALPHA]) < ANGLE_MAX_ENVELOPE)
        & (jnp.abs(x[BETA]) < ANGLE_MAX_ENVELOPE)
    )
    return jnp.where(finite, jnp.where(inside, STATUS_OK, STATUS_DIVERGED), STATUS_NONFINITE)


def make_tick(config: StepConfig, *, ideal_actuator: bool = False, checkpoint: bool = True):
    """Return ``tick(params, state, drive) -> state`` advancing one PWM period.

    ``drive`` is the (4,) duty vector, or for the ideal actuator a pair (dp_start, dp_end)
    [Pa] ramped linearly over the tick.
    """
    n = config.substeps

    def tick(params: PlantParams, state: PlantState, drive):
        if ideal_actuator:
            dp0, dp1 = drive
            duty = jnp.zeros(4)

            def sub(s, k):
                a = dp0 + (dp1 - dp0) * k / n
                b = dp0 + (dp1 - dp0) * (k + 1) / n
                return plant_substep(params, s, duty, k, config, xp=jnp, imposed_dp=(a, b)), None
        else:
            duty = drive

            def sub(s, k):
                return plant_substep(params, s, duty, k, config, xp=jnp), None

        state, _ = jax.lax.scan(sub, state, jnp.arange(n, dtype=jnp.float64))
        return end_tick(state, duty)

    return jax.checkpoint(tick) if checkpoint else tick


def rollout(
    params: PlantParams, state0: PlantState, drive, config: StepConfig, *, ideal_actuator=False
):
    """Open-loop rollout over ``n_ticks`` ticks (not jitted; wrap with jit/vmap as needed).

    Args:
        drive: (n_ticks, 4) valve duties at 200 Hz, or for ``ideal_actuator=True`` a
            (n_ticks + 1,) sequence of imposed Delta p [Pa] at the tick boundaries
            (linear in between).
    """
    require_float64()
    tick = make_tick(config, ideal_actuator=ideal_actuator)
    if ideal_actuator:
        drives = (drive[:-1], drive[1:])
    else:
        drives = drive

    def body(carry, d):
        state, status, failed, k = carry
        new = tick(params, state, d)
        health = _health(new.x)
        newly_bad = (status == STATUS_OK) & (health != STATUS_OK)
        keep = status == STATUS_OK
        state = jax.tree_util.tree_map(
            lambda a, b: jnp.where(keep & (health == STATUS_OK), a, b), new, state
        )
        status = jnp.where(newly_bad, health, status)
        failed = jnp.where(newly_bad, k, failed)
        return (state, status, failed, k + 1), state.x

    init = (state0, jnp.int32(STATUS_OK), jnp.int32(-1), jnp.int32(0))
    (_, status, failed, _), xs = jax.lax.scan(body, init, drives)
    x = jnp.concatenate([state0.x[None, :], xs], axis=0)
    return Rollout(x=x, status=status, failed_tick=failed)


def initial_state_jax(params: PlantParams, config: StepConfig, **kwargs) -> PlantState:
    """:func:`runtime.physics.plant.initial_state` on jax arrays (unbatched)."""
    return initial_state(params, config, xp=jnp, **kwargs)
