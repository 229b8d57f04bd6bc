"""Pressure-limited MPC on the outer-loop LTI model, solved by DAQP or OSQP (runtime: numpy,
daqp, osqp).

The problem, in the paper's normalised units (Sec. III-C: x = (alpha, alpha', beta, beta')
/ (pi, 10 pi, pi, 10 pi) [, Delta p / p_bar], u = Delta p_des / p_bar)::

    min   sum_{k=0}^{N-1} (x_k' Q x_k + R u_k^2) + x_N' P x_N + sum_{k=1}^{N} (w1 s_k + w2 s_k^2)
    s.t.  x_{k+1} = A_d x_k + B_d u_k,            x_0 = the current state estimate
          u_min <= u_k <= u_max,                  (reachable pressure difference)
          -du_down <= u_k - u_{k-1} <= du_up,     (u_{-1} = the input applied last tick)
          |x_{k,1}| <= x1_max + s_k,  s_k >= 0    (soft limit on alpha / pi)

It is condensed with LQR pre-stabilisation, u_k = -K x_k + v_k. With P the DARE solution and
K the LQR gain of (A_d, B_d, Q, R), the cost telescopes to x_0' P x_0 + h |v|^2 with the
scalar h = R + B_d' P B_d: the Hessian is h I, the linear term is constant, and without an
active constraint v = 0, i.e. the MPC is the LQR. Every constraint row is affine in
(x_0, u_prev) through its bounds only, so the QP is set up once and each tick updates
the bound vectors ``l``, ``u`` and warm starts from the previous tick. The rate bounds
are du_up = du_down = du_max (``slew = "constant"``, the default) or given per tick
(``slew = "flow"``: from the valve flow at the current bladder pressures,
:mod:`runtime.control.slew`, held over the horizon); they enter the rate rows' bounds
alone. Rows are scaled to unit norm and the slack gets a unit of its own
(:class:`OsqpData`). Two solvers take the same QP (:class:`MpcSolver`): DAQP
(:class:`DaqpMpc`, the default: a dual active-set method, exact, warm-started from the
previous active set) and OSQP (:class:`OsqpMpc`, ADMM to a tolerance); an artifact names
its solver (``runtime.artifact``).

The condensed form was chosen by measurement over the sparse one (states, inputs and
slacks as variables, dynamics as equality rows): on the same closed-loop states the sparse
problem needed 35 instead of 5 iterations at the median in a quiet loop, and 1100 instead
of 410 on average when constraints were active.

An arm reference r = alpha_ref / pi is tracked in deviation coordinates: with (x_r, u_r)
= r (x_ss, u_ss) the model's steady state (``runtime.control.lqg.steady_state``) the cost
is the one above on (x_k - x_r, u_k - u_r), pre-stabilised as u_k = u_r - K (x_k - x_r)
+ v_k, and the bounds stay on the absolute u_k and x_{k,1}: every row is then affine in
(x_0, u_prev, r), so r is one more column of the bound offsets and the QP is otherwise
the same (r = 0 is the regulator).

:func:`predict` and :func:`condense` are array-namespace generic (``xp``), so the jax QP
of the synthesis side is built from the same code. The QP variables are z = (v, s) with
v, s in R^N; the 5 N constraint rows are, in order: u_k (N), u_k - u_{k-1} (N),
x_{k+1,1} - s_k (N), x_{k+1,1} + s_k (N), s_k (N).
"""

from __future__ import annotations

import abc
import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, NamedTuple

import daqp
import numpy as np
import osqp
import scipy.sparse as sparse

from runtime.control.lqg import steady_state
from runtime.control.slew import SLEW_MODES
from runtime.errors import ConfigError

OSQP_INFINITY = 1e30  # OSQP's own bound for "no bound" (OSQP_INFTY)
CONSISTENCY_RTOL = 1e-7  # relative tolerance of the DARE / LQR consistency check
# Statuses after which OSQP's iterate is still a good warm start (the budget ran out).
_OUT_OF_BUDGET = (
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
    osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
)
MATRIX_FIELDS = ("A_d", "B_d", "Q", "R", "P", "K")
SCALAR_FIELDS = ("u_min", "u_max", "du_max", "x1_max", "slack_linear", "slack_quadratic")
SLEW_FIELDS = ("slew", "slew_p_src")  # stored for the flow slew only (MpcParams.to_arrays)


@dataclass(frozen=True)
class MpcParams:
    """The MPC as plain arrays and floats (normalised units), as stored in an artifact.

    Attributes:
        A_d: (n, n) state transition over one outer tick.
        B_d: (n, 1) input matrix of the zero-order-hold model.
        Q: (n, n) stage state weight (symmetric, PSD).
        R: (1, 1) stage input weight (> 0).
        P: (n, n) terminal weight, the DARE solution of (A_d, B_d, Q, R).
        K: (1, n) the matching LQR gain (u = -K x), used for pre-stabilisation.
        horizon: N, number of predicted inputs (>= 1).
        u_min, u_max: input bounds [normalised, Delta p / p_bar], u_min < u_max.
        du_max: largest change of u between consecutive outer ticks (> 0).
        x1_max: soft bound on |x_1| = |alpha| / pi (> 0).
        slack_linear, slack_quadratic: weights w1 (> 0) and w2 (>= 0) of the slack s on
            the x_1 bound, in cost units per normalised unit (squared for w2).
        slew: how the rate bounds are set (``runtime.control.slew.SLEW_MODES``):
            ``"constant"`` (the default, and every artifact without the field) bounds
            |u_k - u_{k-1}| by du_max; ``"flow"`` takes per-tick bounds (du_up, du_down)
            from the valve flow at the current bladder pressures (``flow_slew``), which
            the MPC law passes to every solve (a solve given none keeps +-du_max).
        slew_p_src: the supply pressure the flow slew assumes [Pa, absolute] (``"flow"``
            only; NaN, and not stored, for the constant slew).
    """

    A_d: np.ndarray
    B_d: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    K: np.ndarray
    horizon: int
    u_min: float
    u_max: float
    du_max: float
    x1_max: float
    slack_linear: float
    slack_quadratic: float
    slew: str = "constant"
    slew_p_src: float = math.nan

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Every field as a numpy array (scalars 0-d, ``slew`` a 0-d string), e.g. for
        ``np.savez``; the slew fields only for the flow slew, so a constant-slew MPC
        stores exactly the arrays it stored before the fields existed."""
        names = [f.name for f in fields(self)]
        if self.slew == "constant":
            names = [n for n in names if n not in SLEW_FIELDS]
        return {name: np.asarray(getattr(self, name)) for name in names}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any]) -> MpcParams:
        """Rebuild and validate (:func:`validate_mpc_params`) from :meth:`to_arrays` output
        (without the slew fields: the constant slew).

        Raises:
            ConfigError: on a missing or unknown key, or any check of the validation.
        """
        names = {f.name for f in fields(cls)}
        missing, unknown = names - set(arrays) - set(SLEW_FIELDS), set(arrays) - names
        if missing or unknown:
            raise ConfigError(
                "mpc",
                f"missing keys {sorted(missing)}, unknown keys {sorted(unknown)}; "
                f"expected exactly {sorted(names)}",
            )
        horizon = np.asarray(arrays["horizon"])
        if horizon.shape != () or not np.issubdtype(horizon.dtype, np.integer):
            raise ConfigError("mpc.horizon", f"must be an integer scalar, got {horizon!r}")
        values = {name: _float_array(name, arrays[name]) for name in MATRIX_FIELDS}
        for name in SCALAR_FIELDS:
            value = _float_array(name, arrays[name])
            if value.shape != ():
                raise ConfigError(f"mpc.{name}", f"must be a scalar, got shape {value.shape}")
            values[name] = float(value)
        values.update(_slew_fields(arrays))
        params = cls(horizon=int(horizon), **values)
        validate_mpc_params(params)
        return params


def _slew_fields(arrays: Mapping[str, Any]) -> dict[str, Any]:
    """``slew`` (a 0-d string array) and ``slew_p_src`` of :meth:`MpcParams.from_arrays`,
    as far as stored (checked by :func:`validate_mpc_params`)."""
    out: dict[str, Any] = {}
    if "slew" in arrays:
        slew = np.asarray(arrays["slew"])
        if slew.shape != () or slew.dtype.kind != "U":
            raise ConfigError("mpc.slew", f"must be one of {list(SLEW_MODES)}, got {slew!r}")
        out["slew"] = str(slew)
    if "slew_p_src" in arrays:
        value = _float_array("slew_p_src", arrays["slew_p_src"])
        if value.shape != ():
            raise ConfigError("mpc.slew_p_src", f"must be a scalar, got shape {value.shape}")
        out["slew_p_src"] = float(value)
    return out


def _float_array(name: str, value: Any) -> np.ndarray:
    try:
        return np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"mpc.{name}", f"expected numbers, got {value!r}") from None


@dataclass(frozen=True)
class OsqpSettings:
    """OSQP settings of the runtime problem (JSON-friendly; see the OSQP documentation).

    Chosen by measurement on the closed loop of ``synthesize bench mpc``: with a warm
    start most ticks converge in one iteration, so termination is checked every iteration
    (OSQP's default of 25 rounds every solve up to a multiple of 25); eps 1e-5 is needed
    for |u0 - u_exact| <= 1e-3 u_max when the alpha bound is active (1e-4 gave 3e-3);
    polishing costs a factorisation (about 25 us) on every solve.

    Attributes:
        eps_abs, eps_rel: absolute and relative residual tolerances.
        max_iter: iteration limit; reaching it makes the tick not ok.
        check_termination: iterations between termination checks.
        polishing: refine the solution on the guessed active set.
        time_limit: limit on one solve [s]; reaching it makes the tick not ok (overrun).
    """

    eps_abs: float = 1e-5
    eps_rel: float = 1e-5
    max_iter: int = 4000
    check_termination: int = 1
    polishing: bool = False
    time_limit: float = 2e-3

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> OsqpSettings:
        """Build from :meth:`to_dict` output; unknown keys raise ``ConfigError``."""
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise ConfigError("mpc.osqp", f"unknown settings {sorted(unknown)}")
        settings = cls(**data)
        _check_settings(settings)
        return settings


def _check_settings(settings: OsqpSettings) -> None:
    for name in ("eps_abs", "eps_rel", "time_limit"):
        value = getattr(settings, name)
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not (number and math.isfinite(value) and value >= 0):
            raise ConfigError(f"mpc.osqp.{name}", f"must be a finite number >= 0, got {value!r}")
    for name in ("max_iter", "check_termination"):
        value = getattr(settings, name)
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
            raise ConfigError(f"mpc.osqp.{name}", f"must be an integer >= 1, got {value!r}")
    if not isinstance(settings.polishing, bool):
        raise ConfigError(
            "mpc.osqp.polishing", f"must be true or false, got {settings.polishing!r}"
        )


def check_limits(
    prefix: str,
    *,
    horizon: Any,
    u_min: Any,
    u_max: Any,
    du_max: Any,
    x1_max: Any,
    slack_linear: Any,
    slack_quadratic: Any,
) -> None:
    """Check that the constraint set and slack weights describe a feasible, sensible QP.

    Raises:
        ConfigError: naming ``<prefix>.<field>``, the value and what is allowed.
    """
    if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 1:
        raise ConfigError(f"{prefix}.horizon", f"must be an integer >= 1, got {horizon!r}")
    scalars = {
        "u_min": u_min,
        "u_max": u_max,
        "du_max": du_max,
        "x1_max": x1_max,
        "slack_linear": slack_linear,
        "slack_quadratic": slack_quadratic,
    }
    for name, value in scalars.items():
        if not (isinstance(value, int | float | np.floating) and math.isfinite(value)):
            raise ConfigError(f"{prefix}.{name}", f"must be a finite number, got {value!r}")
    if not u_min < u_max:
        raise ConfigError(
            f"{prefix}.u_min", f"must be < u_max = {u_max!r} (empty input range), got {u_min!r}"
        )
    for name in ("du_max", "x1_max", "slack_linear"):
        if not scalars[name] > 0:
            raise ConfigError(f"{prefix}.{name}", f"must be > 0, got {scalars[name]!r}")
    if not slack_quadratic >= 0:
        raise ConfigError(f"{prefix}.slack_quadratic", f"must be >= 0, got {slack_quadratic!r}")


def check_slew(prefix: str, slew: Any, p_src: Any) -> None:
    """Check the slew mode and its supply pressure [Pa, absolute]: finite and > 0 for
    ``"flow"``, NaN (unused) for ``"constant"``.

    Raises:
        ConfigError: naming ``<prefix>.slew`` or ``<prefix>.slew_p_src``.
    """
    if not (isinstance(slew, str) and slew in SLEW_MODES):
        raise ConfigError(f"{prefix}.slew", f"must be one of {list(SLEW_MODES)}, got {slew!r}")
    number = isinstance(p_src, int | float | np.floating) and not isinstance(p_src, bool)
    if slew == "flow" and not (number and math.isfinite(p_src) and p_src > 0):
        raise ConfigError(
            f"{prefix}.slew_p_src",
            f"the flow slew needs the supply pressure in Pa (absolute, > 0), got {p_src!r}",
        )
    if slew == "constant" and not (number and math.isnan(p_src)):
        raise ConfigError(
            f"{prefix}.slew_p_src",
            f"applies to the flow slew only (slew is 'constant'), got {p_src!r}",
        )


def validate_mpc_params(params: MpcParams) -> None:
    """Check shapes, finiteness, limits and that (P, K) are the DARE / LQR pair.

    The last check is the known answer behind the condensed QP: the condensed Hessian must
    equal h I and its cross term with x_0 must vanish (relative tolerance 1e-7).

    Raises:
        ConfigError: naming the first offending field (``mpc.<field>``).
    """
    n = np.shape(params.A_d)[0] if np.ndim(params.A_d) == 2 else -1
    shapes = {"A_d": (n, n), "B_d": (n, 1), "Q": (n, n), "R": (1, 1), "P": (n, n), "K": (1, n)}
    for name, shape in shapes.items():
        value = np.asarray(getattr(params, name))
        if n < 1 or value.shape != shape:
            raise ConfigError(
                f"mpc.{name}", f"expected shape {shape} (n states), got {value.shape}"
            )
        if not np.all(np.isfinite(value)):
            raise ConfigError(f"mpc.{name}", f"contains non-finite entries: {value}")
    check_limits("mpc", **{name: getattr(params, name) for name in ("horizon", *SCALAR_FIELDS)})
    check_slew("mpc", params.slew, params.slew_p_src)
    hessian, cross = condensed_cost(params)
    h = hessian_scale(params)
    scale = h + float(np.max(np.abs(params.P)))
    deviation = max(np.max(np.abs(hessian - h * np.eye(params.horizon))), np.max(np.abs(cross)))
    if not (h > 0 and deviation <= CONSISTENCY_RTOL * scale):
        raise ConfigError(
            "mpc.P",
            "P and K are not the DARE solution and LQR gain of (A_d, B_d, Q, R): the condensed "
            f"cost deviates from x0' P x0 + h |v|^2 by {deviation / scale:.3g} (relative, allowed "
            f"{CONSISTENCY_RTOL:g}); design them with synthesis.mpc.design_mpc",
        )


def hessian_scale(params: MpcParams) -> float:
    """h = R + B_d' P B_d, the cost per squared unit of the input correction v."""
    return float((params.R + params.B_d.T @ params.P @ params.B_d)[0, 0])


def predict(a, b, k, horizon: int, *, xp: Any):
    """Predicted states under u_j = -K x_j + v_j: x_j = phi[j] x_0 + gamma[j] v.

    Args:
        a: (n, n), b: (n, 1), k: (1, n) model and pre-stabilising gain.
        horizon: N.

    Returns:
        (phi, gamma) of shapes (N + 1, n, n) and (N + 1, n, N).
    """
    n = a.shape[0]
    a_cl = a - b @ k
    unit = xp.eye(horizon)
    phi, gamma = [xp.eye(n)], [xp.zeros((n, horizon))]
    for j in range(horizon):
        phi.append(a_cl @ phi[-1])
        gamma.append(a_cl @ gamma[-1] + b @ unit[j : j + 1])
    return xp.stack(phi), xp.stack(gamma)


class Condensed(NamedTuple):
    """The constrained quantities as affine maps of (x_0, v) (shapes for N steps, n states).

    u = f_u x_0 + g_u v and x1 = f_x1 x_0 + g_x1 v, where x1[j] is the first state of
    x_{j+1}: f_u, f_x1 (N, n); g_u, g_x1 (N, N).
    """

    f_u: Any
    g_u: Any
    f_x1: Any
    g_x1: Any


def condense(a, b, k, horizon: int, *, xp: Any) -> Condensed:
    """Affine maps from (x_0, v) to the predicted inputs and first states (:class:`Condensed`)."""
    phi, gamma = predict(a, b, k, horizon, xp=xp)
    k_row = k[0]
    return Condensed(
        f_u=-xp.einsum("i,jik->jk", k_row, phi[:-1]),
        g_u=xp.eye(horizon) - xp.einsum("i,jik->jk", k_row, gamma[:-1]),
        f_x1=phi[1:, 0, :],
        g_x1=gamma[1:, 0, :],
    )


def condensed_cost(params: MpcParams) -> tuple[np.ndarray, np.ndarray]:
    """Quadratic and cross terms of the cost in v: cost = v' H v + 2 v' X x_0 + x_0' (.) x_0.

    Returns:
        (H (N, N), X (N, n)).
    """
    phi, gamma = predict(params.A_d, params.B_d, params.K, params.horizon, xp=np)
    c = condense(params.A_d, params.B_d, params.K, params.horizon, xp=np)
    weights = [params.Q] * params.horizon + [params.P]
    hessian = params.R[0, 0] * c.g_u.T @ c.g_u
    cross = params.R[0, 0] * c.g_u.T @ c.f_u
    for w, ph, ga in zip(weights, phi, gamma, strict=True):
        hessian = hessian + ga.T @ w @ ga
        cross = cross + ga.T @ w @ ph
    return hessian, cross


class OsqpData(NamedTuple):
    """The OSQP problem min 1/2 z'Hz + q'z s.t. l <= C z <= u, with l, u affine in (x_0, u_prev).

    z = (v, s / slack_unit). hessian: (2N, 2N) sparse diagonal, linear: (2N,),
    constraints: (5N, 2N) sparse, each row scaled to unit norm; lower, upper: (5N,) bounds
    at x_0 = 0, u_prev = 0, r = 0 (scaled alike); offset: (5N, n + 2) so that the bounds at
    (x_0, u_prev, r) are ``lower - offset @ [x_0, u_prev, r]`` (same for upper). slack_unit:
    the slack's unit, chosen so its cost curvature (or, if w2 = 0, its slope) matches
    the input's. The two scalings precondition ADMM (their effect on the iteration count
    is measured in the README, "Controllers"). row_scale: (5N,) the factor each row and
    its bounds were scaled by (a solver writes per-tick rate bounds with it).
    """

    hessian: sparse.csc_matrix
    linear: np.ndarray
    constraints: sparse.csc_matrix
    lower: np.ndarray
    upper: np.ndarray
    offset: np.ndarray
    slack_unit: float
    row_scale: np.ndarray


def reference_gain(params: MpcParams) -> float:
    """u_r + K x_r per unit of the reference r (steady state at x_1 = 1): the feedforward of
    the pre-stabilised input u_0 = -K x_0 + r (u_ss + K x_ss) + v_0."""
    ss = steady_state(params.A_d, params.B_d, xp=np)
    return float(ss.u[0] + params.K[0] @ ss.x)


def constraint_rows(params: MpcParams) -> tuple[np.ndarray, np.ndarray]:
    """The 3 N constrained quantities w = g v + f @ [x_0, u_prev, r]: u_k, u_k - u_{k-1},
    x_{k+1,1}, with r = alpha_ref / pi the arm reference (module docstring).

    In deviation coordinates the rows are g v + f0 @ [x_0 - r x_ss, u_prev - r u_ss] plus
    r (u_ss, 0, x_ss,1) (the absolute input and angle), so the column of r is that
    constant less f0 @ [x_ss, u_ss].

    Returns:
        (g (3N, N), f (3N, n + 2)).
    """
    n_h = params.horizon
    c = condense(params.A_d, params.B_d, params.K, n_h, xp=np)
    diff = np.eye(n_h) - np.eye(n_h, k=-1)
    previous = np.zeros((n_h, 1))
    previous[0, 0] = -1.0
    no_input = np.zeros((n_h, 1))
    g = np.vstack([c.g_u, diff @ c.g_u, c.g_x1])
    f0 = np.block([[c.f_u, no_input], [diff @ c.f_u, previous], [c.f_x1, no_input]])
    ss = steady_state(params.A_d, params.B_d, xp=np)
    ones = np.ones(n_h)
    level = np.concatenate([ss.u[0] * ones, 0.0 * ones, ss.x[0] * ones])
    column = level - f0 @ np.concatenate([ss.x, ss.u])
    return g, np.column_stack([f0, column])


def osqp_data(params: MpcParams) -> OsqpData:
    """Assemble the condensed QP of :class:`MpcParams` (rows as in the module docstring)."""
    n_h, p = params.horizon, params
    h = hessian_scale(params)
    unit = math.sqrt(h / p.slack_quadratic) if p.slack_quadratic > 0 else 2 * h / p.slack_linear
    g, f = constraint_rows(params)
    g_x1, f_x1 = g[2 * n_h :], f[2 * n_h :]
    eye, zero = unit * np.eye(n_h), np.zeros((n_h, n_h))
    constraints = np.block(
        [[g[: 2 * n_h], np.zeros((2 * n_h, n_h))], [g_x1, -eye], [g_x1, eye], [zero, eye]]
    )
    row_scale = 1.0 / np.linalg.norm(constraints, axis=1)
    offset = np.vstack([f, f_x1, np.zeros_like(f_x1)])
    full = np.ones(n_h)
    big = OSQP_INFINITY * full
    lower = np.concatenate([p.u_min * full, -p.du_max * full, -big, -p.x1_max * full, 0 * full])
    upper = np.concatenate([p.u_max * full, p.du_max * full, p.x1_max * full, big, big])
    curvature = np.concatenate([2 * h * full, 2 * p.slack_quadratic * unit**2 * full])
    return OsqpData(
        hessian=sparse.diags(curvature, format="csc"),
        linear=np.concatenate([0 * full, p.slack_linear * unit * full]),
        constraints=sparse.csc_matrix(row_scale[:, None] * constraints),
        lower=np.maximum(row_scale * lower, -OSQP_INFINITY),
        upper=np.minimum(row_scale * upper, OSQP_INFINITY),
        offset=row_scale[:, None] * offset,
        slack_unit=unit,
        row_scale=row_scale,
    )


class Plan(NamedTuple):
    """The plan of the last solve: inputs u (N,), predicted x_{k+1,1} (N,), slacks s (N,)."""

    u: np.ndarray
    x1: np.ndarray
    slack: np.ndarray


class MpcSolver(abc.ABC):
    """The runtime MPC: the condensed QP built once, :meth:`solve` per outer tick.

    ``MpcSolver(params, settings=...)`` picks the solver by the type of ``settings``:
    :class:`DaqpSettings` or None (the default) give :class:`DaqpMpc`, :class:`OsqpSettings`
    gives :class:`OsqpMpc`. Both solve the same problem (:func:`osqp_data`), warm-started
    from the previous tick, and share this interface; a solve that fails returns the
    rate-limited LQR input and ok = False, so the caller falls back to its LQG.

    Args:
        params: the MPC (validated here).
        settings: solver settings (keyword-only), see above.
    """

    settings: DaqpSettings | OsqpSettings

    def __new__(cls, params: MpcParams, *, settings: DaqpSettings | OsqpSettings | None = None):
        if cls is MpcSolver:
            cls = OsqpMpc if isinstance(settings, OsqpSettings) else DaqpMpc
        return super().__new__(cls)

    def _setup(self, params: MpcParams) -> OsqpData:
        """Validate ``params``, set the state both solvers share and return the QP."""
        validate_mpc_params(params)
        self.params = params
        data = osqp_data(params)
        self._xu = np.zeros(data.offset.shape[1])  # [x_0, u_prev, r]
        self._k = params.K[0].copy()
        self._n = params.K.shape[1]
        self._ref_gain = reference_gain(params)
        self._rows = constraint_rows(params)
        self._z = np.zeros(data.hessian.shape[0])
        self._slack_unit = data.slack_unit
        self._constant = (params.du_max, params.du_max)
        self._rate = self._constant  # (du_up, du_down) now in the rate rows
        return data

    def _rate_rows(self, lower0: np.ndarray, upper0: np.ndarray, first: int, data: OsqpData):
        """Where the rate rows' bounds sit in a solver's bound vectors at x_0 = 0 (``first``:
        index of the first of their N rows), for :meth:`_set_rate`."""
        n_h = self.params.horizon
        rows = slice(first, first + n_h)
        self._rate_lower, self._rate_upper = lower0[rows], upper0[rows]  # views
        self._rate_scale = data.row_scale[n_h : 2 * n_h].copy()

    def _set_rate(self, rate: tuple[float, float]) -> None:
        """Write -du_down <= u_k - u_{k-1} <= du_up, rate = (du_up, du_down), into the rate
        rows (in place)."""
        np.multiply(self._rate_scale, -rate[1], out=self._rate_lower)
        np.multiply(self._rate_scale, rate[0], out=self._rate_upper)
        self._rate = rate

    @abc.abstractmethod
    def reset(self) -> None:
        """Forget the warm start: the next solve starts cold."""

    @abc.abstractmethod
    def _solve_qp(self, xu: np.ndarray) -> tuple[np.ndarray | None, str, int, bool]:
        """Solve at xu = [x_0, u_prev, r] (n + 2,): (z or None on failure, status,
        iterations, keep the warm start after a failure)."""

    def solve(
        self, x0, u_prev: float, ref: float = 0.0, *, slew=None
    ) -> tuple[float, bool, dict[str, Any]]:
        """One tick: the first input of the MPC plan at state ``x0`` (n,), tracking the arm
        reference ``ref`` = alpha_ref / pi (0: the regulator; module docstring), with the
        rate bounds ``slew`` = (du_up, du_down) >= 0 of this tick (None: du_max both ways).

        ``u_prev`` (the input applied last tick) is clipped to [u_min, u_max], which keeps
        the hard constraints feasible. Never raises on bad values or solver failure.

        Returns:
            (u0, ok, info). ``ok`` is True only when the solver reports a solution;
            otherwise ``u0`` is the saturated LQR input -K x0 + r (u_ss + K x_ss) (clipped
            to the bounds and the rate limit; ``u_prev`` held for a non-finite state, NaN
            for a malformed call) so the caller can fall back to its LQG; the warm start is
            kept when only OSQP's iteration or time budget ran out, else reset. ``info``
            holds ``status`` (str), ``iterations`` (int) and ``solve_time_s`` (wall time of
            this call [s]).
        """
        start = time.perf_counter()
        p = self.params
        xu = self._xu
        try:
            u_prev = min(max(float(u_prev), p.u_min), p.u_max)
            xu[: self._n] = x0
            xu[self._n] = u_prev
            xu[-1] = ref
            rate = self._constant if slew is None else (float(slew[0]), float(slew[1]))
        except (TypeError, ValueError, IndexError):
            return self._fail(math.nan, "malformed input", 0, start)
        if not math.isfinite(float(xu @ xu)):
            return self._fail(u_prev, "non-finite input", 0, start)
        if rate is not self._rate:  # a per-tick slew, or back to the constant after one
            if not (0.0 <= rate[0] < math.inf and 0.0 <= rate[1] < math.inf):
                return self._fail(u_prev, f"bad slew bounds {rate}", 0, start)
            self._set_rate(rate)
        z, status, iterations, keep = self._solve_qp(xu)
        lqr = self._ref_gain * float(xu[-1]) - float(self._k @ xu[: self._n])
        if z is None:
            return self._fail(self._rate_limited(lqr, u_prev), status, iterations, start, keep)
        self._z = z
        elapsed = time.perf_counter() - start
        return lqr + float(z[0]), True, {
            "status": status, "iterations": iterations, "solve_time_s": elapsed,
        }  # fmt: skip

    def plan(self) -> Plan:
        """Predicted inputs, x_1 and slacks of the last solve (telemetry).

        After a failed solve: the unconstrained LQR plan (v = 0) from that state.
        """
        n_h = self.params.horizon
        g, f = self._rows
        w = g @ self._z[:n_h] + f @ self._xu
        return Plan(u=w[:n_h], x1=w[2 * n_h :], slack=self._slack_unit * self._z[n_h:])

    def _rate_limited(self, u: float, u_prev: float) -> float:
        p, (du_up, du_down) = self.params, self._rate
        u = min(max(u, u_prev - du_down), u_prev + du_up)
        return min(max(u, p.u_min), p.u_max)

    def _fail(self, u0: float, status: str, iterations: int, start: float, keep=False):
        if not keep:
            self.reset()
        self._z = np.zeros(self._z.size)
        elapsed = time.perf_counter() - start
        return u0, False, {"status": status, "iterations": iterations, "solve_time_s": elapsed}


@dataclass(frozen=True)
class DaqpSettings:
    """Limits of the runtime DAQP solve (JSON-friendly); DAQP's tolerances stay its own.

    DAQP is a dual active-set method: it ends on the exact solution of its final active
    set (to rounding), so no tolerance enters the input, and an artifact stores no DAQP
    settings. The limits only bound the time of a tick; the iteration counts and time-limit
    hits they leave room for are measured by ``synthesize bench mpc`` (README).

    Attributes:
        iter_limit: iteration limit (DAQP exit -4); reaching it makes the tick not ok.
        time_limit: limit on one solve [s], checked by DAQP between iterations (exit -7);
            reaching it makes the tick not ok (overrun).
    """

    iter_limit: int = 1000
    time_limit: float = 2e-3

    def __post_init__(self):
        value = self.iter_limit
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
            raise ConfigError("mpc.daqp.iter_limit", f"must be an integer >= 1, got {value!r}")
        value = self.time_limit
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not (number and math.isfinite(value) and value > 0):
            raise ConfigError("mpc.daqp.time_limit", f"must be a finite number > 0, got {value!r}")


DAQP_STATUS = {
    1: "solved",
    2: "solved with soft slack",
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "iteration limit reached",
    -5: "nonconvex",
    -6: "overdetermined initial active set",
    -7: "time limit reached",
}  # DAQP's exit flags (daqp/include/constants.h)


class DaqpMpc(MpcSolver):
    """The runtime MPC solved by DAQP (``daqp.Model``), warm-started from the last active set.

    The variables are those of :func:`osqp_data`, z = (v, s / slack_unit); DAQP takes its
    N ``s >= 0`` rows as simple bounds (with infinite bounds on v) and the other 4 N rows
    as general constraints, in the order of :func:`osqp_data`. The one-sided rows get
    -inf / +inf there (fixed at setup: DAQP drops infinite sides from the working set for
    good). Each tick updates the bounds only; the model keeps its working set, which is
    the warm start (``daqp.Model`` rather than ``daqp.solve``, which sets the problem up
    on every call: chosen by measurement, README). A tick whose bounds admit z = 0 (the
    LQR plan; the optimum then, as v = 0 minimises h |v|^2 and s = 0 the slack cost)
    returns it without calling DAQP, leaving the working set as it was.

    A returned z is accepted only when DAQP exits with 1 (solved) and z meets every row
    within DAQP's own primal tolerance: daqp 0.11 was seen to report exit 1 on a model
    whose bounds had been updated to an infeasible set. With the input bounds clipped this
    cannot happen for a finite state; it is checked anyway.
    """

    def __init__(self, params: MpcParams, *, settings: DaqpSettings | None = None):
        data = self._setup(params)
        self.settings = DaqpSettings() if settings is None else settings
        if not isinstance(self.settings, DaqpSettings):
            raise ConfigError("mpc.daqp", f"expected DaqpSettings, got {self.settings!r}")
        n_h = params.horizon
        general = np.arange(4 * n_h)
        order = np.concatenate([np.arange(4 * n_h, 5 * n_h), general])  # s >= 0 rows first
        self._lower0 = np.concatenate([np.full(n_h, -np.inf), data.lower[order]])
        self._upper0 = np.concatenate([np.full(n_h, np.inf), data.upper[order]])
        self._lower0[self._lower0 <= -OSQP_INFINITY / 10] = -np.inf  # scaled "no bound"
        self._upper0[self._upper0 >= OSQP_INFINITY / 10] = np.inf
        self._offset = np.vstack([np.zeros((n_h, data.offset.shape[1])), data.offset[order]])
        self._lower, self._upper = self._lower0.copy(), self._upper0.copy()
        self._rate_rows(self._lower0, self._upper0, 3 * n_h, data)  # after v, s, u_k
        self._shift = np.empty_like(self._lower0)
        self._rows_a = np.ascontiguousarray(data.constraints.toarray()[general])
        self._w = np.empty(4 * n_h)
        self._cold = np.zeros(self._lower0.size, dtype=np.int32)  # sense: all inactive
        self._n_h = n_h
        self._zero = np.zeros(2 * n_h)
        self._model = daqp.Model()
        flag, _ = self._model.setup(
            data.hessian.toarray(), data.linear, self._rows_a, self._upper0, self._lower0
        )
        if flag < 0:  # validated params always set up; a guard, not a path
            raise ConfigError("mpc", f"DAQP setup failed (exit {flag})")
        self._model.settings = {
            "iter_limit": self.settings.iter_limit,
            "time_limit": self.settings.time_limit,
        }
        self._tolerance = float(self._model.settings["primal_tol"])

    def reset(self) -> None:
        """Forget the warm start: the next solve starts from an empty active set."""
        self._model.update(sense=self._cold)

    def _solve_qp(self, xu):
        np.matmul(self._offset, xu, out=self._shift)
        np.subtract(self._lower0, self._shift, out=self._lower)
        np.subtract(self._upper0, self._shift, out=self._upper)
        if self._lower.max() <= 0.0 <= self._upper.min():  # z = 0, the LQR plan, is feasible
            return self._zero, "solved", 0, False
        model = self._model
        model.update(bupper=self._upper, blower=self._lower)
        z, _, flag, info = model.solve()
        iterations = int(info["iterations"])
        if flag != 1:
            return None, DAQP_STATUS.get(flag, f"exit {flag}"), iterations, False
        w, n_s = self._w, 2 * self._n_h
        np.matmul(self._rows_a, z, out=w)
        low, up = self._lower[n_s:], self._upper[n_s:]
        violation = max(
            float(np.max(low - w)), float(np.max(w - up)), -float(np.min(z[n_s // 2 :]))
        )
        if not violation <= self._tolerance:  # NaN in z fails here too
            return None, f"infeasible solution (row violated by {violation:.3g})", iterations, False
        return z, "solved", iterations, False


class OsqpMpc(MpcSolver):
    """The runtime MPC solved by OSQP: one problem set up once, warm-started each tick.

    The problem is set up with the public ``osqp.OSQP`` interface; each tick then calls
    the extension's solver object directly (``update_data_vec``, ``solve``, ``info``,
    ``solution``), which is what ``OSQP.update`` and ``OSQP.solve`` wrap: the wrappers
    cost about 50 us per tick in Python (clipping, caching for derivatives, copying the
    info into a namespace), half the budget of a solve (``synthesize bench mpc``).
    """

    def __init__(self, params: MpcParams, *, settings: OsqpSettings | None = None):
        data = self._setup(params)
        self.settings = OsqpSettings() if settings is None else settings
        _check_settings(self.settings)
        self._offset = data.offset
        self._lower0, self._upper0 = data.lower, data.upper
        self._lower, self._upper = data.lower.copy(), data.upper.copy()
        self._rate_rows(self._lower0, self._upper0, params.horizon, data)  # after u_k
        self._shift = np.empty_like(data.lower)
        self._problem = osqp.OSQP()
        self._problem.setup(
            data.hessian,
            data.linear,
            data.constraints,
            data.lower,
            data.upper,
            verbose=False,
            warm_starting=True,
            **self.settings.to_dict(),
        )
        self._native = self._problem._solver
        n_h = params.horizon
        # Cold start: z = 0 with the s >= 0 rows (last N, unit entries) carrying the slack
        # cost, -y_s = q_s, so an unconstrained state is solved in one iteration.
        self._y_cold = np.zeros(data.lower.size)
        self._y_cold[4 * n_h :] = -data.linear[n_h:]
        self.reset()
        self._native.solve()  # OSQP counts the setup time against time_limit on this one
        self.reset()

    def reset(self) -> None:
        """Forget the warm start: the next solve starts cold (z = 0, slack-row duals only)."""
        self._native.warm_start(np.zeros(self._z.size), self._y_cold)

    def _solve_qp(self, xu):
        np.matmul(self._offset, xu, out=self._shift)
        np.subtract(self._lower0, self._shift, out=self._lower)
        np.subtract(self._upper0, self._shift, out=self._upper)
        native = self._native
        native.update_data_vec(None, self._lower, self._upper)
        native.solve()
        info = native.info
        if info.status_val != osqp.SolverStatus.OSQP_SOLVED:
            return None, info.status, info.iter, info.status_val in _OUT_OF_BUDGET
        return native.solution.x, info.status, info.iter, False
