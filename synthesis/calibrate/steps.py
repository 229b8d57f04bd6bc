"""The pressure-step experiment (paper Fig. 8, Sec. V-A) as a calibration source.

Data: a CSV with a header and one row per 200 Hz tick (one PWM period):

=========  ============================================================================
column     meaning
=========  ============================================================================
t          time [s] of the tick start (uniform, one PWM period apart)
p_src      source pressure [Pa absolute], measured at the tick start
p_a, p_b   bladder pressures [Pa absolute], measured at the tick start
alpha      arm angle [rad] (kept near 0: both bladders track the same set point)
dc_1..4    duties [-] applied over the tick to valves 1 source->A, 2 A->ambient,
           3 source->B, 4 B->ambient (paper Fig. 3)
bypass     1 while the bypass throttles of eq. (14) are open, else 0
=========  ============================================================================

Whatever pressure controller produced the duties, the fit only uses them as inputs: the
bladder pressures are simulated from the logged duties with the plant's own pneumatics
(eq. (1) with V(alpha), the ISO 6358 valves with the PWM switching delay of the dead band,
``runtime.physics.valve``), over windows of WINDOW ticks, each started from a fitted
initial pressure (a nuisance parameter), and compared with the measured pressures (output
error, white sensor noise). The valve (C, b, a0, a1) is the valve source's fit, or the
prior where none is given.

Identifies: bladder.V0 (strictly kappa/V0: dp/dt = kappa R T mdot / V, so the polytropic
coefficient is the prior's), bypass.C (when rows with the bypass open exist; its b is
the prior's), supply.p_src (mean of the source channel) and sensors.pressure_sigma
(residual rms). Leaves to the prior: V1, V2 (alpha stays near 0), V_min, kappa, bypass.b.
The flow scales the fit sees are C/V0 and C_bypass/V0, so the valve's C interval is
propagated into those of V0 and bypass.C.
Interval: Gauss-Newton covariance scaled by the residual variance (white sensor noise).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import chi2

from runtime.errors import ConfigError
from runtime.physics.params import PlantParams
from runtime.units import LITRE_PER_SECOND_BAR
from synthesis import identify as ident
from synthesis.calibrate.checks import check_not_stuck, check_range, check_time
from synthesis.calibrate.estimate import (
    LEVEL,
    Estimate,
    gauss_newton_covariance,
    gauss_newton_interval,
    t_quantile,
)

STEP_COLUMNS = ("t", "p_src", "p_a", "p_b", "alpha", "dc_1", "dc_2", "dc_3", "dc_4", "bypass")
WINDOW = 200  # ticks per simulated window (1 s at 200 Hz)
SUBSTEPS = 10  # RK4 steps per tick (as the plant's pressure-step runs)
METHOD = (
    "output-error fit of eq. (1) driven by the logged duties "
    "(Gauss-Newton 95% interval, valve C interval propagated)"
)


@dataclass(frozen=True)
class StepData:
    """Pressure-step log, each (n,): t [s], p_src, p_a, p_b [Pa abs], alpha [rad], duty
    (n, 4) [-], bypass (n,) 0/1."""

    t: np.ndarray
    p_src: np.ndarray
    p_a: np.ndarray
    p_b: np.ndarray
    alpha: np.ndarray
    duty: np.ndarray
    bypass: np.ndarray

    def columns(self) -> dict[str, np.ndarray]:
        duty = {f"dc_{i + 1}": self.duty[:, i] for i in range(4)}
        keys = ("t", "p_src", "p_a", "p_b", "alpha")
        return {k: getattr(self, k) for k in keys} | duty | {"bypass": self.bypass}


@dataclass(frozen=True)
class StepCalibration:
    """The steps source: file, data, the windows' row indices (W, L), the simulated
    pressures (W, L, 2) [Pa] and the estimates."""

    path: Path
    data: StepData
    rows: np.ndarray
    simulated: np.ndarray
    estimates: tuple[Estimate, ...]


def read_steps_csv(path: Path, prior: PlantParams) -> StepData:
    """The pressure-step CSV (columns STEP_COLUMNS), checked for units, gaps and stuck
    sensors. Raises ConfigError naming ``FILE:column``."""
    c = ident.read_csv_columns(path, STEP_COLUMNS)
    check_time(f"{path}:t", c["t"], period=1.0 / prior.valve.f_pwm)
    for name in ("p_src", "p_a", "p_b"):
        check_range(f"{path}:{name}", c[name], 1e4, 2e6, "Pa absolute")
        check_not_stuck(f"{path}:{name}", c[name])
    check_range(f"{path}:alpha", c["alpha"], -math.pi, math.pi, "rad")
    for i in range(1, 5):
        check_range(f"{path}:dc_{i}", c[f"dc_{i}"], 0.0, 1.0, "duty")
    if not np.all(np.isin(c["bypass"], (0.0, 1.0))):
        raise ConfigError(f"{path}:bypass", "must be 0 (closed) or 1 (open)")
    duty = np.column_stack([c[f"dc_{i}"] for i in range(1, 5)])
    return StepData(c["t"], c["p_src"], c["p_a"], c["p_b"], c["alpha"], duty, c["bypass"])


def _windows(data: StepData) -> np.ndarray:
    """(W, WINDOW) row indices: consecutive windows that never span a bypass change."""
    starts, begin = [], 0
    edges = np.flatnonzero(np.diff(data.bypass) != 0) + 1
    for end in [*edges, data.t.size]:
        starts += range(begin, end - WINDOW + 1, WINDOW)
        begin = end
    return np.array([np.arange(s, s + WINDOW) for s in starts], dtype=int).reshape(-1, WINDOW)


def _inputs(data: StepData, rows: np.ndarray) -> dict[str, np.ndarray]:
    """The model's inputs per window, tick and bladder (W, L, 2): inlet and outlet duty,
    the previous tick's (the PWM tail), alpha as seen by each bladder (V_B(alpha) =
    V_A(-alpha)), the bypass flag; the first measured pressures (W, 2) [Pa] and the mean
    source pressure [Pa]."""
    duty = data.duty[rows]  # (W, L, 4)
    prev = np.concatenate([np.zeros((1, 4)), data.duty[:-1]])[rows]
    return {
        "d_in": duty[..., [0, 2]],
        "d_out": duty[..., [1, 3]],
        "prev_in": prev[..., [0, 2]],
        "prev_out": prev[..., [1, 3]],
        "alpha": data.alpha[rows][..., None] * np.array([1.0, -1.0]),
        "bypass": data.bypass[rows][..., None] * np.ones(2),
        "p_first": np.stack([data.p_a[rows[:, 0]], data.p_b[rows[:, 0]]], axis=-1),
        "p_src": np.mean(data.p_src),
    }


def _simulate(theta, inputs, plant: PlantParams, fit_bypass: bool):
    """Simulated pressures (W, L, 2) [Pa] for theta: V0 [l], (bypass C [l/(s bar)] if
    ``fit_bypass``), then (W, 2) initial pressures [mbar] relative to the first measured
    pressure of each window. ``plant`` supplies the valve, gas, bladder and bypass b."""
    import jax
    import jax.numpy as jnp

    from runtime.physics.chamber import pressure_rate
    from runtime.physics.integrate import rk4_step
    from runtime.physics.valve import iso6358_flow, resolved_open_fraction

    gas, bl, valve = plant.gas, plant.bladder, plant.valve
    h = 1.0 / (valve.f_pwm * SUBSTEPS)
    n_main = 2 if fit_bypass else 1
    v0 = theta[0] * 1e-3
    c_bp = theta[1] * LITRE_PER_SECOND_BAR if fit_bypass else plant.bypass.C
    p_src = inputs["p_src"]
    p0 = inputs["p_first"] + 100.0 * theta[n_main:].reshape(-1, 2)
    alpha = inputs["alpha"]
    volume = jnp.maximum(v0 + bl.V1 * alpha + bl.V2 * alpha**2, bl.V_min)

    def flows(q, c_bypass):
        f_in = iso6358_flow(p_src, q, valve.C, valve.b, valve.r_lam, gas, xp=jnp)
        f_out = iso6358_flow(q, gas.p0, valve.C, valve.b, valve.r_lam, gas, xp=jnp)
        f_bp = iso6358_flow(q, gas.p0, c_bypass, plant.bypass.b, valve.r_lam, gas, xp=jnp)
        return f_in, f_out, f_bp

    def tick(p, x):
        def sub(p, k):
            f_in, f_out, _ = flows(p, c_bp)
            t0 = k * h
            o_in = resolved_open_fraction(
                x["d_in"], x["prev_in"], jnp.abs(f_in), t0, t0 + h, valve, xp=jnp
            )
            o_out = resolved_open_fraction(
                x["d_out"], x["prev_out"], jnp.abs(f_out), t0, t0 + h, valve, xp=jnp
            )

            def rhs(q, _):
                f_i, f_o, f_b = flows(q, c_bp)
                mdot = o_in * f_i - o_out * f_o - x["bypass"] * f_b
                return pressure_rate(q, x["volume"], 0.0, mdot, gas)

            return rk4_step(rhs, p, h), None

        p_next, _ = jax.lax.scan(sub, p, jnp.arange(SUBSTEPS, dtype=float))
        return p_next, p

    names = ("d_in", "d_out", "prev_in", "prev_out", "bypass")
    seq = {k: jnp.moveaxis(inputs[k], 1, 0) for k in names} | {"volume": jnp.moveaxis(volume, 1, 0)}
    _, p = jax.lax.scan(tick, p0, seq)
    return jnp.moveaxis(p, 0, 1)


@functools.cache
def _compiled():
    """The simulation, jitted once per process (then cached per data shape)."""
    import jax

    from synthesis.pytrees import register_pytrees

    register_pytrees()
    return jax.jit(_simulate, static_argnames=("fit_bypass",))


# Central-difference steps of theta: V0 [l], bypass C [l/(s bar)], initial pressures
# [mbar]. Differences, not jax forward mode: its compilation costs ~15 s on 2 cores, the
# n_main + 2 pairs of simulations 0.05 s (float64: ~1e-9 relative accuracy).
DIFF_STEPS = (1e-6, 1e-6, 1e-4)


def _model(plant: PlantParams, data: StepData, rows: np.ndarray, fit_bypass: bool):
    """(simulate, jacobian, n_main): theta -> simulated pressures (W, L, 2) [Pa] and its
    Jacobian (W*L*2, n_theta); n_main: parameters before the initial pressures."""
    import jax.numpy as jnp

    simulate = _compiled()
    inputs = {k: jnp.asarray(v) for k, v in _inputs(data, rows).items()}
    plant = dataclasses.replace(plant, provenance=())  # jit metadata: one compilation
    n_main = 2 if fit_bypass else 1
    n_w = rows.shape[0]

    def run(theta):
        return np.asarray(simulate(jnp.asarray(theta), inputs, plant, fit_bypass))

    def jacobian(theta):
        """The windows are independent, so every window's initial pressure of bladder A
        (B) is perturbed at once: one difference gives all their columns (n_main + 2
        differences, not n_main + 2W)."""
        theta = np.asarray(theta, dtype=float)
        full = np.zeros((n_w, rows.shape[1], 2, n_main + 2 * n_w))
        shifts = [np.eye(theta.size)[i] * DIFF_STEPS[i] for i in range(n_main)]
        for i in range(2):
            shift = np.zeros(theta.size)
            shift[n_main + i :: 2] = DIFF_STEPS[2]
            shifts.append(shift)
        for c, shift in enumerate(shifts):
            step = float(np.max(shift))
            column = (run(theta + shift) - run(theta - shift)) / (2.0 * step)
            if c < n_main:
                full[..., c] = column
            else:
                i = c - n_main
                for w in range(n_w):
                    full[w, :, i, n_main + 2 * w + i] = column[w, :, i]
        return full.reshape(-1, full.shape[-1])

    return run, jacobian, n_main


def calibrate_steps(
    path: Path, prior: PlantParams, valve_estimates: dict[str, Estimate]
) -> StepCalibration:
    """Fit V0 (and the bypass C) to the pressure-step log at ``path``.

    ``valve_estimates``: the valve source's estimates by key (empty: prior valve).

    Raises:
        ConfigError: naming the file and the column: bad units, gaps, stuck sensors, too
            few windows, a fit that did not converge or left a parameter undetermined.
    """
    data = read_steps_csv(path, prior)
    rows = _windows(data)
    if rows.shape[0] < 2:
        raise ConfigError(
            f"{path}:t", f"{data.t.size} rows give {rows.shape[0]} window(s) of {WINDOW}: too short"
        )
    plant = prior.replace(**{k: e.value for k, e in valve_estimates.items()})
    fit_bypass = bool(np.any(data.bypass[rows] == 1.0))
    simulate, jacobian, n_main = _model(plant, data, rows, fit_bypass)
    measured = np.stack([data.p_a[rows], data.p_b[rows]], axis=-1)
    theta0 = [prior.bladder.V0 * 1e3] + (
        [prior.bypass.C / LITRE_PER_SECOND_BAR] if fit_bypass else []
    )
    theta0 = np.concatenate([theta0, np.zeros(2 * rows.shape[0])])
    lower = [1e-3, 0.0][:n_main] + [-np.inf] * (2 * rows.shape[0])
    upper = [10.0, 2.0][:n_main] + [np.inf] * (2 * rows.shape[0])
    sol = least_squares(
        lambda th: (np.asarray(simulate(th)) - measured).ravel(),
        theta0,
        jac=jacobian,
        bounds=(lower, upper),
        x_scale="jac",
    )
    at_bound = np.isclose(sol.x[:n_main], lower[:n_main]) | np.isclose(
        sol.x[:n_main], upper[:n_main]
    )
    if sol.status <= 0 or not np.all(np.isfinite(sol.fun)) or np.any(at_bound):
        raise ConfigError(f"{path}:p_a", "the pressure-step fit did not converge")
    cov = gauss_newton_covariance(jacobian(sol.x), sol.fun, where=f"{path}:p_a")
    dof = sol.fun.size - sol.x.size
    c_rel_var = 0.0
    if "valve.C" in valve_estimates:  # the fit sees C/V0: propagate the C interval
        e = valve_estimates["valve.C"]
        c_half = 0.5 * (e.ci[1] - e.ci[0]) / t_quantile(10**6)
        c_rel_var = (c_half / e.value) ** 2
    source = f"identified from {path.name} by {METHOD}"
    v0 = sol.x[0] * 1e-3
    var_v0 = cov[0, 0] * 1e-6 + c_rel_var * v0**2
    estimates = [Estimate("bladder.V0", v0, gauss_newton_interval(v0, var_v0, dof), source)]
    if fit_bypass:
        cb = sol.x[1] * LITRE_PER_SECOND_BAR
        var_cb = cov[1, 1] * LITRE_PER_SECOND_BAR**2 + c_rel_var * cb**2
        estimates.append(Estimate("bypass.C", cb, gauss_newton_interval(cb, var_cb, dof), source))
    n = data.p_src.size
    mean, sd = float(np.mean(data.p_src)), float(np.std(data.p_src, ddof=1))
    estimates.append(
        Estimate(
            "supply.p_src",
            mean,
            gauss_newton_interval(mean, sd**2 / n, n - 1),
            f"identified from {path.name} by the mean of p_src (95% t interval)",
        )
    )
    rss = float(sol.fun @ sol.fun)
    sigma = math.sqrt(rss / dof)
    q_lo, q_hi = chi2.ppf([0.5 + 0.5 * LEVEL, 0.5 - 0.5 * LEVEL], dof)
    estimates.append(
        Estimate(
            "sensors.pressure_sigma",
            sigma,
            (math.sqrt(rss / q_lo), math.sqrt(rss / q_hi)),
            f"identified from {path.name} by the residual rms of the pressure-step fit "
            "(95% chi-square interval)",
        )
    )
    return StepCalibration(path, data, rows, np.asarray(simulate(sol.x)), tuple(estimates))
