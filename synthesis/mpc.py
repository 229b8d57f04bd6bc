"""Pressure-limited MPC: problem definition, design, cvxpy reference and a jax QP solver.

The problem is the one of :mod:`runtime.control.mpc` (read its docstring first): the
outer-loop LTI model x+ = A_d x + B_d u at 50 Hz in the paper's normalised units
(Sec. III-C), quadratic cost with the DARE terminal weight, input bounds from the pressure
range (eq. (15) or a bias mapping, :func:`input_bounds`), a rate limit on u and a soft
bound on alpha. Three faces solve it:

* :class:`CvxpyMpc`: the readable reference, written on states and inputs (not condensed),
  solved with CLARABEL (or any cvxpy solver); an oracle independent of the runtime's
  condensing and of OSQP.
* :class:`runtime.control.mpc.MpcSolver`: the runtime OSQP problem.
* :func:`jax_solve`: a Mehrotra interior-point method on the same condensed QP that
  iterates until its scaled residuals and gap meet the tolerances (``lax.while_loop``,
  capped), pure and vmappable over states and over problem data (:class:`JaxQp`), for the
  closed-loop jax simulation; failures are values (residuals and a converged flag).

:func:`design_mpc` validates every input before any solve and raises
:class:`~runtime.errors.ConfigError` naming the field, the value and what is allowed.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from runtime.control.lqg import steady_state
from runtime.control.mpc import (
    MpcParams,
    check_limits,
    check_slew,
    constraint_rows,
    hessian_scale,
    reference_gain,
    validate_mpc_params,
)
from runtime.control.pressure import MAPPINGS
from runtime.errors import ConfigError
from runtime.paper import U_SCALE_PA
from synthesis.config import weight_matrix
from synthesis.jaxsetup import require_float64
from synthesis.linearize import STATE_SCALE

DT = 0.02  # s, outer loop period (50 Hz, paper Sec. V-B)
TAU_P = 0.02  # s, time constant of the desired pressure dynamics (paper eq. (9), Sec. V)
DEFAULT_HORIZON = 25  # steps, 0.5 s at 50 Hz
DEFAULT_SLACK_LINEAR = 1e4  # cost per unit of alpha / pi beyond the bound
DEFAULT_SLACK_QUADRATIC = 1e4  # cost per squared unit of alpha / pi beyond the bound

# ------------------------------------------------------------------------------ models


def augment_pressure_loop(a, b, *, tau_p: float = TAU_P) -> tuple[np.ndarray, np.ndarray]:
    """Continuous model with the inner pressure loop as a first-order lag (paper eq. (9)).

    The new last state is the actual Delta p / p_bar, d/dt x_p = (u - x_p) / tau_p; the
    input u becomes the set point Delta p_des / p_bar.

    Args:
        a: (n, n), b: (n, 1) continuous model driven by the actual Delta p / p_bar.
        tau_p: time constant [s], > 0.

    Returns:
        (a, b) of shapes (n + 1, n + 1) and (n + 1, 1).
    """
    a, b = _model(a, b)
    tau_p = _positive("tau_p", tau_p, "give the pressure-loop time constant in s, e.g. 0.02")
    n = a.shape[0]
    a_aug = np.zeros((n + 1, n + 1))
    a_aug[:n, :n] = a
    a_aug[:n, n:] = b
    a_aug[n, n] = -1.0 / tau_p
    b_aug = np.zeros((n + 1, 1))
    b_aug[n, 0] = 1.0 / tau_p
    return a_aug, b_aug


def discretize(a, b, *, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold sampling of a continuous (a (n, n), b (n, 1)) with period dt [s]."""
    a, b = _model(a, b)
    dt = _positive("dt", dt, "give the outer-loop period in s, e.g. 0.02")
    n = a.shape[0]
    block = np.zeros((n + 1, n + 1))
    block[:n, :n] = a
    block[:n, n:] = b
    phi = scipy.linalg.expm(block * dt)
    return phi[:n, :n], phi[:n, n:]


def mpc_model(a, b, *, dt: float = DT, pressure_loop: bool = False, tau_p: float = TAU_P):
    """The discrete MPC model from a continuous one (e.g. ``synthesis.linearize.PAPER_A/_B``).

    With ``pressure_loop`` the model is first augmented by :func:`augment_pressure_loop`.

    Returns:
        (A_d, B_d), shapes (n, n) and (n, 1) (n + 1 with the pressure loop).
    """
    if not isinstance(pressure_loop, bool):
        raise ConfigError("pressure_loop", f"must be true or false, got {pressure_loop!r}")
    if pressure_loop:
        a, b = augment_pressure_loop(a, b, tau_p=tau_p)
    return discretize(a, b, dt=dt)


# ------------------------------------------------------------------------ input bounds


def input_bounds(
    mapping: str, *, p0: float, p_src: float, p_m: float | None = None, p_bar: float = U_SCALE_PA
) -> tuple[float, float]:
    """Reachable range of u = Delta p / p_bar given how u maps to the two set points.

    ``"eq15"``: p_A,des = max(p0, p0 + p_bar u), p_B,des = max(p0, p0 - p_bar u)
    (paper eq. (15)); a set point cannot exceed the source, so |u| <= (p_src - p0) / p_bar.
    ``"bias"``: co-contraction about p_m, p_A,B = p_m +- p_bar u / 2; both set points must
    stay in [p0, p_src], so |u| <= 2 min(p_m - p0, p_src - p_m) / p_bar.

    Args:
        mapping: ``"eq15"`` or ``"bias"``.
        p0: ambient pressure [Pa, absolute]. p_src: source pressure [Pa, absolute] > p0.
        p_m: bias pressure [Pa, absolute], p0 < p_m < p_src (``"bias"`` only).
        p_bar: input normalisation [Pa] (paper Sec. III-C: 1e5).

    Returns:
        (u_min, u_max) = (-u_bound, u_bound).
    """
    if mapping not in MAPPINGS:
        raise ConfigError("mapping", f"got {mapping!r}; choose one of {list(MAPPINGS)}")
    p0 = _positive("p0", p0, "give the ambient pressure in Pa (absolute), e.g. 101325")
    p_src = _positive("p_src", p_src, "give the source pressure in Pa (absolute)")
    p_bar = _positive("p_bar", p_bar, "give the input normalisation in Pa, e.g. 1e5")
    if not p_src > p0:
        raise ConfigError("p_src", f"must exceed p0 = {p0!r} Pa, got {p_src!r} Pa")
    if mapping == "eq15":
        if p_m is not None:
            raise ConfigError("p_m", f"applies to the 'bias' mapping only, got {p_m!r}")
        bound = (p_src - p0) / p_bar
    else:
        p_m = _positive("p_m", p_m, "give the bias pressure in Pa (absolute)")
        if not p0 < p_m < p_src:
            raise ConfigError("p_m", f"must lie in ({p0!r}, {p_src!r}) Pa, got {p_m!r} Pa")
        bound = 2.0 * min(p_m - p0, p_src - p_m) / p_bar
    return -bound, bound


# ---------------------------------------------------------------------- validation


def _positive(key: str, value: Any, fix: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ConfigError(key, f"expected a number, got {value!r}; {fix}")
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(key, f"must be finite and > 0, got {value!r}; {fix}")
    return float(value)


def _array(key: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(key, f"expected a float array of shape {shape}, got {value!r}") from None
    if arr.shape != shape:
        raise ConfigError(key, f"expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(key, f"contains non-finite entries {arr.tolist()}; give finite numbers")
    return arr


def _model(a: Any, b: Any) -> tuple[np.ndarray, np.ndarray]:
    n = np.shape(a)[0] if np.ndim(a) == 2 else 0
    if n < 1:
        raise ConfigError("A", f"expected a square (n, n) matrix, got shape {np.shape(a)}")
    return _array("A", a, (n, n)), _array("B", b, (n, 1))


# -------------------------------------------------------------------------- design


def design_mpc(
    a_d,
    b_d,
    *,
    Q,
    R,
    u_min: float,
    u_max: float,
    du_max: float,
    alpha_max: float,
    horizon: int = DEFAULT_HORIZON,
    slack_linear: float = DEFAULT_SLACK_LINEAR,
    slack_quadratic: float = DEFAULT_SLACK_QUADRATIC,
    slew: str = "constant",
    slew_p_src: float | None = None,
) -> MpcParams:
    """Validate the MPC problem and add the DARE terminal weight and the LQR gain.

    Args:
        a_d: (n, n), b_d: (n, 1) discrete model (:func:`mpc_model`), normalised units.
        Q: (n, n) PSD state weight. R: (1, 1) or scalar, > 0.
        u_min, u_max: input range [Delta p / p_bar] (:func:`input_bounds`).
        du_max: largest change of u per outer tick [1 / tick], > 0.
        alpha_max: soft bound on |alpha| [rad], > 0 (applied to x_1 = alpha / pi).
        horizon: number of predicted inputs N >= 1.
        slack_linear, slack_quadratic: slack weights (see :class:`MpcParams`).
        slew: ``"constant"`` (|u_k - u_{k-1}| <= du_max) or ``"flow"`` (per-tick bounds
            from the valve flow, ``runtime.control.slew``); slew_p_src: the supply
            pressure the flow slew assumes [Pa, absolute] (``"flow"`` only).

    Returns:
        The validated :class:`~runtime.control.mpc.MpcParams`, with P from
        ``scipy.linalg.solve_discrete_are`` and K = (R + B' P B)^-1 B' P A.

    Raises:
        ConfigError: naming the offending field before anything is solved.
    """
    a_d, b_d = _model(a_d, b_d)
    n = a_d.shape[0]
    q, r = weight_matrix("Q", Q, n, definite=False), weight_matrix("R", R, 1, definite=True)
    alpha_max = _positive("alpha_max", alpha_max, "give the soft bound on |alpha| in rad")
    limits = {
        "horizon": horizon,
        "u_min": u_min,
        "u_max": u_max,
        "du_max": du_max,
        "x1_max": alpha_max / STATE_SCALE[0],
        "slack_linear": slack_linear,
        "slack_quadratic": slack_quadratic,
    }
    check_limits("mpc", **limits)
    p_src = math.nan if slew_p_src is None else slew_p_src
    check_slew("mpc", slew, p_src)
    p, k = _lqr(a_d, b_d, q, r)
    numbers = {name: float(v) for name, v in limits.items() if name != "horizon"}
    params = MpcParams(
        A_d=a_d, B_d=b_d, Q=q, R=r, P=p, K=k, horizon=int(horizon), **numbers, slew=slew,
        slew_p_src=float(p_src),
    )  # fmt: skip
    validate_mpc_params(params)  # the condensed-cost known answer, as the runtime loads it
    return params


def _lqr(a_d, b_d, q, r) -> tuple[np.ndarray, np.ndarray]:
    """DARE solution P and LQR gain K; ConfigError when no stabilising solution exists."""
    try:
        p = scipy.linalg.solve_discrete_are(a_d, b_d, q, r)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError("Q", f"no stabilising DARE solution for (A, B, Q, R): {exc}") from None
    k = np.linalg.solve(r + b_d.T @ p @ b_d, b_d.T @ p @ a_d)
    radius = float(np.max(np.abs(np.linalg.eigvals(a_d - b_d @ k))))
    if not radius < 1.0:
        raise ConfigError(
            "Q",
            f"the LQR closed loop is not stable (spectral radius {radius:.6g}); (A, B) must "
            "be stabilisable and (A, Q) detectable",
        )
    return p, k


# ------------------------------------------------------------------- cvxpy reference


class CvxpyMpc:
    """The MPC written plainly on states and inputs as a parameterised cvxpy Problem.

    Parameters ``x0`` (n,), ``u_prev``, ``ref`` and the rate bounds ``du_up``, ``du_down``
    (scalars) make it DPP: re-solving with new values reuses the canonicalisation. An
    oracle for the runtime's condensed problem.
    The reference r = alpha_ref / pi enters as written: the cost weighs the deviations from
    r (x_ss, u_ss), the model's steady state at x_1 = 1, and the bounds are on u and x_1.
    """

    def __init__(self, params: MpcParams):
        n, n_h = params.A_d.shape[0], params.horizon
        self.x0 = cp.Parameter(n, name="x0")
        self.u_prev = cp.Parameter(name="u_prev")
        self.ref = cp.Parameter(name="ref")
        self.du_up = cp.Parameter(nonneg=True, name="du_up")
        self.du_down = cp.Parameter(nonneg=True, name="du_down")
        self._du_max = params.du_max
        ss = steady_state(params.A_d, params.B_d, xp=np)
        x_r, u_r = self.ref * ss.x, self.ref * ss.u[0]
        self.x = cp.Variable((n, n_h + 1), name="x")
        self.u = cp.Variable(n_h, name="u")
        self.s = cp.Variable(n_h, name="s")
        x, u, s = self.x, self.u, self.s
        dx, du = cp.Variable((n, n_h + 1)), cp.Variable(n_h)  # deviations from the reference
        r = params.R[0, 0]
        cost = cp.quad_form(dx[:, n_h], params.P) + params.slack_linear * cp.sum(s)
        cost += params.slack_quadratic * cp.sum_squares(s)
        constraints = [x[:, 0] == self.x0, s >= 0]
        constraints += [params.u_min <= u, u <= params.u_max]
        rate = cp.diff(cp.hstack([self.u_prev, u]))
        constraints += [-self.du_down <= rate, rate <= self.du_up]
        constraints += [cp.abs(x[0, 1:]) <= params.x1_max + s]
        constraints += [du == u - u_r]
        for j in range(n_h + 1):
            constraints.append(dx[:, j] == x[:, j] - x_r)
        for j in range(n_h):
            constraints.append(x[:, j + 1] == params.A_d @ x[:, j] + params.B_d[:, 0] * u[j])
            cost += cp.quad_form(dx[:, j], params.Q) + r * cp.square(du[j])
        self.problem = cp.Problem(cp.Minimize(cost), constraints)

    def solve(
        self,
        x0,
        u_prev: float,
        *,
        ref: float = 0.0,
        slew: tuple[float, float] | None = None,
        solver: str = "CLARABEL",
        **options: Any,
    ) -> np.ndarray:
        """The optimal input sequence (N,) at state ``x0`` (n,) after input ``u_prev``,
        tracking ``ref`` = alpha_ref / pi, with the rate bounds ``slew`` = (du_up, du_down)
        (None: du_max both ways).

        Raises:
            RuntimeError: when the solver does not report an optimal solution.
        """
        self.x0.value = np.asarray(x0, dtype=float)
        self.u_prev.value = float(u_prev)
        self.ref.value = float(ref)
        self.du_up.value, self.du_down.value = (self._du_max,) * 2 if slew is None else slew
        self.problem.solve(solver=solver, **options)
        if self.problem.status != cp.OPTIMAL:
            raise RuntimeError(f"cvxpy/{solver} returned status {self.problem.status!r}")
        return np.asarray(self.u.value)


# ------------------------------------------------------------------------- jax QP


class JaxQp(NamedTuple):
    """The runtime's condensed QP in the structured form :func:`jax_solve` uses (a pytree).

    Over z = (v, s) in R^N x R^N: min h |v|^2 + sum(w1 s + w2 s^2) subject to, with
    w = g v + f @ [x_0, u_prev, r] (the rows of :func:`runtime.control.mpc.constraint_rows`;
    r = alpha_ref / pi the arm reference),
    lower <= w[:2N] <= upper (u_k and u_k - u_{k-1}), |w[2N:]| <= x1_max + s and s >= 0.
    Stack the leaves of several ``JaxQp`` (same N and n) to vmap over designs.

    Attributes:
        h: scalar Hessian scale R + B' P B. g: (3N, N). f: (3N, n + 2).
        lower, upper: (2N,). x1_max, slack_linear (w1), slack_quadratic (w2): scalars.
        k: (n,) pre-stabilising gain and ref_gain its feedforward (scalar),
            u_0 = -k x_0 + ref_gain r + v_0.
        u_min, u_max: scalars; u_prev is clipped to them, as in the runtime.
    """

    h: Any
    g: Any
    f: Any
    lower: Any
    upper: Any
    x1_max: Any
    slack_linear: Any
    slack_quadratic: Any
    k: Any
    u_min: Any
    u_max: Any
    ref_gain: Any


class JaxQpResult(NamedTuple):
    """Outcome of :func:`jax_solve` (failures are values, nothing raises).

    Attributes:
        u0: the first input [Delta p / p_bar]. v: (N,) input corrections. s: (N,) slacks
            of the alpha bound [alpha / pi]. lam: (7N,) multipliers (>= 0) of the
            rows of G z <= b, in the order of ``_Iterate``.
        converged: bool, ``kkt_error <= tolerance``.
        kkt_error: the scaled KKT error of the returned iterate (``_kkt_error``; the
            gap enters multiplied by JAX_TOLERANCE / JAX_GAP_TOLERANCE).
        iterations: int32, predictor-corrector steps taken (<= the cap).
    """

    u0: Any
    v: Any
    s: Any
    lam: Any
    converged: Any
    kkt_error: Any
    iterations: Any


JAX_ITERATIONS = 50  # cap on predictor-corrector steps; the loop stops at convergence
JAX_TOLERANCE = 1e-8  # scaled primal and dual residuals of a converged iterate (_kkt_error)
JAX_GAP_TOLERANCE = 1e-10  # its scaled duality gap t' lambda / (1 + |f|)
JAX_REFINEMENT = 1  # iterative-refinement passes on each Newton system
JAX_INITIAL_MULTIPLIER = 0.2  # initial multipliers, relative to slack_linear + 2 h
JAX_STEP_FRACTION = 0.99  # fraction of the step to the boundary of t, lambda > 0


def jax_qp(params: MpcParams) -> JaxQp:
    """The :class:`JaxQp` of validated ``params`` (float64 jax arrays)."""
    require_float64()
    g, f = constraint_rows(params)
    n_h = params.horizon
    ones = np.ones(n_h)
    arrays = JaxQp(
        h=hessian_scale(params),
        g=g,
        f=f,
        lower=np.concatenate([params.u_min * ones, -params.du_max * ones]),
        upper=np.concatenate([params.u_max * ones, params.du_max * ones]),
        x1_max=params.x1_max,
        slack_linear=params.slack_linear,
        slack_quadratic=params.slack_quadratic,
        k=params.K[0],
        u_min=params.u_min,
        u_max=params.u_max,
        ref_gain=reference_gain(params),
    )
    return JaxQp(*(jnp.asarray(leaf, dtype=jnp.float64) for leaf in arrays))


class _Iterate(NamedTuple):
    """Interior-point iterate. Inequalities (all as G z + t = b, t >= 0), in blocks:
    (1) w_h <= upper, (2) -w_h <= -lower, (3) w_x - s <= x1_max, (4) -w_x - s <= x1_max,
    (5) -s <= 0, where w_h = g[:2N] v + ..., w_x = g[2N:] v + ... ."""

    v: Any  # (N,)
    s: Any  # (N,)
    t: Any  # (7N,) slacks of the inequalities, > 0
    lam: Any  # (7N,) multipliers, > 0


def _g_times(qp: JaxQp, v, s):
    """G z for z = (v, s) (see :class:`_Iterate`), shape (7N,)."""
    n_h = s.shape[0]
    w = qp.g @ v
    w_h, w_x = w[: 2 * n_h], w[2 * n_h :]
    return jnp.concatenate([w_h, -w_h, w_x - s, -w_x - s, -s])


def _gt_times(qp: JaxQp, y):
    """G' y, returned as the (v, s) parts."""
    n_h = qp.g.shape[1]
    y1, y2 = y[: 2 * n_h], y[2 * n_h : 4 * n_h]
    y3, y4, y5 = y[4 * n_h : 5 * n_h], y[5 * n_h : 6 * n_h], y[6 * n_h :]
    return qp.g.T @ jnp.concatenate([y1 - y2, y3 - y4]), -y3 - y4 - y5


def _bounds(qp: JaxQp, x0, u_prev, ref, slew=None):
    """Right-hand side b (7N,) of G z <= b at (x0, u_prev, ref); ``slew`` = (du_up,
    du_down) replaces the rate rows' bounds +-du_max (None keeps them)."""
    n_h = qp.g.shape[1]
    offset = qp.f @ jnp.concatenate([x0, jnp.reshape(u_prev, (1,)), jnp.reshape(ref, (1,))])
    o_h, o_x = offset[: 2 * n_h], offset[2 * n_h :]
    bound = jnp.full(n_h, qp.x1_max)
    lower, upper = qp.lower, qp.upper
    if slew is not None:
        lower = jnp.concatenate([qp.lower[:n_h], jnp.full(n_h, -slew[1])])
        upper = jnp.concatenate([qp.upper[:n_h], jnp.full(n_h, slew[0])])
    return jnp.concatenate([upper - o_h, o_h - lower, bound - o_x, bound + o_x, jnp.zeros(n_h)])


def _residuals(qp: JaxQp, it: _Iterate, b):
    """Dual residual (v and s parts), primal residual G z + t - b, complementarity t lam."""
    gt_v, gt_s = _gt_times(qp, it.lam)
    r_v = 2.0 * qp.h * it.v + gt_v
    r_s = 2.0 * qp.slack_quadratic * it.s + qp.slack_linear + gt_s
    r_p = _g_times(qp, it.v, it.s) + it.t - b
    return r_v, r_s, r_p, it.t * it.lam


def _kkt_error(qp: JaxQp, it: _Iterate, b):
    """Largest scaled KKT residual (dimensionless), as Clarabel and OSQP scale theirs.

    Primal: max|G z + t - b| / (1 + max(max|b|, max|G z|)). Dual, per block of z (v, s):
    max|r| / (1 + the largest term of the sum that forms it: H z, q, G' lambda). Gap:
    t' lambda / (1 + |f(z)|), f(z) = h |v|^2 + w1 sum(s) + w2 |s|^2 (the QP's objective
    less the constant x0' P x0), weighted by JAX_TOLERANCE / JAX_GAP_TOLERANCE, so that
    error <= JAX_TOLERANCE means residuals <= JAX_TOLERANCE and gap <= JAX_GAP_TOLERANCE.
    """
    r_v, r_s, r_p, comp = _residuals(qp, it, b)
    gt_v, gt_s = _gt_times(qp, it.lam)
    amax = lambda a: jnp.max(jnp.abs(a))  # noqa: E731
    primal = amax(r_p) / (1.0 + jnp.maximum(amax(b), amax(_g_times(qp, it.v, it.s))))
    dual_v = amax(r_v) / (1.0 + jnp.maximum(amax(2.0 * qp.h * it.v), amax(gt_v)))
    s_scale = jnp.maximum(
        jnp.maximum(amax(2.0 * qp.slack_quadratic * it.s), qp.slack_linear), amax(gt_s)
    )
    dual_s = amax(r_s) / (1.0 + s_scale)
    objective = (
        qp.h * it.v @ it.v + qp.slack_linear * jnp.sum(it.s) + qp.slack_quadratic * it.s @ it.s
    )
    gap = jnp.sum(comp) / (1.0 + jnp.abs(objective))
    return jnp.max(jnp.stack([primal, dual_v, dual_s, gap * (JAX_TOLERANCE / JAX_GAP_TOLERANCE)]))


def _step_to_boundary(value, delta):
    """Largest a in (0, 1] with value + a delta >= 0 (value > 0 elementwise)."""
    ratio = jnp.where(delta < 0.0, -value / jnp.where(delta < 0.0, delta, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio))


class _Normal(NamedTuple):
    """The normal matrix H + G' D G (D = lambda / t) with s eliminated (diagonal block).

    The Schur weight of an alpha row, d3 + d4 - (d4 - d3)^2 / m_s, is formed as
    ((d3 + d4) (2 w2 + d5) + 4 d3 d4) / m_s: all terms positive, no cancellation when
    d3 or d4 grows to 1e15 and more near the solution.
    """

    chol: Any  # Cholesky factor of the Schur complement on v, (N, N)
    coupling: Any  # (N,) d4 - d3: the (s, w_x) coupling
    m_s: Any  # (N,) diagonal s block 2 w2 + d3 + d4 + d5


def _normal(qp: JaxQp, it: _Iterate) -> _Normal:
    n_h = qp.g.shape[1]
    d = it.lam / it.t
    d1, d2 = d[: 2 * n_h], d[2 * n_h : 4 * n_h]
    d3, d4, d5 = d[4 * n_h : 5 * n_h], d[5 * n_h : 6 * n_h], d[6 * n_h :]
    coupling = d4 - d3
    m_s = 2.0 * qp.slack_quadratic + d3 + d4 + d5
    weights = jnp.concatenate(
        [d1 + d2, ((d3 + d4) * (2.0 * qp.slack_quadratic + d5) + 4.0 * d3 * d4) / m_s]
    )
    schur = 2.0 * qp.h * jnp.eye(n_h) + jnp.einsum("ri,r,rj->ij", qp.g, weights, qp.g)
    return _Normal(jnp.linalg.cholesky(schur), coupling, m_s)


def _solve_normal(qp: JaxQp, normal: _Normal, rhs_v, rhs_s):
    """(dv, ds) with (H + G' D G) (dv, ds) = (rhs_v, rhs_s), s eliminated."""
    n_h = qp.g.shape[1]
    gx = qp.g[2 * n_h :]
    reduced = rhs_v - gx.T @ (normal.coupling * rhs_s / normal.m_s)
    dv = jax.scipy.linalg.cho_solve((normal.chol, True), reduced)
    ds = (rhs_s - normal.coupling * (gx @ dv)) / normal.m_s
    return dv, ds


def _newton(qp: JaxQp, it: _Iterate, normal: _Normal, r_v, r_s, gap_b, target):
    """Solve the linearised KKT system for (dv, ds, dt, dlam).

    The system, unreduced in (dz, dlam) with W = t / lam (no division by t):
    H dz + G' dlam = -r_d and G dz - W dlam = rhs_p, where rhs_p = b - G z - target / lam
    (target: sigma mu - dt_aff dlam_aff, 0 for the predictor). It is solved through the
    normal equations (H + G' D G) dz = -r_d + G' D rhs_p, dlam = D (G dz - rhs_p), then
    refined on the unreduced residual.
    """
    rhs_p = gap_b - target / it.lam
    w = it.t / it.lam
    d = it.lam / it.t

    def solve(e_v, e_s, e_p):
        gt_v, gt_s = _gt_times(qp, d * e_p)
        dv, ds = _solve_normal(qp, normal, e_v + gt_v, e_s + gt_s)
        return dv, ds, d * (_g_times(qp, dv, ds) - e_p)

    dv, ds, dlam = solve(-r_v, -r_s, rhs_p)
    for _ in range(JAX_REFINEMENT):
        gt_v, gt_s = _gt_times(qp, dlam)
        e_v = -r_v - 2.0 * qp.h * dv - gt_v
        e_s = -r_s - 2.0 * qp.slack_quadratic * ds - gt_s
        e_p = rhs_p - _g_times(qp, dv, ds) + w * dlam
        cv, cs, cl = solve(e_v, e_s, e_p)
        dv, ds, dlam = dv + cv, ds + cs, dlam + cl
    dt = (target - it.t * dlam) / it.lam - it.t
    return dv, ds, dt, dlam


def _ipm_step(qp: JaxQp, it: _Iterate, b) -> _Iterate:
    """One Mehrotra predictor-corrector step."""
    r_v, r_s, r_p, comp = _residuals(qp, it, b)
    gap_b = b - _g_times(qp, it.v, it.s)
    mu = jnp.mean(comp)
    normal = _normal(qp, it)
    _, _, dt_a, dlam_a = _newton(qp, it, normal, r_v, r_s, gap_b, jnp.zeros_like(b))
    a_aff = jnp.minimum(_step_to_boundary(it.t, dt_a), _step_to_boundary(it.lam, dlam_a))
    mu_aff = jnp.mean((it.t + a_aff * dt_a) * (it.lam + a_aff * dlam_a))
    target = (mu_aff / mu) ** 3 * mu - dt_a * dlam_a
    dv, ds, dt, dlam = _newton(qp, it, normal, r_v, r_s, gap_b, target)
    step = JAX_STEP_FRACTION * jnp.minimum(
        _step_to_boundary(it.t, dt), _step_to_boundary(it.lam, dlam)
    )
    return _Iterate(it.v + step * dv, it.s + step * ds, it.t + step * dt, it.lam + step * dlam)


def _where(condition, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(condition, x, y), a, b)


class _Loop(NamedTuple):
    """Carry of the iteration: steps taken, current and best iterates and their errors."""

    steps: Any
    it: _Iterate
    error: Any
    best: _Iterate
    best_error: Any
    done: Any  # converged, or the last update was not finite


def jax_solve(
    qp: JaxQp,
    x0,
    u_prev,
    ref=0.0,
    slew=None,
    *,
    iterations: int = JAX_ITERATIONS,
    tolerance: float = JAX_TOLERANCE,
) -> JaxQpResult:
    """Solve the MPC QP at (x0 (n,), u_prev, ref[, slew]): interior point until converged,
    capped.

    A primal-dual interior-point method (Mehrotra predictor-corrector, infeasible start;
    the slacks s are eliminated, so each step factors one (N, N) matrix, and each Newton
    system gets JAX_REFINEMENT passes of iterative refinement on its unreduced residual,
    which keeps the dual residual at 1e-11 where the normal equations alone stall near
    1e-8). It stops at ``kkt_error <= tolerance`` (:func:`_kkt_error`), after ``iterations``
    steps, or before a step that is not finite, and returns the iterate with the smallest
    error. Pure, jittable, vmappable over states and over a stacked ``qp``; under ``vmap``
    the loop runs until the slowest element stops (the others are held). Reverse-mode
    differentiation through it is not supported (``lax.while_loop``); forward mode is.

    Args:
        qp: :func:`jax_qp`. x0: (n,) state, normalised. u_prev: scalar, the input applied
            last tick [Delta p / p_bar], clipped to [u_min, u_max] as in the runtime.
            ref: the arm reference alpha_ref / pi (0: the regulator).
            slew: None (the rate bounds +-du_max of ``qp``) or this tick's (du_up, du_down)
            >= 0, -du_down <= u_k - u_{k-1} <= du_up (``runtime.control.slew``).
        iterations: cap on the steps (static); measured: median 10, worst 21 over 20,000
            states of eleven designs.
        tolerance: the stopping threshold of ``kkt_error`` (0 runs to the cap, e.g. to
            measure how far below the tolerance the residuals can go).

    Returns:
        :class:`JaxQpResult`.
    """
    u_prev = jnp.clip(u_prev, qp.u_min, qp.u_max)
    b = _bounds(qp, x0, u_prev, ref, slew)
    n_h = qp.g.shape[1]
    lam0 = JAX_INITIAL_MULTIPLIER * (qp.slack_linear + 2.0 * qp.h)
    start = _Iterate(
        v=jnp.zeros(n_h), s=jnp.zeros(n_h), t=jnp.maximum(b, 1.0), lam=jnp.full(b.shape, lam0)
    )
    error0 = _kkt_error(qp, start, b)
    init = _Loop(jnp.int32(0), start, error0, start, error0, error0 <= tolerance)

    def advance(loop: _Loop) -> _Loop:
        new = _ipm_step(qp, loop.it, b)
        finite = jnp.all(jnp.array([jnp.all(jnp.isfinite(leaf)) for leaf in new]))
        error = jnp.where(finite, _kkt_error(qp, new, b), loop.error)
        it = _where(finite, new, loop.it)
        better = error < loop.best_error
        return _Loop(
            steps=loop.steps + finite.astype(jnp.int32),
            it=it,
            error=error,
            best=_where(better, it, loop.best),
            best_error=jnp.minimum(error, loop.best_error),
            done=(error <= tolerance) | ~finite,
        )

    def running(loop: _Loop):
        return ~loop.done & (loop.steps < iterations)

    out = jax.lax.while_loop(running, advance, init)
    return JaxQpResult(
        u0=-qp.k @ x0 + qp.ref_gain * ref + out.best.v[0],
        v=out.best.v,
        s=out.best.s,
        lam=out.best.lam,
        converged=out.best_error <= tolerance,
        kkt_error=out.best_error,
        iterations=out.steps,
    )
