"""LQG designs for the outer (arm + pendulum) loop, with python-control.

All designs work in the paper's normalised coordinates (Sec. III-C): x = (alpha, alpha',
beta, beta') / (pi, 10 pi, pi, 10 pi), u = Delta p_des / p_bar, y = (alpha, beta) / pi
[, Delta p / p_bar]. The weights and noise intensities are the paper's (Sec. V-B):
Q = diag(20, 0.5, 100, 0.5), R = 10, V = diag(1, 1e4, 1, 1e4) (process noise, G = I),
W = diag(1, 1), read as continuous-time cost weights and noise intensities.

Designs (registry :data:`LQG_DESIGNS`, entry point :func:`design`):

``lqg-paper-continuous``
    ``control.lqr`` / ``control.lqe`` on the continuous model: the design the paper's
    printed poles (-22.1 +- 27.5i) belong to.
``lqg-paper``
    The digital implementation at ``rate`` (50 Hz): ``control.dlqr`` on the zero-order-hold
    model with the cost scaled by dt (Q dt, R dt) and a discrete steady-state Kalman filter
    (``control.dlqe`` with V dt and W / dt) used as a *current* estimator. Scaling Q and R
    both by dt leaves K unchanged (only the Riccati solution scales); it is the first-order
    sampling of the cost integral. The exact sampled cost (Van Loan, with its cross term)
    moves the fast poles by about 0.03 rad/s at 50 Hz (-21.83 +- 27.73i instead of
    -21.80 +- 27.70i), far below the accuracy of the model, so the simpler and more
    common first-order form is used. V dt and W / dt are the covariances of the sampled
    process noise (to first order in dt) and of a measurement averaged over one period.
    The exact sampled noise covariance (Van Loan) would differ noticeably because V22 and
    V44 are large (diag 2.0, 134, 2.8, 213 instead of 0.02, 200, 0.02, 200): it would move
    the s-equivalent estimator poles from -24.38 +- 18.78i, -20.28 +- 29.99i to
    -24.05 +- 19.15i, -20.07 +- 30.44i (the continuous filter's); V dt is kept as the
    conventional conversion, and the estimator stays about as fast as the regulator.
``lqg-paper-tustin``
    The continuous observer-controller discretised with ``control.c2d(..., "tustin")``,
    kept to compare against the discrete design.
``lqg-aware``
    The pressure-aware LQG: the model augmented with the inner pressure loop as a
    first-order lag (tau_p, Sec. V) from Delta p_des to Delta p and the arm's transport
    delay (eq. (4), T = 6 ms) as a first-order Pade approximant; Delta p is measured (third
    output). A first-order Pade lags 14.7 deg at 43 rad/s against 14.8 deg for the exact
    delay, so it is accurate at crossover and keeps the model rational (a continuous
    design exists). :func:`inner_loop_plant` gives the exact sampled model (fractional
    delay) to check any law against.

Every design takes ``model="paper"`` (eq. (7) as printed) or ``"ours"`` (our linearisation
of the reference plant, :func:`synthesis.linearize.linearize`). Inputs are validated before
any solve; bad values raise :class:`~runtime.errors.ConfigError` naming the field.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import control
import numpy as np
import scipy.linalg

from runtime import paper
from runtime.control.lqg import LqgParams, StateSpaceControllerParams, lqg_as_state_space
from runtime.errors import ConfigError
from runtime.physics.params import reference_params
from synthesis.config import weight_matrix
from synthesis.linearize import linearize, paper_model

MODELS = ("paper", "ours")
Y_SCALE_ANGLES = np.array(paper.Y_SCALE_ANGLES)  # rad per normalised unit (Sec. III-C)


@dataclass(frozen=True)
class DesignResult:
    """What a design returns (normalised units; poles sorted with ``np.sort_complex``).

    Attributes:
        name: registry name of the design.
        model: ``"paper"`` or ``"ours"``.
        dt: outer-loop period [s]; ``None`` for the continuous design.
        law: parameters of the runtime law (``None`` for the continuous design).
        plant: continuous model the design starts from (augmented where applicable).
        plant_discrete: sampled model the law is designed for (``None`` if continuous).
        K: (m, n) state-feedback gain (of the continuous design for continuous / Tustin).
        L: (n, p) estimator gain: continuous ``lqe`` gain, or the current-estimator gain.
        poles_continuous: eig(A - B K_c) of the continuous LQR with the same weights on
            ``plant``: the paper's "closed loop poles" (Sec. V-B).
        poles_discrete: discrete state-feedback poles eig(A_d - B_d K); for Tustin, where no
            separation holds, all eigenvalues of the loop with ``plant_discrete``.
        poles_s_equivalent: log(poles_discrete) / dt [1/s].
        estimator_poles: eig(A - L C) (continuous) or eig((I - L C) A_d) (discrete).
        closed_loop_radius: spectral radius of the law with ``plant_discrete`` (``None`` if
            continuous); < 1 means the sampled loop is stable.
    """

    name: str
    model: str
    dt: float | None
    law: LqgParams | StateSpaceControllerParams | None
    plant: control.StateSpace
    plant_discrete: control.StateSpace | None
    K: np.ndarray
    L: np.ndarray
    poles_continuous: np.ndarray
    poles_discrete: np.ndarray | None
    poles_s_equivalent: np.ndarray | None
    estimator_poles: np.ndarray
    closed_loop_radius: float | None


# ---------------------------------------------------------------------------- validation


def _finite(key: str, value: Any, *, lo: float, fix: str, open_lo: bool = False) -> float:
    """A finite scalar >= lo (> lo if ``open_lo``), else ConfigError naming key, value, fix."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ConfigError(key, f"expected a number, got {value!r}; {fix}")
    v = float(value)
    if not math.isfinite(v) or v < lo or (open_lo and v == lo):
        bound = f"> {lo:g}" if open_lo else f">= {lo:g}"
        raise ConfigError(key, f"must be finite and {bound}, got {v!r}; {fix}")
    return v


def check_rate(rate: Any) -> float:
    """Validate the outer-loop rate [Hz] and return its period dt [s].

    The outer loop runs every k-th tick of the 200 Hz pressure loop, so 200 / rate must be
    an integer (50 Hz is k = 4; 60 Hz is refused).
    """
    fix = "use 200 / k Hz for an integer k, e.g. 50, 40 or 100"
    r = _finite("rate", rate, lo=0.0, open_lo=True, fix=fix)
    ticks = paper.INNER_RATE_HZ / r
    if abs(ticks - round(ticks)) > 1e-9 * ticks:
        raise ConfigError(
            "rate", f"{r:g} Hz is not 200 Hz / integer (200 / {r:g} = {ticks:.4g}); {fix}"
        )
    return 1.0 / r


def _weights(Q: Any, R: Any, V: Any, W: Any) -> tuple[np.ndarray, ...]:
    """Validated 4-state weights: Q, V PSD (4x4), R PD (1x1), W PD (2x2); None -> paper."""
    pick = (paper.Q if Q is None else Q, paper.R if R is None else R)
    noise = (paper.V if V is None else V, paper.W if W is None else W)
    return (
        weight_matrix("Q", pick[0], 4, definite=False),
        weight_matrix("R", pick[1], 1, definite=True),
        weight_matrix("V", noise[0], 4, definite=False),
        weight_matrix("W", noise[1], 2, definite=True),
    )


def _check_model(model: Any) -> str:
    if model not in MODELS:
        raise ConfigError("model", f"got {model!r}; choose one of {list(MODELS)}")
    return model


def _u_max(u_max: Any) -> np.ndarray:
    """Input limit in units of p_bar, > 0; inf (no limit) is allowed, NaN is not."""
    is_number = isinstance(u_max, int | float | np.floating) and not isinstance(u_max, bool)
    if not is_number or math.isnan(u_max) or u_max <= 0:
        raise ConfigError(
            "u_max", f"got {u_max!r}; give the input limit in units of p_bar (e.g. 3.0), or inf"
        )
    return np.array([float(u_max)])


# ---------------------------------------------------------------------------- models


def base_model(model: str) -> control.StateSpace:
    """Continuous arm + pendulum model, 4 states, input u, outputs (alpha, beta) normalised."""
    return paper_model() if model == "paper" else linearize(reference_params())


def inner_loop_model(base: control.StateSpace, *, tau_p: float, delay: float) -> control.StateSpace:
    """Continuous model with the inner pressure loop and a Pade(1) transport delay.

    States (x1..x4, p, w): p = Delta p / p_bar with p' = (u - p) / tau_p [tau_p in s]; the
    arm is driven by q = 2 w - p ~ p(t - delay), with w' = (2 / delay)(p - w), i.e.
    q / p = (1 - s delay / 2) / (1 + s delay / 2). Without delay w is omitted (5 states).
    Outputs (alpha, beta, p). Input u = Delta p_des / p_bar.
    """
    a, b, c = base.A, base.B, base.C
    n = a.shape[0]
    lag = np.zeros((1, n + 1))
    lag[0, n] = -1.0 / tau_p
    if delay == 0.0:
        big_a = np.vstack([np.hstack([a, b]), lag])
    else:
        rate = 2.0 / delay
        arm = np.hstack([a, -b, 2.0 * b])
        pade = np.zeros((1, n + 2))
        pade[0, n], pade[0, n + 1] = rate, -rate
        big_a = np.vstack([arm, np.hstack([lag, [[0.0]]]), pade])
    k = big_a.shape[0]
    big_b = np.zeros((k, 1))
    big_b[n, 0] = 1.0 / tau_p
    big_c = np.zeros((3, k))
    big_c[:2, :n] = c
    big_c[2, n] = 1.0
    return control.ss(big_a, big_b, big_c, np.zeros((3, 1)))


def inner_loop_plant(
    base: control.StateSpace, *, tau_p: float, delay: float, dt: float
) -> control.StateSpace:
    """Exact sampled model (ZOH at dt) of the base plant behind a first-order inner loop
    (tau_p [s]) and an exact transport delay 0 <= delay < dt [s] between Delta p and the arm.

    States (x1..x4, q, u_prev): q[k] = Delta p(k dt - delay) / p_bar drives the arm and
    u_prev is the previous input (the fractional delay spills it into the next period).
    Outputs (alpha, beta, p) with the undelayed pressure
    p[k] = exp(-delay / tau_p) q[k] + (1 - exp(-delay / tau_p)) u_prev[k].
    """
    _finite("tau_p", tau_p, lo=0.0, open_lo=True, fix="give the time constant in s")
    if not 0.0 <= delay < dt:
        raise ConfigError("delay", f"must lie in [0, dt = {dt:g}) s, got {delay!r}")
    a, b, c = base.A, base.B, base.C
    n = a.shape[0]
    f = np.block([[a, b], [np.zeros((1, n)), np.array([[-1.0 / tau_p]])]])
    g = np.zeros((n + 1, 1))
    g[n, 0] = 1.0 / tau_p
    phi_late, gam_late = _zoh(f, g, dt - delay)  # u[k] acts over (k dt + delay, (k+1) dt)
    phi_early, gam_early = _zoh(f, g, delay)  # u[k-1] still acts over (k dt, k dt + delay)
    k = n + 2
    big_a = np.zeros((k, k))
    big_a[: n + 1, : n + 1] = phi_late @ phi_early
    big_a[: n + 1, n + 1 :] = phi_late @ gam_early
    big_b = np.zeros((k, 1))
    big_b[: n + 1] = gam_late
    big_b[n + 1, 0] = 1.0
    decay = math.exp(-delay / tau_p)
    big_c = np.zeros((3, k))
    big_c[:2, :n] = c
    big_c[2, n], big_c[2, n + 1] = decay, 1.0 - decay
    return control.ss(big_a, big_b, big_c, np.zeros((3, 1)), dt)


def _zoh(a: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(exp(A h), int_0^h exp(A s) ds B) via one matrix exponential."""
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = a, b
    e = scipy.linalg.expm(block * h)
    return e[:n, :n], e[:n, n:]


def with_computation_delay(sys_d: control.StateSpace) -> control.StateSpace:
    """The sampled model with a one-sample computation delay: u computed at tick k acts
    from tick k+1. The applied input becomes the last state; the new input feeds it."""
    n, m = sys_d.B.shape
    a = np.block([[sys_d.A, sys_d.B], [np.zeros((m, n + m))]])
    b = np.vstack([np.zeros((n, m)), np.eye(m)])
    c = np.hstack([sys_d.C, np.zeros((sys_d.C.shape[0], m))])
    return control.ss(a, b, c, np.zeros((c.shape[0], m)), sys_d.dt)


def closed_loop_matrix(
    plant_d: control.StateSpace, controller: StateSpaceControllerParams | LqgParams
) -> np.ndarray:
    """Transition matrix of a strictly proper sampled plant in feedback with a law.

    The law reads the plant's first p outputs (p = the law's measurement count), so a
    two-output law runs on a plant that also measures Delta p. State (x_plant, x_law).
    """
    ctrl = lqg_as_state_space(controller) if isinstance(controller, LqgParams) else controller
    p = ctrl.B.shape[1]
    c = plant_d.C[:p]
    a, b = plant_d.A, plant_d.B
    return np.block([[a + b @ ctrl.D @ c, b @ ctrl.C], [ctrl.B @ c, ctrl.A]])


def spectral_radius(matrix: np.ndarray) -> float:
    """max |eig(matrix)|."""
    return float(np.max(np.abs(np.linalg.eigvals(matrix))))


def s_equivalent(poles_z: np.ndarray, dt: float) -> np.ndarray:
    """log(z) / dt [1/s]; a pole at z = 0 maps to -inf."""
    with np.errstate(divide="ignore"):
        return np.log(poles_z.astype(complex)) / dt


# ---------------------------------------------------------------------------- designs


def current_estimator_gain(sys_d: control.StateSpace, v_d: np.ndarray, w_d: np.ndarray):
    """Steady-state current-estimator gain L = P C^T (C P C^T + W_d)^-1, (n, p).

    P is the a-priori covariance from ``control.dlqe`` (process noise covariance v_d with
    G = I, measurement covariance w_d); dlqe's own predictor gain equals A_d L.
    """
    c = sys_d.C
    _, p, _ = control.dlqe(sys_d.A, np.eye(sys_d.A.shape[0]), c, v_d, w_d)
    return p @ c.T @ np.linalg.inv(c @ p @ c.T + w_d)


def _discrete_lqg(
    plant: control.StateSpace, q, r, v, w, *, dt: float, computation_delay: bool, u_max, y_scale
) -> tuple[LqgParams, control.StateSpace]:
    """Discrete LQG on the ZOH model of continuous ``plant`` (weights are continuous)."""
    sys_d = control.c2d(plant, dt, "zoh")
    q_d, v_d = q * dt, v * dt
    if computation_delay:
        sys_d = with_computation_delay(sys_d)
        q_d, v_d = scipy.linalg.block_diag(q_d, 0.0), scipy.linalg.block_diag(v_d, 0.0)
    k, _, _ = control.dlqr(sys_d.A, sys_d.B, q_d, r * dt)
    law = LqgParams(
        A_d=np.asarray(sys_d.A),
        B_d=np.asarray(sys_d.B),
        C=np.asarray(sys_d.C),
        K=np.asarray(k),
        L=current_estimator_gain(sys_d, v_d, w / dt),
        u_max=u_max,
        y_scale=y_scale,
        u_scale=np.array([paper.U_SCALE_PA]),
        dt=dt,
    )
    return law, sys_d


def _discrete_result(name, model, plant, law: LqgParams, sys_d, k_c) -> DesignResult:
    poles_d = np.sort_complex(np.linalg.eigvals(law.A_d - law.B_d @ law.K))
    estimator = np.eye(law.A_d.shape[0]) - law.L @ law.C
    return DesignResult(
        name=name,
        model=model,
        dt=law.dt,
        law=law,
        plant=plant,
        plant_discrete=sys_d,
        K=law.K,
        L=law.L,
        poles_continuous=np.sort_complex(np.linalg.eigvals(plant.A - plant.B @ k_c)),
        poles_discrete=poles_d,
        poles_s_equivalent=s_equivalent(poles_d, law.dt),
        estimator_poles=np.sort_complex(np.linalg.eigvals(estimator @ law.A_d)),
        closed_loop_radius=spectral_radius(closed_loop_matrix(sys_d, law)),
    )


def lqg_paper_continuous(*, model: str = "paper", Q=None, R=None, V=None, W=None) -> DesignResult:
    """Continuous LQR + Kalman filter (``lqr``, ``lqe``) on the continuous model."""
    model = _check_model(model)
    q, r, v, w = _weights(Q, R, V, W)
    plant = base_model(model)
    k, _, poles = control.lqr(plant.A, plant.B, q, r)
    gain, _, est = control.lqe(plant.A, np.eye(4), plant.C, v, w)
    return DesignResult(
        name="lqg-paper-continuous",
        model=model,
        dt=None,
        law=None,
        plant=plant,
        plant_discrete=None,
        K=np.asarray(k),
        L=np.asarray(gain),
        poles_continuous=np.sort_complex(poles),
        poles_discrete=None,
        poles_s_equivalent=None,
        estimator_poles=np.sort_complex(est),
        closed_loop_radius=None,
    )


def lqg_paper(
    *,
    model: str = "paper",
    rate: float = 50.0,
    computation_delay: bool = False,
    u_max: float = math.inf,
    Q=None,
    R=None,
    V=None,
    W=None,
) -> DesignResult:
    """Discrete LQG at ``rate`` [Hz] on the ZOH model, current estimator (the paper's law).

    ``computation_delay``: design for u computed at tick k and applied at tick k+1.
    ``u_max``: input saturation in units of p_bar (inf: none).
    """
    model, dt = _check_model(model), check_rate(rate)
    q, r, v, w = _weights(Q, R, V, W)
    limit, delayed = _u_max(u_max), _flag("computation_delay", computation_delay)
    plant = base_model(model)
    law, sys_d = _discrete_lqg(
        plant, q, r, v, w, dt=dt, computation_delay=delayed, u_max=limit, y_scale=Y_SCALE_ANGLES
    )
    k_c, _, _ = control.lqr(plant.A, plant.B, q, r)
    return _discrete_result("lqg-paper", model, plant, law, sys_d, k_c)


def lqg_paper_tustin(
    *,
    model: str = "paper",
    rate: float = 50.0,
    u_max: float = math.inf,
    Q=None,
    R=None,
    V=None,
    W=None,
) -> DesignResult:
    """The continuous observer-controller, Tustin-discretised at ``rate`` [Hz]."""
    model, dt = _check_model(model), check_rate(rate)
    limit = _u_max(u_max)
    cont = lqg_paper_continuous(model=model, Q=Q, R=R, V=V, W=W)
    a, b, c = cont.plant.A, cont.plant.B, cont.plant.C
    k, gain = cont.K, cont.L
    ctrl_c = control.ss(a - b @ k - gain @ c, gain, -k, np.zeros((1, 2)))
    ctrl_d = control.c2d(ctrl_c, dt, "tustin")
    law = StateSpaceControllerParams(
        A=np.asarray(ctrl_d.A),
        B=np.asarray(ctrl_d.B),
        C=np.asarray(ctrl_d.C),
        D=np.asarray(ctrl_d.D),
        u_max=limit,
        y_scale=Y_SCALE_ANGLES,
        u_scale=np.array([paper.U_SCALE_PA]),
        dt=dt,
    )
    sys_d = control.c2d(cont.plant, dt, "zoh")
    loop = closed_loop_matrix(sys_d, law)
    poles_d = np.sort_complex(np.linalg.eigvals(loop))
    return DesignResult(
        name="lqg-paper-tustin",
        model=model,
        dt=dt,
        law=law,
        plant=cont.plant,
        plant_discrete=sys_d,
        K=k,
        L=gain,
        poles_continuous=cont.poles_continuous,
        poles_discrete=poles_d,
        poles_s_equivalent=s_equivalent(poles_d, dt),
        estimator_poles=cont.estimator_poles,
        closed_loop_radius=spectral_radius(loop),
    )


def lqg_aware(
    *,
    model: str = "paper",
    rate: float = 50.0,
    tau_p: float = paper.TAU_P,
    delay: float = paper.TRANSPORT_DELAY,
    computation_delay: bool = False,
    q_p: float = 0.1,
    v_p: float = 1.0,
    w_p: float = 1.0,
    u_max: float = math.inf,
    Q=None,
    R=None,
    V=None,
    W=None,
) -> DesignResult:
    """Pressure-aware discrete LQG: the model with the inner loop (see :func:`inner_loop_model`).

    Args:
        tau_p: inner-loop time constant [s] (paper Sec. V: 1/50 s).
        delay: transport delay Delta p -> arm [s] (eq. (4): 6 ms), Pade(1); 0 for none.
        q_p: cost weight on the Delta p state (normalised), added to Q; 0 on the Pade state.
        v_p: process noise intensity on the Delta p state (inner-loop tracking errors).
        w_p: measurement noise intensity of Delta p (normalised, like W).
        Q, R, V, W: the 4-state weights (paper's by default), extended as above.
    """
    model, dt = _check_model(model), check_rate(rate)
    q, r, v, w = _weights(Q, R, V, W)
    tau = _finite("tau_p", tau_p, lo=0.0, open_lo=True, fix="give the time constant in s")
    lag = _finite("delay", delay, lo=0.0, fix="give the transport delay in s (0 for none)")
    nonneg = "give a number >= 0"
    extra = [
        _finite("q_p", q_p, lo=0.0, fix=nonneg),
        _finite("v_p", v_p, lo=0.0, fix=nonneg),
        _finite("w_p", w_p, lo=0.0, open_lo=True, fix="give a number > 0"),
    ]
    limit, delayed = _u_max(u_max), _flag("computation_delay", computation_delay)
    plant = inner_loop_model(base_model(model), tau_p=tau, delay=lag)
    pade = [0.0] if lag > 0.0 else []
    q_aug = scipy.linalg.block_diag(q, extra[0], *pade)
    v_aug = scipy.linalg.block_diag(v, extra[1], *pade)
    w_aug = scipy.linalg.block_diag(w, extra[2])
    y_scale = np.append(Y_SCALE_ANGLES, paper.U_SCALE_PA)
    law, sys_d = _discrete_lqg(
        plant, q_aug, r, v_aug, w_aug, dt=dt, computation_delay=delayed, u_max=limit,
        y_scale=y_scale,
    )  # fmt: skip
    k_c, _, _ = control.lqr(plant.A, plant.B, q_aug, r)
    return _discrete_result("lqg-aware", model, plant, law, sys_d, k_c)


def _flag(key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(key, f"expected true or false, got {value!r}")
    return value


LQG_DESIGNS: dict[str, Callable[..., DesignResult]] = {
    "lqg-paper-continuous": lqg_paper_continuous,
    "lqg-paper": lqg_paper,
    "lqg-paper-tustin": lqg_paper_tustin,
    "lqg-aware": lqg_aware,
}


def design(name: str, **options: Any) -> DesignResult:
    """Run the design ``name`` from :data:`LQG_DESIGNS` with keyword ``options``.

    Raises:
        ConfigError: unknown design or option (key ``controller`` or the option name), or
            any invalid option value; raised before any Riccati solve.
    """
    if name not in LQG_DESIGNS:
        raise ConfigError(
            "controller", f"unknown design {name!r}; choose one of {list(LQG_DESIGNS)}"
        )
    func = LQG_DESIGNS[name]
    allowed = list(inspect.signature(func).parameters)
    for key in options:
        if key not in allowed:
            raise ConfigError(key, f"is not an option of {name}; its options are {allowed}")
    return func(**options)
