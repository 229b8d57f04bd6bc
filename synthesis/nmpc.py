"""Nonlinear MPC of the arm + pendulum (casadi): model, real-time iteration, C code generation.

The model, in the normalised coordinates of the pressure-aware LQG (``synthesis.lqg``,
Sec. III-C), x = (alpha / pi, alpha' / (10 pi), beta / pi, beta' / (10 pi), p, w), u =
Delta p_des / p_bar (p_bar = 1e5 Pa):

* the pressure loop as a first-order lag, p' = (u - p) / tau_p (eq. (9), tau_p = 1/50 s);
* the transport delay as a first-order Pade approximant, w' = (2 / T)(p - w), the arm
  driven by q = 2 w - p ~ p(t - T) (eq. (4)). Pade rather than a state augmentation over
  the outer sample because the NMPC starts from the LQG's estimate, whose last state *is*
  this Pade state (``synthesis.lqg.inner_loop_model``, same T): no mapping, and the
  16 ms delay the LQG accounts for is not a multiple of the 20 ms sample;
* the arm eq. (5), alpha'' = omega0^2 (k p_bar q - alpha) - 2 delta omega0 alpha';
* the pendulum eq. (6), unlinearised: J2 beta'' = L1 l2 m2 cos(beta) alpha''
  + 1/2 J2 sin(2 beta) alpha'^2 + g l2 m2 sin(beta) - d2 beta' (Table I values from the
  plant file).

Direct multiple shooting over N outer samples (dt = 1/50 s, Sec. V-B), each integrated by
``rk4_steps`` RK4 steps. The cost is sum_k x_k' Q x_k + R u_k^2 + x_N' P x_N + the slack
cost w1 s + w2 s^2 of the soft bound |alpha| <= alpha_max + s; P is ``terminal_weight``
times the DARE solution of the linearisation at upright (sampled by the same RK4), so that
with no active constraint and small states the NMPC is the LQR. The hard constraints are
u_min <= u_k <= u_max and |u_k - u_{k-1}| <= du_max (u_{-1}: the input applied last tick).

The per-tick solver is a real-time iteration: ``sqp_iterations`` Gauss-Newton SQP steps
(1 = RTI) from the shifted previous plan; on a cold start (first tick, or after a
failure) the runtime calls it ``startup_iterations`` times
(``runtime.control.nmpc.nmpc_step``). Each step linearises the shooting gaps, condenses
the QP onto (delta u, s) (2N variables, 3N rows; the states follow from the linear
recursion with the gaps closed) and solves it with casadi's ``daqp`` plugin (dual active
set, exact on its final active set). The step is a casadi Function that code-generates,
QP solver included (DAQP is linked statically from casadi's ``libdaqpstat.a``); IPOPT
cannot be code generated and serves as the converged reference (:func:`ipopt_reference`).
"""

from __future__ import annotations

import hashlib
import math
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg

from runtime import paper
from runtime.control.mpc import check_limits
from runtime.control.nmpc import NmpcParams
from runtime.errors import ConfigError
from runtime.physics.params import PlantParams
from synthesis.config import weight_matrix
from synthesis.linearize import STATE_SCALE

NX = 6  # (x1..x4, p, w), the pressure-aware LQG's states
SYMBOL = "nmpc_tick"  # the generated per-tick function
DEFAULT_HORIZON = 20  # 0.4 s at 50 Hz
DEFAULT_DELAY = 0.016  # s, synthesis.candidates.AWARE_DELAY: eq. (4) T, capture, compute
CASADI_DIR = Path(ca.__file__).parent


@dataclass(frozen=True)
class NmpcConfig:
    """The NMPC problem (normalised units unless stated).

    Attributes:
        Q: (6, 6) PSD stage state weight; R: (1, 1) > 0 stage input weight (per sample).
        horizon: N >= 1 shooting intervals. dt: outer period [s], a multiple of
            ``inner_dt``. inner_dt: pressure-loop period [s] (200 Hz, Sec. IV-A).
        rk4_steps: RK4 steps per interval (>= 1). tau_p: pressure-loop lag [s] (eq. (9)).
        delay: Pade delay T [s] (> 0), as in the LQG whose estimate the NMPC starts from.
        u_min, u_max: input range; du_max: slew per sample (> 0).
        alpha_max: soft bound on |alpha| [rad]; slack_linear, slack_quadratic: w1 > 0, w2 >= 0.
        terminal_weight: factor (>= 0) on the LQR's DARE solution P as terminal cost.
        sqp_iterations: Gauss-Newton SQP steps per tick (1: real-time iteration).
        startup_iterations: calls of the tick on a cold start (the first tick, the one
            after a failure), each from the previous plan: the globalisation of the RTI's
            start (runtime.control.nmpc.nmpc_step).
    """

    Q: np.ndarray
    R: np.ndarray
    u_min: float
    u_max: float
    du_max: float
    alpha_max: float = math.radians(50.0)
    horizon: int = DEFAULT_HORIZON
    dt: float = 1.0 / paper.OUTER_RATE_HZ
    inner_dt: float = 1.0 / paper.INNER_RATE_HZ
    rk4_steps: int = 4
    tau_p: float = paper.TAU_P
    delay: float = DEFAULT_DELAY
    slack_linear: float = 1e4
    slack_quadratic: float = 1e4
    terminal_weight: float = 1.0
    sqp_iterations: int = 1
    startup_iterations: int = 3

    def __post_init__(self):
        validate_config(self)


def _number(key: str, value: Any, *, lo: float, open_lo: bool, fix: str) -> float:
    ok = isinstance(value, int | float | np.floating | np.integer) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and (value > lo if open_lo else value >= lo)):
        rel = ">" if open_lo else ">="
        raise ConfigError(
            f"nmpc.{key}", f"must be a finite number {rel} {lo:g}, got {value!r}; {fix}"
        )
    return float(value)


def _count(key: str, value: Any, hi: int, fix: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 1 <= value <= hi:
        raise ConfigError(f"nmpc.{key}", f"must be an integer in [1, {hi}], got {value!r}; {fix}")
    return int(value)


def validate_config(c: NmpcConfig) -> None:
    """Check every field before anything is built or solved.

    Raises:
        ConfigError: ``nmpc.<field>``, the value and the fix (PSD weights, horizon >= 1,
            dt a multiple of the pressure loop's period, a feasible constraint set, ...).
    """
    weight_matrix("nmpc.Q", c.Q, NX, definite=False)
    weight_matrix("nmpc.R", c.R, 1, definite=True)
    _count("horizon", c.horizon, 500, "give the number of shooting intervals, e.g. 20")
    _count("rk4_steps", c.rk4_steps, 100, "give RK4 steps per interval, e.g. 4")
    _count("sqp_iterations", c.sqp_iterations, 50, "1 is the real-time iteration")
    _count("startup_iterations", c.startup_iterations, 10, "e.g. 3 (each one tick's cost)")
    inner = _number("inner_dt", c.inner_dt, lo=0, open_lo=True, fix="the 200 Hz loop: 0.005 s")
    dt = _number("dt", c.dt, lo=0, open_lo=True, fix="the outer period in s, e.g. 0.02")
    ratio = dt / inner
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ConfigError(
            "nmpc.dt",
            f"{dt!r} s is not a multiple of the pressure loop's period {inner!r} s; give e.g. "
            f"{max(round(ratio), 1) * inner:g} s",
        )
    _number("tau_p", c.tau_p, lo=0, open_lo=True, fix="the pressure-loop lag in s, e.g. 0.02")
    _number("delay", c.delay, lo=0, open_lo=True, fix="the Pade delay in s, e.g. 0.016")
    _number("terminal_weight", c.terminal_weight, lo=0, open_lo=False, fix="1 is the LQR's P")
    alpha = _number("alpha_max", c.alpha_max, lo=0, open_lo=True, fix="a bound in rad")
    check_limits(
        "nmpc", horizon=c.horizon, u_min=c.u_min, u_max=c.u_max, du_max=c.du_max,
        x1_max=alpha / STATE_SCALE[0], slack_linear=c.slack_linear,
        slack_quadratic=c.slack_quadratic,
    )  # fmt: skip
    if not c.u_min <= 0.0 <= c.u_max:
        raise ConfigError(
            "nmpc.u_min", f"[{c.u_min!r}, {c.u_max!r}] must contain 0, the upright trim input"
        )


# ----------------------------------------------------------------------------- model


def continuous_rhs(plant: PlantParams, c: NmpcConfig, x, u):
    """dx/dt of the normalised 6-state model (module docstring), casadi SX/MX or numbers.

    Args:
        x: (6,) normalised state; u: scalar input Delta p_des / p_bar.
    Returns:
        (6,) casadi column of the time derivative [1/s].
    """
    arm, pd = plant.arm, plant.pendulum
    s = STATE_SCALE
    alpha, alpha_rate, beta, beta_rate = (x[i] * s[i] for i in range(4))
    p, w = x[4], x[5]
    q = 2.0 * w - p  # Pade(1): q ~ p(t - T)
    alpha_acc = arm.omega0**2 * (arm.k * paper.U_SCALE_PA * q - alpha) - (
        2.0 * arm.delta * arm.omega0 * alpha_rate
    )  # eq. (5)
    beta_acc = (
        pd.L1 * pd.l2 * pd.m2 * ca.cos(beta) * alpha_acc
        + 0.5 * pd.J2 * ca.sin(2.0 * beta) * alpha_rate**2
        + pd.g * pd.l2 * pd.m2 * ca.sin(beta)
        - pd.d2 * beta_rate
    ) / pd.J2  # eq. (6)
    return ca.vertcat(
        alpha_rate / s[0],
        alpha_acc / s[1],
        beta_rate / s[2],
        beta_acc / s[3],
        (u - p) / c.tau_p,
        (2.0 / c.delay) * (p - w),
    )


def step_function(plant: PlantParams, c: NmpcConfig) -> ca.Function:
    """F(x (6,), u) -> x after dt: ``rk4_steps`` RK4 steps of :func:`continuous_rhs`."""
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u")
    h = c.dt / c.rk4_steps
    xk = x
    for _ in range(c.rk4_steps):
        k1 = continuous_rhs(plant, c, xk, u)
        k2 = continuous_rhs(plant, c, xk + h / 2 * k1, u)
        k3 = continuous_rhs(plant, c, xk + h / 2 * k2, u)
        k4 = continuous_rhs(plant, c, xk + h * k3, u)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [x, u], [xk], ["x", "u"], ["x_next"])


def linearization(plant: PlantParams, c: NmpcConfig) -> tuple[np.ndarray, np.ndarray]:
    """(A_d (6, 6), B_d (6, 1)): the Jacobians of the RK4 step map at the upright trim."""
    f = step_function(plant, c)
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u")
    jac = ca.Function("J", [x, u], [ca.jacobian(f(x, u), x), ca.jacobian(f(x, u), u)])
    a, b = jac(np.zeros(NX), 0.0)
    return np.asarray(a), np.asarray(b)


def terminal_lqr(plant: PlantParams, c: NmpcConfig) -> tuple[np.ndarray, np.ndarray]:
    """(P (6, 6), K (1, 6)): DARE solution and LQR gain of the linearisation with (Q, R).

    Raises:
        ConfigError: ``nmpc.Q`` when no stabilising solution exists.
    """
    a, b = linearization(plant, c)
    q, r = np.asarray(c.Q, float), np.asarray(c.R, float)
    try:
        p = scipy.linalg.solve_discrete_are(a, b, q, r)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError("nmpc.Q", f"no stabilising DARE solution: {exc}") from None
    k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
    if not np.max(np.abs(np.linalg.eigvals(a - b @ k))) < 1.0:
        raise ConfigError("nmpc.Q", "the LQR closed loop of the linearisation is not stable")
    return p, k


# ------------------------------------------------------------------- the per-tick step


@dataclass
class Nmpc:
    """The built NMPC: its casadi tick function and the data the runtime needs.

    ``tick(x0 (6,), u_prev, X (6 (N+1),), U (N,)) -> (X+, U+, S (N,), u0)``: ``X``, ``U``
    the warm start (states column-stacked node by node), the outputs the new plan, the
    slacks of the alpha bound and the first input.
    """

    config: NmpcConfig
    plant: PlantParams
    P: np.ndarray
    K: np.ndarray
    tick: ca.Function
    step: ca.Function = field(repr=False)

    def solve(self, x0, u_prev: float, x_guess, u_guess):
        """One tick in Python (casadi): returns (X+ (6 (N+1),), U+ (N,), S (N,), u0)."""
        out = self.tick(np.asarray(x0, float), float(u_prev), x_guess, u_guess)
        return tuple(np.asarray(o).ravel() for o in out[:3]) + (float(out[3]),)


def _condensed(plant: PlantParams, c: NmpcConfig, p_term: np.ndarray, x0, u_prev, xg, ug):
    """The Gauss-Newton QP at the guess (X ``xg``, U ``ug``) condensed onto (du, s), as MX.

    Returns:
        (qp, xbar, phi, gam): ``qp`` the conic's arguments (h, g, a, lba, uba, lbx, ubx);
        per node k the guess ``xbar[k]`` and the affine map dx_k = phi_k + gam_k du.
    """
    n_h, nx = c.horizon, NX
    f = step_function(plant, c)
    xs, us = ca.SX.sym("x", nx), ca.SX.sym("u")
    fj = ca.Function(
        "Fj", [xs, us], [f(xs, us), ca.jacobian(f(xs, us), xs), ca.jacobian(f(xs, us), us)]
    )
    # MX, with the node Jacobians as calls of one SX Function: the generated C loops over
    # nodes instead of expanding the condensing products into scalar code
    q, r = ca.DM(np.asarray(c.Q, float)), float(np.asarray(c.R)[0, 0])
    pt = ca.DM(c.terminal_weight * p_term)
    # condensed deltas: dx_k = phi_k + gam_k du (gam_k (nx, N)), dx_0 = x0 - xbar_0
    xbar = [xg[k * nx : (k + 1) * nx] for k in range(n_h + 1)]
    phi, gam = [x0 - xbar[0]], [ca.MX(nx, n_h)]
    eye, zero = ca.DM.eye(n_h), ca.DM(n_h, n_h)
    for k in range(n_h):
        fk, ak, bk = fj(xbar[k], ug[k])
        phi.append(ak @ phi[k] + fk - xbar[k + 1])  # the shooting gap closes here
        gam.append(ak @ gam[k] + bk @ eye[k, :])
    hess, grad = r * eye, r * ug
    for k in range(n_h + 1):
        w = q if k < n_h else pt
        hess += gam[k].T @ (w @ gam[k])
        grad += gam[k].T @ (w @ (xbar[k] + phi[k]))
    x1 = ca.vertcat(*[xbar[k][0] + phi[k][0] for k in range(1, n_h + 1)])
    g1 = ca.vertcat(*[gam[k][0, :] for k in range(1, n_h + 1)])
    diff = eye - ca.DM(np.eye(n_h, k=-1))
    slew = ug - ca.vertcat(u_prev, ug[:-1])
    x1_max = c.alpha_max / STATE_SCALE[0]
    inf = ca.inf * ca.DM.ones(n_h)
    qp = {
        "h": ca.blockcat([[hess, zero], [zero, 2 * c.slack_quadratic * eye]]),
        "g": ca.vertcat(grad, c.slack_linear * ca.DM.ones(n_h)),
        "a": ca.vertcat(ca.horzcat(diff, zero), ca.horzcat(g1, -eye), ca.horzcat(g1, eye)),
        "lba": ca.vertcat(-c.du_max - slew, -inf, -x1_max - x1),
        "uba": ca.vertcat(c.du_max - slew, x1_max - x1, inf),
        "lbx": ca.vertcat(c.u_min - ug, ca.DM.zeros(n_h)),
        "ubx": ca.vertcat(c.u_max - ug, inf),
    }
    return qp, xbar, phi, gam


def _symbols(n_h: int):
    """The tick's MX inputs: x0 (6,), u_prev, X (6 (N+1),), U (N,)."""
    return (
        ca.MX.sym("x0", NX), ca.MX.sym("u_prev"), ca.MX.sym("X", NX * (n_h + 1)),
        ca.MX.sym("U", n_h),
    )  # fmt: skip


def _sqp_step(plant: PlantParams, c: NmpcConfig, p_term: np.ndarray, qp: ca.Function):
    """One Gauss-Newton SQP step as an MX Function (x0, u_prev, X, U) -> (X+, U+, S)."""
    n_h = c.horizon
    x0, u_prev, xg, ug = _symbols(n_h)
    args, xbar, phi, gam = _condensed(plant, c, p_term, x0, u_prev, xg, ug)
    sol = qp(**args)
    du, slack = sol["x"][:n_h], sol["x"][n_h:]
    x_next = ca.vertcat(*[xbar[k] + phi[k] + gam[k] @ du for k in range(n_h + 1)])
    return ca.Function(
        "sqp_step", [x0, u_prev, xg, ug], [x_next, ug + du, slack],
        ["x0", "u_prev", "X", "U"], ["X_next", "U_next", "S"],
    )  # fmt: skip


def qp_data(nmpc: Nmpc) -> ca.Function:
    """The condensed QP the tick hands its QP plugin, unsolved: (x0, u_prev, X, U) ->
    (h (2N, 2N), g (2N,), a (3N, 2N), lba, uba (3N,), lbx, ubx (2N,)), for checking the
    plugin against a reference solver."""
    x0, u_prev, xg, ug = _symbols(nmpc.config.horizon)
    args = _condensed(nmpc.plant, nmpc.config, nmpc.P, x0, u_prev, xg, ug)[0]
    names = ["h", "g", "a", "lba", "uba", "lbx", "ubx"]
    return ca.Function(
        "qp_data", [x0, u_prev, xg, ug], [args[k] for k in names], ["x0", "u_prev", "X", "U"], names
    )


def qp_solver(c: NmpcConfig) -> ca.Function:
    """The condensed QP's casadi ``daqp`` solver (2N variables, 3N general rows)."""
    n_h = c.horizon
    h_sp = ca.Sparsity.dense(2 * n_h, 2 * n_h)
    a_sp = ca.Sparsity.dense(3 * n_h, 2 * n_h)
    return ca.conic("qp", "daqp", {"h": h_sp, "a": a_sp}, {"error_on_fail": False})


def build(plant: PlantParams, config: NmpcConfig) -> Nmpc:
    """Build the NMPC (terminal LQR, the SQP step, the per-tick Function)."""
    validate_config(config)
    p_term, k = terminal_lqr(plant, config)
    step = _sqp_step(plant, config, p_term, qp_solver(config))
    x0, u_prev, xg, ug = _symbols(config.horizon)
    xs, us, ss = xg, ug, None
    for _ in range(config.sqp_iterations):
        xs, us, ss = step(x0, u_prev, xs, us)
    tick = ca.Function(
        SYMBOL, [x0, u_prev, xg, ug], [xs, us, ss, us[0]],
        ["x0", "u_prev", "X", "U"], ["X_next", "U_next", "S", "u0"],
    )  # fmt: skip
    return Nmpc(config=config, plant=plant, P=p_term, K=k, tick=tick, step=step)


def ipopt_reference(nmpc: Nmpc, x0, u_prev: float, *, tol: float = 1e-12) -> np.ndarray:
    """The converged NMPC plan U (N,) by IPOPT on the uncondensed multiple-shooting NLP.

    Same model, cost and constraints as the tick; solved tight (``tol``) from a cold start.
    Not code-generable: a reference for the real-time iteration, not a runtime solver.

    Raises:
        RuntimeError: when IPOPT does not report success.
    """
    c, n_h = nmpc.config, nmpc.config.horizon
    f = step_function(nmpc.plant, c)
    opti = ca.Opti()
    x, u, s = opti.variable(NX, n_h + 1), opti.variable(n_h), opti.variable(n_h)
    q, r = np.asarray(c.Q, float), float(np.asarray(c.R)[0, 0])
    pt = c.terminal_weight * nmpc.P
    cost = ca.bilin(pt, x[:, n_h], x[:, n_h]) + c.slack_linear * ca.sum1(s)
    cost += c.slack_quadratic * ca.sumsqr(s)
    opti.subject_to(x[:, 0] == np.asarray(x0, float))
    u_before = ca.vertcat(min(max(float(u_prev), c.u_min), c.u_max), u[:-1])
    x1_max = c.alpha_max / STATE_SCALE[0]
    for k in range(n_h):
        cost += ca.bilin(q, x[:, k], x[:, k]) + r * u[k] ** 2
        opti.subject_to(x[:, k + 1] == f(x[:, k], u[k]))
        opti.subject_to(opti.bounded(-x1_max - s[k], x[0, k + 1], x1_max + s[k]))
    opti.subject_to(opti.bounded(c.u_min, u, c.u_max))
    opti.subject_to(opti.bounded(-c.du_max, u - u_before, c.du_max))
    opti.subject_to(s >= 0)
    opti.minimize(cost)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "tol": tol, "sb": "yes"})
    try:
        sol = opti.solve()
    except RuntimeError as exc:
        raise RuntimeError(f"IPOPT failed: {exc}") from None
    return np.asarray(sol.value(u)).ravel()


@dataclass(frozen=True)
class GeneratedLibrary:
    """The per-tick solver as C: ``source`` (text), ``library`` (the shared object's bytes),
    its SHA-256 (hex) and the exported symbol (:data:`SYMBOL`)."""

    source: str
    library: bytes
    sha256: str
    symbol: str = SYMBOL


def generate(nmpc: Nmpc) -> GeneratedLibrary:
    """Generate the tick Function as C (casadi ``CodeGenerator``, DAQP included) and compile
    it with the system gcc (-O2 -fPIC -shared, DAQP from casadi's static libdaqpstat.a).

    Raises:
        RuntimeError: when gcc fails (its stderr attached).
    """
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{SYMBOL}.c", {"with_header": False, "casadi_real": "double"})
        gen.add(nmpc.tick)
        gen.generate(f"{tmp}/")
        src = Path(tmp) / f"{SYMBOL}.c"
        lib = Path(tmp) / f"{SYMBOL}.so"
        cmd = [
            "gcc", "-O2", "-fPIC", "-shared", str(src), "-o", str(lib),
            f"-I{CASADI_DIR / 'include'}", str(CASADI_DIR / "libdaqpstat.a"), "-lm",
        ]  # fmt: skip
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"gcc failed ({done.returncode}): {done.stderr[-2000:]}")
        data = lib.read_bytes()
        return GeneratedLibrary(src.read_text(), data, hashlib.sha256(data).hexdigest())


def candidate_config(plant: PlantParams, law, candidate=None, **overrides: Any) -> NmpcConfig:
    """The NMPC with the linear MPC's data (``synthesis.candidates.mpc_params``): the
    candidate's Q, R (default: the paper's, Sec. V-B) extended to the 6 states and scaled by
    dt, its design tau_p, the +-3 bar eq. (15) range of ``candidates.U_MAX``, the
    valve-capacity slew ``candidates.du_max`` and a soft 50 deg bound on alpha;
    ``overrides`` replace any :class:`NmpcConfig` field."""
    from synthesis.candidates import AWARE_DELAY, U_MAX, du_max, extended_weights
    from synthesis.study import Candidate

    candidate = candidate or Candidate(name="nmpc", design="nmpc")
    q, r = extended_weights(candidate, NX)
    tau = candidate.design_tau_p if candidate.design_tau_p is not None else candidate.tau_p
    base = {
        "Q": q * law.dt, "R": r * law.dt, "u_min": -U_MAX, "u_max": U_MAX,
        "du_max": du_max(plant, law.dt), "dt": law.dt, "tau_p": tau, "delay": AWARE_DELAY,
    }  # fmt: skip
    return NmpcConfig(**{**base, **overrides})


_BUILT: dict = {}  # (candidate without its name, plant digest, overrides) -> built, code


def for_candidate(
    candidate, plant: PlantParams, law, **overrides: Any
) -> tuple[Nmpc, GeneratedLibrary]:
    """The candidate's NMPC (:func:`candidate_config` on the nominal ``plant``, with
    ``overrides`` of scalar fields such as ``horizon``) and its generated library, built
    once per process: the evaluation and the emitted artifact run the same bytes."""
    import dataclasses

    key = (
        dataclasses.replace(candidate, name="", group=""),
        plant.digest(),
        tuple(sorted(overrides.items())),
    )
    if key not in _BUILT:
        nmpc = build(plant, candidate_config(plant, law, candidate, **overrides))
        _BUILT[key] = (nmpc, generate(nmpc))
    return _BUILT[key]


def runtime_params(nmpc: Nmpc, *, time_limit: float = 2e-3) -> NmpcParams:
    """The :class:`runtime.control.nmpc.NmpcParams` of a built NMPC (``time_limit`` [s]:
    the 2 ms per-tick target of issue 14)."""
    c = nmpc.config
    return NmpcParams(
        NX, c.horizon, c.u_min, c.u_max, c.du_max, time_limit=time_limit,
        startup_iterations=c.startup_iterations,
    )  # fmt: skip
