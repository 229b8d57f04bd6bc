"""Closed-loop calibration from a balancing log through the differentiable jax plant.

The data are closed-loop: the logged controller (replayed from the artifact on the logged
measurements, ``balancing.replay``, which must reproduce every logged duty) balanced the
robot. The fit is the direct closed-loop method: within a window the jax plant
(``runtime.physics.plant``, resolved PWM) is driven by the duties the controller computed
from the measurements the robot gave, rather than by the controller fed with noise-free
simulated measurements: with the dead band, a duty a sensor-noise sample away from its
logged value opens a valve or not, so a simulated controller diverges from the log within
a few ticks and its loss is piecewise constant in the parameters (measured: rms residual
5 sigma after fitting the windows' starts at the true parameters). Multiple shooting: the
log is cut into consecutive windows of WINDOW ticks (after SKIP_S of start-up), each
started from the logged state: measured pressures and angles, the Delta-p history from the
logged pressures, plus seven per-window nuisance parameters (angle offsets and rates of
the arm and pendulum, the LuGre bristle state, the pressures' offsets from their noisy
first readings), so that the chaotic limit cycle never runs
long enough to ruin the gradient. Residuals: the simulated measurements (p_A, p_B, alpha
and beta through the capture latency) minus the logged ones, each over its sensor's noise
sigma. Whether the fitted plant with the artifact in the loop reproduces the limit cycle
(amplitude, frequency) is checked by the free-running closed loop (``validate``).

Fitted (THETA): the dead band line valve.a0, valve.a1; friction.Fc, Fs, sigma0, sigma1;
bladder V0; the arm's total delay T = arm.delay + sensors.mocap_latency and the latency
itself. The bristle damping sigma1 is fitted beside the stiffness sigma0 because the log
sees them nearly only together: with sigma1 held at the arm's estimate, sigma0 took up
that estimate's error (arm sigma1 +16 % and +39 % on two seeds, log sigma0 +18 % and +45 %,
intervals of 3-6 %); fitted jointly, neither is pinned by the log.
Both delays are fractional: the plant interpolates its Delta-p history linearly between
sub-steps and the capture between tick states, so the loss is piecewise smooth in them and
jax differentiates it (one-sided at whole sub-steps); no integer grid is needed. The
inner-loop lag is not a plant parameter here: it is the closed pressure loop's response,
set by C/V0, the dead band and tau_p (the artifact's), and is fitted through them.

Earlier sources' estimates enter as Gaussian priors (their 95 % intervals), so the result
is their posterior with the log; T gets the arm source's interval. The residuals (and the
priors as residuals) are minimised by a Gauss-Newton trust-region method (scipy
``least_squares``, TRF), the nuisances alone first, with the Jacobian in forward mode
(``jax.jvp`` vmapped over every coordinate in one call; the windows are independent, so
each nuisance column is one tangent for all windows). Chosen by measurement over
L-BFGS-B on ``jax.value_and_grad`` (README, "Calibration"): a lower loss in fewer
evaluations, ending on its tolerance rather than an iteration limit. The interval is the
Laplace (Gauss-Newton) covariance s^2 (J^T J)^-1 at the optimum, nuisances marginalised.
Identifiability: the Fisher matrix of the log alone on THETA (nuisances marginalised by
the Schur complement), in relative units; its eigenvalues and each parameter's relative
95 % half-width from the log alone. A parameter the log does not pin down (half-width
above UNPINNED of its value) is reported as such (``pinned``) and not estimated from the
log: its earlier estimate, or the prior, stands. arm.delay is pinned when T is; sigma0
and sigma1 only both at once (PINNED_TOGETHER).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.errors import ConfigError
from runtime.physics.params import PlantParams
from runtime.physics.plant import StepConfig
from runtime.units import BAR
from synthesis.calibrate.balancing import BalancingLog, read_balancing_log
from synthesis.calibrate.estimate import Estimate, gauss_newton_interval, t_quantile

WINDOW = 40  # ticks per shooting window (0.2 s at 200 Hz)
SKIP_S = 1.0  # start-up transient left out [s]
MAX_WINDOWS = 40  # windows used (evenly spread over the log)
SUBSTEPS = 5  # RK4 steps per tick in the fit
FIT_STEP = StepConfig.covering(SUBSTEPS, pwm="resolved")  # the dead band as switching delay
UNPINNED = 0.5  # relative 95 % half-width from the log alone above which it is not pinned
LSQ_OPTIONS = {"method": "trf", "x_scale": "jac", "ftol": 1e-12, "xtol": 1e-12, "gtol": 1e-10}
NUISANCE_EVALUATIONS = 100  # residual evaluations of the nuisance-only start
FIT_EVALUATIONS = 1000  # of the full fit: 23-65 on 17 of 20 seeds, 381-863 on the other 3 (README)
# Pinned only together: the log sees sigma0 nearly only with sigma1, and their earlier
# estimates (the arm multisine's one fit) share their error (within 10 points on 10 seeds),
# so one taken from the log with the other's estimate as an independent prior would count
# the arm's information twice (measured with the earlier L-BFGS-B fit: sigma1 pinned
# alone in 4 of 10 seeds, its interval covering the truth in 2 of those 4).
PINNED_TOGETHER = (("friction.sigma0", "friction.sigma1"),)
N_NUISANCE = 7  # per window: d_alpha, alpha_rate, d_beta, beta_rate, z, d_p_A, d_p_B
NUISANCE_SCALE = np.array([1e-3, 0.1, 1e-3, 0.1, 1e-4, 100.0, 100.0])  # rad, rad/s, rad, Pa
METHOD = (
    "multiple-shooting fit of the jax plant to the closed-loop log, driven by the logged "
    "controller's duties (jax.jvp, Gauss-Newton trust region; Laplace 95% interval, earlier "
    "sources as priors)"
)


@dataclass(frozen=True)
class Parameter:
    """One fitted coordinate: its name, unit scale (theta = SI value / scale) and bounds
    in theta."""

    name: str
    scale: float
    lo: float
    hi: float


THETA = (
    Parameter("valve.a0", 1e-2, 0.0, 30.0),
    Parameter("valve.a1", 1.0, 0.0, 200.0),
    Parameter("friction.Fc", 1e-3 * BAR, 0.1, 500.0),
    Parameter("friction.Fs", 1e-3 * BAR, 0.1, 500.0),
    Parameter("friction.sigma0", BAR, 0.5, 500.0),
    Parameter("friction.sigma1", 1e3, 0.5, 500.0),
    Parameter("bladder.V0", 1e-4, 0.05, 50.0),
    Parameter("T", 1e-3, 0.0, 10.0),  # arm.delay + sensors.mocap_latency
    Parameter("sensors.mocap_latency", 1e-3, 0.0, 5.0),
)
NAMES = tuple(p.name for p in THETA)


@dataclass(frozen=True)
class ClosedLoopCalibration:
    """The log source: file, log, window start ticks (W,), simulated and measured
    (W, WINDOW, 4) [p_A, p_B Pa; alpha, beta rad], theta (SI by name), the identifiability
    table, the estimates and the limit cycle of the log beside the free-running loop on
    the plant before and after this fit (``validate``)."""

    path: Path
    log: BalancingLog
    starts: np.ndarray
    simulated: np.ndarray
    measured: np.ndarray
    theta: dict[str, float]
    identifiability: dict
    estimates: tuple[Estimate, ...]
    validation: dict


def _si_values(plant: PlantParams) -> dict[str, float]:
    d = plant.as_dict()
    values = {p.name: d.get(p.name, math.nan) for p in THETA}
    values["T"] = d["arm.delay"] + d["sensors.mocap_latency"]
    return values


def _with_theta(plant: PlantParams, theta):
    """``plant`` with the THETA coordinates (traced) in place; no validation."""
    si = {p.name: theta[i] * p.scale for i, p in enumerate(THETA)}
    si["arm.delay"] = si.pop("T") - si["sensors.mocap_latency"]
    groups = {}
    for key, value in si.items():
        group, _, name = key.partition(".")
        groups.setdefault(group, {})[name] = value
    changed = {g: dataclasses.replace(getattr(plant, g), **kv) for g, kv in groups.items()}
    return dataclasses.replace(plant, **changed)


def _window_inputs(log: BalancingLog, starts: np.ndarray, config: StepConfig) -> dict:
    """Per window (leading axis W): measured pressures and angles at the start, the Delta-p
    history (newest first, one per sub-step back), the previous duties, the measured
    series (WINDOW, 4) and the logged duties (WINDOW, 4)."""
    import jax.numpy as jnp

    t_tick = np.arange(log.t.size) / config.tick_rate
    dp = log.p_a - log.p_b
    back = np.arange(config.history) * config.dt
    hist = np.stack([np.interp(t_tick[k] - back, t_tick, dp) for k in starts])
    rows = starts[:, None] + np.arange(WINDOW)
    measured = np.stack([log.p_a[rows], log.p_b[rows], log.alpha[rows], log.beta[rows]], axis=-1)
    return {
        "p0": jnp.asarray(np.stack([log.p_a[starts], log.p_b[starts]], axis=-1)),
        "angles": jnp.asarray(np.stack([log.alpha[starts], log.beta[starts]], axis=-1)),
        "history": jnp.asarray(hist),
        "duty_prev": jnp.asarray(log.duty[starts - 1]),
        "measured": jnp.asarray(measured),
        "duty": jnp.asarray(log.duty[rows]),
    }


def _rollout(plant, config: StepConfig, w, nuisance):
    """One window's simulated measurements (WINDOW, 4) from its inputs ``w`` and its
    nuisance (N_NUISANCE,) (in NUISANCE_SCALE units): the plant driven by the logged duties (the
    controller's, as the replay confirmed), measured as the sensors measure it."""
    import jax
    import jax.numpy as jnp

    from runtime.physics.plant import PlantState
    from synthesis.simulate import make_tick

    tick = make_tick(config)
    latency = jnp.clip(plant.sensors.mocap_latency * config.tick_rate, 0.0, 1.0)
    nu = nuisance * NUISANCE_SCALE
    alpha, beta = w["angles"][0] + nu[0], w["angles"][1] + nu[2]
    zero = jnp.zeros(())
    p_a, p_b = w["p0"][0] + nu[5], w["p0"][1] + nu[6]
    x0 = jnp.stack([p_a, p_b, alpha, nu[1], beta, nu[3], nu[4], zero, zero, zero])
    back = jnp.zeros(10).at[2].set(nu[1]).at[4].set(nu[3]) / config.tick_rate
    state0 = PlantState(x0, w["history"], w["duty_prev"])

    def one_tick(c, duty):
        ps, x_prev = c
        s = ps.x + latency * (x_prev - ps.x)  # the capture sees the state ``latency`` ago
        y = jnp.stack([ps.x[0], ps.x[1], s[2], s[4]])
        return (tick(plant, ps, duty), ps.x), y

    _, ys = jax.lax.scan(one_tick, (state0, x0 - back), w["duty"])
    return ys


@functools.cache
def _compiled():
    """(simulate, jacobian), jitted once per process.

    simulate(theta, nuisance (W, N_NUISANCE), plant, inputs) -> (W, WINDOW, 4);
    jacobian(theta, nuisance, plant, inputs) -> (d/d theta (P, W, WINDOW, 4), d/d nuisance
    (N_NUISANCE, W, WINDOW, 4)): forward mode (``jax.jvp``) along every coordinate at once
    (vmapped tangents), the derivative of the branch the fit follows (a central difference
    across a valve that opens at the dead band's edge would see the jump). A nuisance
    moves only its own window, so one tangent per nuisance coordinate serves all windows."""
    import jax
    import jax.numpy as jnp

    from synthesis.pytrees import register_pytrees

    register_pytrees()
    config = FIT_STEP

    def simulate(theta, nuisance, plant, inputs):
        p = _with_theta(plant, theta)
        return jax.vmap(lambda w, nu: _rollout(p, config, w, nu))(inputs, nuisance)

    def jacobian(theta, nuisance, plant, inputs):
        def along(d_theta, d_nuisance):
            def f(th, nu):
                return simulate(th, nu, plant, inputs)

            return jax.jvp(f, (theta, nuisance), (d_theta, d_nuisance))[1]

        zeros_t, zeros_n = jnp.zeros_like(theta), jnp.zeros_like(nuisance)
        d_t = jax.vmap(lambda e: along(e, zeros_n))(jnp.eye(theta.size))
        d_n = jax.vmap(lambda e: along(zeros_t, jnp.broadcast_to(e, nuisance.shape)))(
            jnp.eye(N_NUISANCE)
        )
        return d_t, d_n

    return jax.jit(simulate), jax.jit(jacobian)


def _priors(prior: PlantParams, earlier: dict[str, Estimate]) -> tuple[np.ndarray, np.ndarray]:
    """Prior mean and sd per THETA coordinate (theta units): an earlier estimate's 95 %
    interval where one exists, else the prior plant's value with an sd of 1e6 (flat)."""
    si = _si_values(prior)
    mean, sd = np.zeros(len(THETA)), np.full(len(THETA), 1e6)
    z = t_quantile(10**6)
    for i, p in enumerate(THETA):
        mean[i] = si[p.name] / p.scale
        key = "arm.delay" if p.name == "T" else p.name
        e = earlier.get(key)
        if e is None:
            continue
        offset = si["sensors.mocap_latency"] if p.name == "T" else 0.0
        mean[i] = (e.value + offset) / p.scale
        if e.ci is not None and e.ci[1] > e.ci[0]:
            sd[i] = 0.5 * (e.ci[1] - e.ci[0]) / z / p.scale
    return mean, sd


def _starts(log: BalancingLog) -> np.ndarray:
    first = round(SKIP_S * log.controller.inner_hz)
    n = (log.t.size - first) // WINDOW
    if n < 2:
        raise ConfigError(
            f"{log.path}:t",
            f"{log.t.size} ticks give {max(n, 0)} window(s) of {WINDOW} after {SKIP_S:g} s: "
            "data too short",
        )
    chosen = np.unique(np.linspace(0, n - 1, min(n, MAX_WINDOWS)).round().astype(int))
    return first + chosen * WINDOW


def _initial_nuisance(log: BalancingLog, starts: np.ndarray, latency: float) -> np.ndarray:
    """Rates from a centred 5-tick least-squares slope of the logged angles; angle offsets
    from the latency (the capture shows the state ``latency`` ago)."""
    rate = np.zeros((starts.size, 2))
    offsets = np.arange(-2, 3)
    for j, k in enumerate(starts):
        for c, series in enumerate((log.alpha, log.beta)):
            rate[j, c] = np.polyfit(offsets / log.controller.inner_hz, series[k + offsets], 1)[0]
    nu = np.zeros((starts.size, N_NUISANCE))
    nu[:, 0], nu[:, 1] = rate[:, 0] * latency, rate[:, 0]
    nu[:, 2], nu[:, 3] = rate[:, 1] * latency, rate[:, 1]
    return nu / NUISANCE_SCALE


def calibrate_log(
    path: Path, prior: PlantParams, earlier: dict[str, Estimate], artifact: Path | None
) -> ClosedLoopCalibration:
    """Fit THETA to the balancing log at ``path`` (recorded with ``artifact``).

    Raises:
        ConfigError: naming the file and the field (see ``balancing``), or a fit that did
            not converge.
    """
    import jax.numpy as jnp
    from scipy.optimize import least_squares

    from synthesis.jaxsetup import require_float64

    require_float64()
    log = read_balancing_log(path, artifact, prior)
    starts = _starts(log)
    base = prior.replace(**{k: e.value for k, e in earlier.items()})
    base = dataclasses.replace(base, provenance=())
    mean, sd = _priors(prior, earlier)
    theta0 = mean.copy()
    i_lat = NAMES.index("sensors.mocap_latency")
    nu0 = _initial_nuisance(log, starts, theta0[i_lat] * THETA[i_lat].scale)
    inputs = _window_inputs(log, starts, FIT_STEP)
    s = base.sensors
    sigmas = np.array([s.pressure_sigma] * 2 + [s.mocap_sigma] * 2)
    weights = (1.0 / sigmas).reshape(1, 1, 4)  # of the (W, WINDOW, 4) residuals
    simulate, jacobian = _compiled()
    measured = np.asarray(inputs["measured"])
    n_t = len(THETA)

    def split(v):
        return jnp.asarray(v[:n_t]), jnp.asarray(v[n_t:].reshape(nu0.shape))

    def residuals(v):
        sim = np.asarray(simulate(*split(v), base, inputs))
        return np.concatenate([((sim - measured) * weights).ravel(), (v[:n_t] - mean) / sd])

    def blocks(v):
        d_t, d_n = jacobian(*split(v), base, inputs)
        return _jacobian_blocks(np.asarray(d_t), np.asarray(d_n), weights)

    def dense(v):
        return _dense_jacobian(*blocks(v), sd)

    # Gauss-Newton trust region: the nuisances (the windows' starts) first, then everything
    lo = np.array([p.lo for p in THETA])
    hi = np.array([p.hi for p in THETA])
    theta0 = np.clip(theta0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    start = least_squares(
        lambda n: residuals(np.concatenate([theta0, n])),
        nu0.ravel(),
        jac=lambda n: dense(np.concatenate([theta0, n]))[:, n_t:],
        **LSQ_OPTIONS,
        max_nfev=NUISANCE_EVALUATIONS,
    )
    free = np.full(nu0.size, np.inf)
    sol = least_squares(
        residuals,
        np.concatenate([theta0, start.x]),
        jac=dense,
        bounds=(np.concatenate([lo, -free]), np.concatenate([hi, free])),
        **LSQ_OPTIONS,
        max_nfev=FIT_EVALUATIONS,
    )
    if not np.isfinite(sol.cost) or sol.status <= 0:  # 0: the evaluation limit reached
        raise ConfigError(
            f"{path}:alpha",
            f"the closed-loop fit did not converge in {FIT_EVALUATIONS} evaluations "
            f"({sol.message}); a longer or steadier balancing log may pin it",
        )
    theta = sol.x[:n_t]
    sim = np.asarray(simulate(*split(sol.x), base, inputs))
    r = (sim - measured) * weights
    jac_t, jac_n = blocks(sol.x)
    info = _information(r, jac_t, jac_n, sd, theta)
    info["optimizer"] = {  # how the fit ended (one at its evaluation limit is refused above)
        "method": "scipy least_squares (trf), nuisances first",
        "evaluations": int(start.nfev + sol.nfev),  # residual evaluations
        "converged": bool(sol.status > 0),
        "message": str(sol.message),
    }
    estimates = _estimates(path, theta, info)
    values = {p.name: float(theta[i] * p.scale) for i, p in enumerate(THETA)}
    fitted = base.replace(**{e.key: e.value for e in estimates})
    check = validate(log, {"before": base, "fitted": fitted})
    return ClosedLoopCalibration(path, log, starts, sim, measured, values, info, estimates, check)


def _jacobian_blocks(d_theta, d_nuisance, weights):
    """The weighted residuals' derivatives from ``_compiled``'s jacobian: (n_res, P) for
    THETA and (W, WINDOW*4, N_NUISANCE), each window's rows for its own nuisances."""
    w = d_theta.shape[1]
    jac_t = (d_theta * weights).reshape(d_theta.shape[0], -1).T
    jac_n = np.moveaxis((d_nuisance * weights).reshape(N_NUISANCE, w, -1), 0, -1)
    return jac_t, jac_n


def _dense_jacobian(jac_t, jac_n, prior_sd):
    """The least-squares Jacobian of [window residuals; prior residuals] in
    [theta, nuisances (window-major)]: (n_res + P, P + W N_NUISANCE), block diagonal in
    the nuisances."""
    w, m, k = jac_n.shape
    n_t = jac_t.shape[1]
    out = np.zeros((w * m + n_t, n_t + w * k))
    out[: w * m, :n_t] = jac_t
    for j in range(w):
        out[j * m : (j + 1) * m, n_t + j * k : n_t + (j + 1) * k] = jac_n[j]
    out[w * m :, :n_t] = np.diag(1.0 / prior_sd)
    return out


def _information(r, jac_t, jac_n, prior_sd, theta) -> dict:
    """The log's Fisher matrix on THETA with the nuisances marginalised (Schur complement),
    s^2 = RSS / (n - p); the posterior covariance (with the priors, theta units); from the
    log alone, in relative units (theta (P,) the estimate): the Fisher eigenvalues, each
    parameter's relative 95 % half-width and whether it is pinned (<= UNPINNED)."""
    w = jac_n.shape[0]
    n_t = jac_t.shape[1]
    jt = jac_t.reshape(w, WINDOW * 4, n_t)
    f_log = np.zeros((n_t, n_t))
    for j in range(w):  # block elimination of each window's nuisances
        a, b = jt[j], jac_n[j]
        fbb = b.T @ b + 1e-12 * np.eye(N_NUISANCE)
        f_log += a.T @ a - a.T @ b @ np.linalg.solve(fbb, b.T @ a)
    n = r.size
    dof = n - n_t - w * N_NUISANCE
    s2 = float(np.sum(r**2)) / dof
    f_post = f_log / s2 + np.diag(1.0 / prior_sd**2)
    scale = np.abs(theta) + 1e-12
    rel = f_log / s2 * np.outer(scale, scale)  # the log's Fisher in relative units
    half = t_quantile(dof) * np.sqrt(np.maximum(np.diag(np.linalg.pinv(rel)), 0.0))
    pinned = {n: bool(h <= UNPINNED) for n, h in zip(NAMES, half, strict=True)}
    for group in PINNED_TOGETHER:
        pinned |= dict.fromkeys(group, all(pinned[n] for n in group))
    return {
        "s2": s2,
        "dof": dof,
        "cov": np.linalg.inv(f_post),
        "relative_eigenvalues": np.linalg.eigvalsh(rel).tolist(),
        "log_alone_rel_halfwidth": dict(zip(NAMES, half.tolist(), strict=True)),
        "pinned": pinned,
    }


def _estimates(path: Path, theta: np.ndarray, info: dict) -> tuple[Estimate, ...]:
    """Estimates by plant key (SI) with Laplace intervals, for what the log pins."""
    cov = info["cov"]
    values = {p.name: theta[i] * p.scale for i, p in enumerate(THETA)}
    sds = {p.name: math.sqrt(cov[i, i]) * p.scale for i, p in enumerate(THETA)}
    source = f"identified from {path.name} by {METHOD}"
    out = []
    lat, lat_sd = values["sensors.mocap_latency"], sds["sensors.mocap_latency"]
    i_t, i_l = NAMES.index("T"), NAMES.index("sensors.mocap_latency")
    var_delay = (cov[i_t, i_t] + cov[i_l, i_l] - 2 * cov[i_t, i_l]) * THETA[i_t].scale ** 2
    keyed = {k: (v, sds[k]) for k, v in values.items() if k != "T"}
    keyed["arm.delay"] = (values["T"] - lat, math.sqrt(max(var_delay, 0.0)))
    keyed["sensors.mocap_latency"] = (lat, lat_sd)
    pinned = info["pinned"] | {"arm.delay": info["pinned"]["T"]}
    for key, (value, sd) in keyed.items():
        if not pinned[key]:
            continue  # the log does not pin it: the earlier estimate (or the prior) stands
        lo, hi = gauss_newton_interval(value, sd**2, info["dof"])
        out.append(Estimate(key, value, (min(lo, value), max(hi, value)), source))
    return tuple(out)


def limit_cycle(t: np.ndarray, alpha: np.ndarray, dp: np.ndarray) -> dict:
    """Limit-cycle figures of the second half of a run: alpha p2p [deg], the dominant
    frequency of alpha [Hz] (the largest periodogram line above 0.2 Hz) and the Delta p
    rms about its mean [bar]."""
    half = t.size // 2
    a, d = alpha[half:], dp[half:]
    freqs = np.fft.rfftfreq(a.size, float(np.median(np.diff(t))))
    power = np.abs(np.fft.rfft(a - a.mean())) ** 2
    band = freqs > 0.2
    return {
        "alpha_p2p_deg": float(np.degrees(np.ptp(a))),
        "frequency_hz": float(freqs[band][np.argmax(power[band])]),
        "dp_rms_bar": float(np.std(d) / BAR),
    }


def validate(log: BalancingLog, plants: dict[str, PlantParams], *, seed: int = 0) -> dict:
    """The log's limit cycle beside that of each plant in ``plants`` (name -> plant) with
    the logged artifact in the loop, free-running from beta0 = 5 deg over the log's length
    (the runtime loop, numpy plant at the fit's resolved PWM; sensor noise from ``seed``):
    the measured figures vs the simulated ones (``limit_cycle``, measured angles both)."""
    from runtime.loop import RunOptions, noise_rows, run_simulated

    out = {"log": limit_cycle(log.t, log.alpha, log.p_a - log.p_b)}
    n = log.t.size
    for name, plant in plants.items():
        cols, _ = run_simulated(
            log.controller, plant, FIT_STEP, noise_rows(seed, n), options=RunOptions()
        )
        out[name] = limit_cycle(log.t, cols["alpha"], cols["p_a"] - cols["p_b"])
    return out
