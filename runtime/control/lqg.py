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


def lqg_update(params: LqgParams, state: LqgState, y, *, xp: Any) -> tuple[LqgState, Any]:
    """One outer tick: estimate (:func:`lqg_estimate`), then u = sat(-K x_hat).

    Returns:
        (new state, u) with u of shape (..., m) in normalised units.
    """
    x_hat = lqg_estimate(params, state, y, xp=xp)
    u_max = xp.asarray(params.u_max)
    u = clip(-(x_hat @ xp.asarray(params.K).T), -u_max, u_max, xp=xp)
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
