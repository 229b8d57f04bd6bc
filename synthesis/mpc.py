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
* :func:`jax_solve`: a fixed-iteration ADMM on the same condensed problem, pure and
  vmappable over states and over problem data (:class:`JaxQp`), for the closed-loop jax
  simulation; failures are values (primal and dual residuals are returned).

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

import synthesis  # noqa: F401  (enables float64 in jax)
from runtime.control.mpc import MpcParams, check_limits, constraint_rows, hessian_scale
from runtime.errors import ConfigError
from synthesis.linearize import P_BAR, STATE_SCALE

DT = 0.02  # s, outer loop period (50 Hz, paper Sec. V-B)
TAU_P = 0.02  # s, time constant of the desired pressure dynamics (paper eq. (9), Sec. V)
DEFAULT_HORIZON = 25  # steps, 0.5 s at 50 Hz
DEFAULT_SLACK_LINEAR = 1e4  # cost per unit of alpha / pi beyond the bound
DEFAULT_SLACK_QUADRATIC = 1e4  # cost per squared unit of alpha / pi beyond the bound
MAPPINGS = ("eq15", "bias")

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
    mapping: str, *, p0: float, p_src: float, p_m: float | None = None, p_bar: float = P_BAR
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


def _weight(key: str, value: Any, n: int, *, definite: bool) -> np.ndarray:
    kind = "positive definite" if definite else "positive semidefinite"
    try:
        mat = np.atleast_2d(np.asarray(value, dtype=float))
    except (TypeError, ValueError):
        raise ConfigError(key, f"expected a {n}x{n} {kind} matrix, got {value!r}") from None
    mat = _array(key, mat, (n, n))
    if not np.allclose(mat, mat.T, rtol=1e-12, atol=0.0):
        raise ConfigError(key, f"must be symmetric, got {mat.tolist()}")
    eig_min = float(np.linalg.eigvalsh(mat).min())
    tol = 1e-12 * max(1.0, float(np.abs(mat).max()))
    if (definite and eig_min <= tol) or (not definite and eig_min < -tol):
        raise ConfigError(
            key, f"must be {kind}; smallest eigenvalue {eig_min:.3g} of {mat.tolist()}"
        )
    return mat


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

    Returns:
        The validated :class:`~runtime.control.mpc.MpcParams`, with P from
        ``scipy.linalg.solve_discrete_are`` and K = (R + B' P B)^-1 B' P A.

    Raises:
        ConfigError: naming the offending field before anything is solved.
    """
    a_d, b_d = _model(a_d, b_d)
    n = a_d.shape[0]
    q, r = _weight("Q", Q, n, definite=False), _weight("R", R, 1, definite=True)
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
    p, k = _lqr(a_d, b_d, q, r)
    numbers = {name: float(v) for name, v in limits.items() if name != "horizon"}
    return MpcParams(A_d=a_d, B_d=b_d, Q=q, R=r, P=p, K=k, horizon=int(horizon), **numbers)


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

    Parameters ``x0`` (n,) and ``u_prev`` (scalar) make it DPP: re-solving with new values
    reuses the canonicalisation. An oracle for the runtime's condensed OSQP problem.
    """

    def __init__(self, params: MpcParams):
        n, n_h = params.A_d.shape[0], params.horizon
        self.x0 = cp.Parameter(n, name="x0")
        self.u_prev = cp.Parameter(name="u_prev")
        self.x = cp.Variable((n, n_h + 1), name="x")
        self.u = cp.Variable(n_h, name="u")
        self.s = cp.Variable(n_h, name="s")
        x, u, s = self.x, self.u, self.s
        r = params.R[0, 0]
        cost = cp.quad_form(x[:, n_h], params.P) + params.slack_linear * cp.sum(s)
        cost += params.slack_quadratic * cp.sum_squares(s)
        constraints = [x[:, 0] == self.x0, s >= 0]
        constraints += [params.u_min <= u, u <= params.u_max]
        constraints += [cp.abs(cp.diff(cp.hstack([self.u_prev, u]))) <= params.du_max]
        constraints += [cp.abs(x[0, 1:]) <= params.x1_max + s]
        for j in range(n_h):
            constraints.append(x[:, j + 1] == params.A_d @ x[:, j] + params.B_d[:, 0] * u[j])
            cost += cp.quad_form(x[:, j], params.Q) + r * cp.square(u[j])
        self.problem = cp.Problem(cp.Minimize(cost), constraints)

    def solve(self, x0, u_prev: float, *, solver: str = "CLARABEL", **options: Any) -> np.ndarray:
        """The optimal input sequence (N,) at state ``x0`` (n,) after input ``u_prev``.

        Raises:
            RuntimeError: when the solver does not report an optimal solution.
        """
        self.x0.value = np.asarray(x0, dtype=float)
        self.u_prev.value = float(u_prev)
        self.problem.solve(solver=solver, **options)
        if self.problem.status != cp.OPTIMAL:
            raise RuntimeError(f"cvxpy/{solver} returned status {self.problem.status!r}")
        return np.asarray(self.u.value)


# ------------------------------------------------------------------------- jax QP


class JaxQp(NamedTuple):
    """The condensed QP for :func:`jax_solve` (a pytree; stack leaves to batch designs).

    Cost h |v|^2 over v in R^N; rows w = g v + f @ [x_0, u_prev]: u_k (N), u_k - u_{k-1}
    (N), both boxed by [lower, upper]; x_{k+1,1} (N), penalised by w1 d + w2 d^2 with
    d = max(0, |w| - x1_max) (the soft bound with its slack minimised out).

    Attributes:
        g: (3N, N), f: (3N, n + 1), lower, upper: (2N,) bounds of the hard rows.
        k: (n,) pre-stabilising gain, u_0 = -k x_0 + v_0.
        x1_max, slack_linear, slack_quadratic: scalars.
        hessian: 2 h, the Hessian of 1/2 v' H v is hessian * I.
        rho: (3N,) ADMM penalties; kkt_inverse: (N, N) inverse of
            (2 h + sigma) I + g' diag(rho) g; sigma: scalar.
    """

    hessian: Any
    g: Any
    f: Any
    lower: Any
    upper: Any
    k: Any
    x1_max: Any
    slack_linear: Any
    slack_quadratic: Any
    rho: Any
    kkt_inverse: Any
    sigma: Any


class JaxQpState(NamedTuple):
    """ADMM iterate (v (N,), w (3N,), y (3N,)): pass it back in to warm start."""

    v: Any
    w: Any
    y: Any


class JaxQpResult(NamedTuple):
    """u0 (scalar), the final iterate, and its primal and dual residuals (inf-norm)."""

    u0: Any
    state: JaxQpState
    primal_residual: Any
    dual_residual: Any


JAX_RHO = 1.0  # ADMM penalty relative to the Hessian (per row: / |g_i|^2)
JAX_SIGMA = 1e-6  # ADMM proximal term, relative to the Hessian
JAX_ALPHA = 1.6  # ADMM over-relaxation (as OSQP)


def jax_qp(params: MpcParams, *, rho: float = JAX_RHO) -> JaxQp:
    """The :class:`JaxQp` of validated ``params`` (float64 jax arrays)."""
    n_h = params.horizon
    g, f = constraint_rows(params)
    ones = np.ones(n_h)
    h2 = 2.0 * hessian_scale(params)
    rho_rows = rho * h2 / np.sum(g**2, axis=1)
    sigma = JAX_SIGMA * h2
    kkt = (h2 + sigma) * np.eye(n_h) + g.T @ (rho_rows[:, None] * g)
    arrays = JaxQp(
        hessian=h2,
        g=g,
        f=f,
        lower=np.concatenate([params.u_min * ones, -params.du_max * ones]),
        upper=np.concatenate([params.u_max * ones, params.du_max * ones]),
        k=params.K[0],
        x1_max=params.x1_max,
        slack_linear=params.slack_linear,
        slack_quadratic=params.slack_quadratic,
        rho=rho_rows,
        kkt_inverse=np.linalg.inv(kkt),
        sigma=sigma,
    )
    return JaxQp(*(jnp.asarray(leaf, dtype=jnp.float64) for leaf in arrays))


def _soft_prox(p, bound, rho, w1, w2):
    """argmin_t w1 d(t) + w2 d(t)^2 + rho/2 (t - p)^2, d(t) = max(0, |t| - bound)."""
    excess = jnp.abs(p) - bound
    d = jnp.maximum(0.0, (rho * excess - w1) / (rho + 2.0 * w2))
    return jnp.where(excess > 0.0, jnp.sign(p) * (bound + d), p)


def jax_initial_state(qp: JaxQp) -> JaxQpState:
    """The cold-start iterate (zeros)."""
    n_rows, n_h = qp.g.shape
    return JaxQpState(v=jnp.zeros(n_h), w=jnp.zeros(n_rows), y=jnp.zeros(n_rows))


def jax_solve(qp: JaxQp, x0, u_prev, *, iterations: int = 200, init: JaxQpState | None = None):
    """Fixed-iteration ADMM (OSQP's iteration, fixed rho) on the condensed MPC QP.

    Pure and jittable; vmap over ``x0``/``u_prev`` and over a stacked ``qp``. ``u_prev``
    is clipped to [u_min, u_max] as in the runtime.

    Args:
        qp: :func:`jax_qp`. x0: (n,) state. u_prev: scalar, input applied last tick.
        iterations: number of ADMM iterations (static).
        init: warm start (e.g. the previous tick's ``result.state``); zeros if None.

    Returns:
        :class:`JaxQpResult`; judge convergence by its residuals (failures are values).
    """
    n_h = qp.g.shape[1]
    u_prev = jnp.clip(u_prev, qp.lower[0], qp.upper[0])
    offset = qp.f @ jnp.concatenate([x0, jnp.reshape(u_prev, (1,))])
    lower, upper = qp.lower - offset[: 2 * n_h], qp.upper - offset[: 2 * n_h]
    soft_offset = offset[2 * n_h :]
    rho_soft = qp.rho[2 * n_h :]
    state = jax_initial_state(qp) if init is None else init

    def project(p):
        hard = jnp.clip(p[: 2 * n_h], lower, upper)
        soft = _soft_prox(
            p[2 * n_h :] + soft_offset, qp.x1_max, rho_soft, qp.slack_linear, qp.slack_quadratic
        )
        return jnp.concatenate([hard, soft - soft_offset])

    def step(carry, _):
        v, w, y = carry
        v_tilde = qp.kkt_inverse @ (qp.sigma * v + qp.g.T @ (qp.rho * w - y))
        w_tilde = qp.g @ v_tilde
        v_next = JAX_ALPHA * v_tilde + (1.0 - JAX_ALPHA) * v
        w_relaxed = JAX_ALPHA * w_tilde + (1.0 - JAX_ALPHA) * w
        w_next = project(w_relaxed + y / qp.rho)
        y_next = y + qp.rho * (w_relaxed - w_next)
        return JaxQpState(v_next, w_next, y_next), None

    state, _ = jax.lax.scan(step, state, None, length=iterations)
    primal = jnp.max(jnp.abs(qp.g @ state.v - state.w))
    dual = jnp.max(jnp.abs(qp.hessian * state.v + qp.g.T @ state.y))
    u0 = -qp.k @ x0 + state.v[0]
    return JaxQpResult(u0=u0, state=state, primal_residual=primal, dual_residual=dual)
