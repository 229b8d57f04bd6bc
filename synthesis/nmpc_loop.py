"""The NMPC as an outer law of the jax closed loop: the generated C through ``jax.pure_callback``.

The jax evaluation runs the very library the artifact carries: each outer tick calls
:func:`runtime.control.nmpc.nmpc_step` (warm start, clipping, feasibility check, the
shared arithmetic of every driver) on the host through ``jax.pure_callback``, its plan
(X, U, warm) carried in the law's state, and :func:`runtime.control.schedule.mpc_law`
applies the LQG's input on a failed tick exactly as the runtime loop does. So the
runtime's lockstep replay of the artifact reproduces this trace up to the two plants'
arithmetic (``synthesis.emit.EQUIVALENCE_TOL``).

Batches (``jax.vmap`` over runs) reach the callback with ``vmap_method="broadcast_all"``
(:data:`VMAP_METHOD`): one host call per outer tick for the whole batch, looping over its
runs in C. ``"sequential"`` (one host call per run and tick) gives the same trace; the
figures that chose between them are in docs/nmpc.md.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from runtime.control.lqg import LqgState, lqg_init
from runtime.control.nmpc import NmpcParams, NmpcTick, Plan, cold_plan, nmpc_step
from runtime.control.schedule import mpc_law
from synthesis.closed_loop import OuterController

VMAP_METHOD = "broadcast_all"
VMAP_METHODS = ("broadcast_all", "sequential")


class NmpcLawState(NamedTuple):
    """The NMPC law between ticks: the LQG's state (its estimate is the NMPC's x0) and
    the plan (X (n (N+1),), U (N,), warm) the next tick is warm-started from."""

    lqg: LqgState
    plan_x: Any
    plan_u: Any
    warm: Any


class NmpcUpdate:
    """The law ``update(law, state, y, *, xp)`` of :mod:`runtime.control.schedule` for the
    NMPC, holding the host-side tick. Static in jit: equal (so one compilation serves)
    when the library's SHA-256, the params and the vmap method are.

    Args:
        tick: ``tick(x0, u_prev, X, U) -> (code, X+, U+, u0)`` with a ``sha256``
            (runtime.control.nmpc.NmpcTick).
        params: the tick's :class:`NmpcParams`. vmap_method: of ``jax.pure_callback``.
    """

    def __init__(self, tick, params: NmpcParams, vmap_method: str = VMAP_METHOD):
        if vmap_method not in VMAP_METHODS:
            raise ValueError(f"vmap_method {vmap_method!r} is not one of {VMAP_METHODS}")
        self.tick, self.params, self.vmap_method = tick, params, vmap_method
        self._key = (tick.sha256, params, vmap_method)

    def __eq__(self, other):
        return isinstance(other, NmpcUpdate) and self._key == other._key

    def __hash__(self):
        return hash(self._key)

    def _host(self, x0, u_prev, plan_x, plan_u, warm):
        """The callback: :func:`nmpc_step` on every run of a (possibly batched) call."""
        n, n_h = self.params.n_states, self.params.horizon
        batch = np.shape(u_prev)
        x0, u_prev = np.reshape(x0, (-1, n)), np.reshape(u_prev, -1)
        plan_x, plan_u = np.reshape(plan_x, (-1, n * (n_h + 1))), np.reshape(plan_u, (-1, n_h))
        warm = np.reshape(warm, -1)
        out_u, out_ok = np.empty(len(u_prev)), np.empty(len(u_prev), bool)
        out_x, out_plan_u = np.empty_like(plan_x), np.empty_like(plan_u)
        for i in range(len(u_prev)):
            plan = Plan(plan_x[i], plan_u[i], bool(warm[i]))
            u0, ok, _, new = nmpc_step(self.tick, self.params, x0[i], u_prev[i], plan)
            out_u[i], out_ok[i], out_x[i], out_plan_u[i] = u0, ok, new.x, new.u
        return (
            out_u.reshape(batch),
            out_ok.reshape(batch),
            out_x.reshape(batch + out_x.shape[1:]),
            out_plan_u.reshape(batch + out_plan_u.shape[1:]),
        )

    def __call__(self, law, state: NmpcLawState, y, *, xp):
        n, n_h = self.params.n_states, self.params.horizon
        shapes = (
            jax.ShapeDtypeStruct((), jnp.float64),
            jax.ShapeDtypeStruct((), jnp.bool_),
            jax.ShapeDtypeStruct((n * (n_h + 1),), jnp.float64),
            jax.ShapeDtypeStruct((n_h,), jnp.float64),
        )
        plan = {}

        def solve(x_hat, u_prev):
            u0, ok, plan["x"], plan["u"] = jax.pure_callback(
                self._host, shapes, x_hat, u_prev, state.plan_x, state.plan_u, state.warm,
                vmap_method=self.vmap_method,
            )  # fmt: skip
            return u0, ok

        lqg, u, ok = mpc_law((law, solve), state.lqg, y, xp=xp)
        return NmpcLawState(lqg, plan["x"], plan["u"], ok), u, ok


def nmpc_outer(law, tick, params: NmpcParams, vmap_method: str = VMAP_METHOD) -> OuterController:
    """The NMPC (``tick``: its generated library) on the LQG ``law``'s estimate."""
    cold = cold_plan(params)
    state = NmpcLawState(
        lqg_init(law, xp=jnp), jnp.asarray(cold.x), jnp.asarray(cold.u), jnp.asarray(False)
    )
    return OuterController(law, state, NmpcUpdate(tick, params, vmap_method))


def load_tick(library: bytes, sha256: str, symbol: str, params: NmpcParams) -> NmpcTick:
    """The generated library's :class:`NmpcTick` from its bytes: written to a private
    temporary directory, checked and loaded, then removed (the loaded code stays mapped)."""
    with tempfile.TemporaryDirectory(prefix="nmpc-") as tmp:
        path = Path(tmp) / "nmpc_tick.so"
        path.write_bytes(library)
        return NmpcTick(path, sha256, symbol, params)
