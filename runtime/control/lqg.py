"""Outer-loop (50 Hz) linear laws: the LQG observer-controller and a generic discrete controller.

Both laws are ``(init, update)`` pairs on explicit state, generic in the array namespace
``xp`` (``numpy`` or ``jax.numpy``, passed as a keyword) and free of Python branching on
array values, so the numpy runtime and a jitted jax simulation run the same code. Their
parameters are frozen dataclasses of plain numpy arrays, loadable from an artifact.

Signals are normalised as in the paper (Sec. III-C): measurements ``y`` are
(alpha / pi, beta / pi[, Delta p / p_bar]) and the input ``u`` is Delta p_des / p_bar with
p_bar = 1e5 Pa. ``y_scale`` and ``u_scale`` store the physical size of one normalised unit
so the runtime converts at its edges (``y = y_phys / y_scale``, ``Delta p_des = u * u_scale``).

Shapes: n states, m inputs, p measurements; the state arrays may carry leading batch axes
(``(..., n)``), since every product is written as ``x @ M.T``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from runtime.errors import ConfigError
from runtime.xputil import clip


@dataclass(frozen=True)
class LqgParams:
    """Discrete steady-state LQG law with a current estimator (normalised units).

    The model the law is designed for is x[k+1] = A_d x[k] + B_d u[k], y[k] = C x[k]. Where
    the design has a one-sample computation delay, the model's last m states hold the
    input computed one tick earlier (then applied) and ``B_d`` feeds the new input into them.

    Attributes:
        A_d: (n, n) state transition over one outer tick dt.
        B_d: (n, m) input matrix of the zero-order-hold model.
        C: (p, n) measurement matrix.
        K: (m, n) state-feedback gain, u = -K x_hat.
        L: (n, p) current-estimator (measurement-update) gain M = P C^T (C P C^T + W_d)^-1,
            with P the a-priori error covariance. The predictor-form gain of
            ``control.dlqe`` equals A_d L.
        u_max: (m,) symmetric saturation of the computed input (``inf`` for none); the
            estimator is fed the saturated input, as applied.
        y_scale: (p,) physical size of one normalised measurement unit (rad or Pa).
        u_scale: (m,) physical size of one normalised input unit [Pa].
        dt: outer-loop period [s].
    """

    A_d: np.ndarray
    B_d: np.ndarray
    C: np.ndarray
    K: np.ndarray
    L: np.ndarray
    u_max: np.ndarray
    y_scale: np.ndarray
    u_scale: np.ndarray
    dt: float


class LqgState(NamedTuple):
    """State of the LQG law between ticks.

    x_hat: (..., n) a-posteriori state estimate at the last tick.
    u_prev: (..., m) input the law returned at the last tick (after saturation).
    """

    x_hat: Any
    u_prev: Any


class Reference(NamedTuple):
    """An operating point of the design model, the set point a law regulates to (normalised).

    x: (n,) the model's steady state; u: (m,) the input that holds it (see
    :func:`reference_unit`, :func:`reference_point`).
    """

    x: Any
    u: Any


def steady_state(a_d, b_d, *, xp: Any) -> Reference:
    """The steady state of x+ = a_d x + b_d u with x_1 = 1 (unit alpha / pi): (x, u) solving
    (a_d - I) x + b_d u = 0, x_1 = 1, one square linear system of size n + m (m = 1).

    The pendulum angle x_3 is what the model makes of it, not imposed: the rounding of
    eq. (7)'s printed entries leaves it slightly off zero (docs/studies.md, "Set-point
    study"; the physical equilibrium is upright), and a law regulating to a point that is
    not a steady state of its model would not come to rest there. Array-namespace generic
    (numpy, or jax inside a traced design).

    Raises:
        ConfigError: the model has no unique steady state with x_1 = 1 (m != 1, or the
            equations are singular: the model leaves a state or the input undetermined
            at rest, e.g. a pure integrator besides the held angle).
    """
    n, m = b_d.shape
    if m != 1:
        raise ConfigError("lqg.B_d", f"a reference needs one input, the model has {m}")
    top = xp.concatenate([xp.asarray(a_d) - xp.eye(n), xp.asarray(b_d)], axis=1)
    system = xp.concatenate([top, xp.eye(1, n + 1)], axis=0)  # last row: x_1 = 1
    rhs = xp.eye(1, n + 1, k=n)[0]
    if xp is np and not np.linalg.cond(system) < 1e12:
        raise ConfigError(
            "lqg.A_d",
            "the design model has no unique steady state with alpha held (singular "
            "steady-state equations): it cannot track an arm reference",
        )
    sol = xp.linalg.solve(system, rhs)
    return Reference(x=sol[:n], u=sol[n:])


def reference_unit(params: LqgParams, *, xp: Any = np) -> Reference:
    """The steady state of ``params``' model per radian of arm reference (normalised x and u:
    :func:`steady_state` divided by the measurement scale of alpha, ``y_scale[0]`` = pi)."""
    ss = steady_state(params.A_d, params.B_d, xp=xp)
    scale = xp.asarray(params.y_scale)[0]
    return Reference(x=ss.x / scale, u=ss.u / scale)


def reference_point(unit: Reference, alpha_ref) -> Reference:
    """The operating point for an arm reference ``alpha_ref`` [rad] (scalar)."""
    return Reference(x=unit.x * alpha_ref, u=unit.u * alpha_ref)


def lqg_init(params: LqgParams, *, xp: Any) -> LqgState:
    """The law at rest: zero estimate and zero previous input."""
    n, m = params.B_d.shape
    return LqgState(x_hat=xp.zeros(n), u_prev=xp.zeros(m))


def lqg_estimate(params: LqgParams, state: LqgState, y, *, xp: Any):
    """Current estimate at this tick: predict with the last input, correct with ``y`` (..., p).

    Returns x_hat (..., n); the input chosen from it is committed with :class:`LqgState`.
    """
    a, b, c = xp.asarray(params.A_d), xp.asarray(params.B_d), xp.asarray(params.C)
    x_pred = state.x_hat @ a.T + state.u_prev @ b.T
    return x_pred + (y - x_pred @ c.T) @ xp.asarray(params.L).T


def lqg_update(
    params: LqgParams, state: LqgState, y, *, xp: Any, ref: Reference | None = None
) -> tuple[LqgState, Any]:
    """One outer tick: estimate (:func:`lqg_estimate`), then u = sat(-K x_hat), or with an
    operating point ``ref`` (:func:`reference_point`) u = sat(ref.u - K (x_hat - ref.x)).

    Returns:
        (new state, u) with u of shape (..., m) in normalised units.
    """
    return lqg_feedback(params, lqg_estimate(params, state, y, xp=xp), xp=xp, ref=ref)


def lqg_feedback(params: LqgParams, x_hat, *, xp: Any, ref: Reference | None = None):
    """The saturated state feedback of :func:`lqg_update` at the estimate ``x_hat`` (..., n):
    (the state committing it, u (..., m))."""
    u_max, k = xp.asarray(params.u_max), xp.asarray(params.K)
    if ref is None:
        u = -(x_hat @ k.T)
    else:
        u = ref.u - (x_hat - ref.x) @ k.T
    u = clip(u, -u_max, u_max, xp=xp)
    return LqgState(x_hat=x_hat, u_prev=u), u


@dataclass(frozen=True)
class StateSpaceControllerParams:
    """Generic discrete controller x_c[k+1] = A x_c + B y, u = sat(C x_c + D y).

    Used for the Tustin-discretised continuous LQG. Saturation does not feed back into
    x_c (no anti-windup), as in a plain emulation of the continuous controller.

    Attributes:
        A: (nc, nc), B: (nc, p), C: (m, nc), D: (m, p) discrete controller matrices.
        u_max: (m,) symmetric saturation of u (``inf`` for none).
        y_scale: (p,) physical size of one normalised measurement unit (rad or Pa).
        u_scale: (m,) physical size of one normalised input unit [Pa].
        dt: sampling period [s].
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    u_max: np.ndarray
    y_scale: np.ndarray
    u_scale: np.ndarray
    dt: float


class StateSpaceControllerState(NamedTuple):
    """x_c: (..., nc) controller state."""

    x_c: Any


def ss_init(params: StateSpaceControllerParams, *, xp: Any) -> StateSpaceControllerState:
    """The controller at rest (zero state)."""
    return StateSpaceControllerState(x_c=xp.zeros(params.A.shape[0]))


def ss_update(
    params: StateSpaceControllerParams, state: StateSpaceControllerState, y, *, xp: Any
) -> tuple[StateSpaceControllerState, Any]:
    """One tick with measurement ``y`` (..., p); returns (new state, u (..., m))."""
    a, b = xp.asarray(params.A), xp.asarray(params.B)
    c, d, u_max = xp.asarray(params.C), xp.asarray(params.D), xp.asarray(params.u_max)
    u = clip(state.x_c @ c.T + y @ d.T, -u_max, u_max, xp=xp)
    return StateSpaceControllerState(x_c=state.x_c @ a.T + y @ b.T), u


def lqg_as_state_space(params: LqgParams) -> StateSpaceControllerParams:
    """The unsaturated LQG law as a generic controller on the state (x_hat, u_prev).

    With F = (I - L C), x_hat+ = F A_d x_hat + F B_d u_prev + L y and u = -K x_hat+, so
    the controller matrices are A = [[F A_d, F B_d], [-K F A_d, -K F B_d]],
    B = [[L], [-K L]], C = [-K F A_d, -K F B_d], D = -K L. Saturation is dropped (u_max = inf).
    """
    n, m = params.B_d.shape
    f = np.eye(n) - params.L @ params.C
    top = np.hstack([f @ params.A_d, f @ params.B_d])
    out = -params.K @ top
    return StateSpaceControllerParams(
        A=np.vstack([top, out]),
        B=np.vstack([params.L, -params.K @ params.L]),
        C=out,
        D=-params.K @ params.L,
        u_max=np.full(m, np.inf),
        y_scale=params.y_scale,
        u_scale=params.u_scale,
        dt=params.dt,
    )


def validate_lqg_params(params: LqgParams) -> None:
    """Check shapes, finiteness and the period of concrete (numpy) LQG parameters.

    Raises:
        ConfigError: naming the first offending field (``lqg.<field>``), what it holds and
            what is expected.
    """
    n, m = np.shape(params.B_d)
    p = np.shape(params.C)[0]
    shapes = {"A_d": (n, n), "B_d": (n, m), "C": (p, n), "K": (m, n), "L": (n, p)}
    _check_law("lqg", params, shapes, m=m, p=p)


def validate_ss_params(params: StateSpaceControllerParams) -> None:
    """Check shapes, finiteness and the period of a concrete discrete controller.

    Raises:
        ConfigError: naming the first offending field (``ss.<field>``).
    """
    nc, p = np.shape(params.B)
    m = np.shape(params.C)[0]
    shapes = {"A": (nc, nc), "B": (nc, p), "C": (m, nc), "D": (m, p)}
    _check_law("ss", params, shapes, m=m, p=p)


def _check_law(prefix: str, params: Any, shapes: dict, *, m: int, p: int) -> None:
    shapes = {**shapes, "u_max": (m,), "y_scale": (p,), "u_scale": (m,)}
    for name, shape in shapes.items():
        _check_array(f"{prefix}.{name}", getattr(params, name), shape, allow_inf=name == "u_max")
    if np.any(params.u_max <= 0):
        raise ConfigError(f"{prefix}.u_max", f"must be > 0 (inf for none), got {params.u_max}")
    if not (np.isfinite(params.dt) and params.dt > 0):
        raise ConfigError(f"{prefix}.dt", f"must be a finite period > 0 s, got {params.dt!r}")


def _check_array(key: str, value: Any, shape: tuple[int, ...], *, allow_inf: bool) -> None:
    arr = np.asarray(value)
    if arr.shape != shape:
        raise ConfigError(key, f"expected shape {shape}, got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise ConfigError(key, f"expected a float array, got dtype {arr.dtype}")
    bad = np.isnan(arr) if allow_inf else ~np.isfinite(arr)
    if np.any(bad):
        raise ConfigError(key, f"contains non-finite entries: {arr}")
