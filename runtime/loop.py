"""The runtime loop against the in-process simulated plant (numpy): 200 Hz / 50 Hz.

Each 200 Hz tick reads the sensors, runs the pressure loop and jitter, writes four duties
and advances the plant by one PWM period; every ``outer_every``-th tick the outer law
runs first on the motion-capture measurement, and its input is applied
``compute_delay_ticks`` ticks later. The order of operations, the measurement model and
the noise rows are those of ``synthesis.closed_loop`` so that a lockstep run reproduces
synthesis's jax evaluation of the same seed.

Pacing: ``lockstep`` runs as fast as possible (deterministic); ``realtime`` paces each
tick to an absolute deadline (sleep, then spin the last stretch); an overrun is counted
and its missed deadlines are skipped, never caught up in a burst.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from runtime.artifact import Controller
from runtime.control.lqg import lqg_init, lqg_update
from runtime.control.pressure import pressure_init, pressure_update
from runtime.physics.params import PlantParams
from runtime.physics.plant import (
    ALPHA,
    BETA,
    BETA_RATE,
    P_A,
    P_B,
    PlantState,
    StepConfig,
    advance_tick_unrolled,
    initial_state,
    mocap_measurement,
    pressure_measurement,
)

SPIN_S = 1.5e-3  # sleep until this long before a deadline, then spin (DESIGN.md measurements)


@dataclass(frozen=True)
class RunOptions:
    """duration [s]; beta0 [rad] initial pendulum deflection; realtime pacing or lockstep."""

    duration: float = 10.0
    beta0: float = float(np.radians(5.0))
    realtime: bool = False


def noise_rows(seed: int, n_ticks: int) -> np.ndarray:
    """(n_ticks, 5) standard normals (mocap alpha, beta; p_src, p_A, p_B) for a seed."""
    return np.random.default_rng(seed).standard_normal((n_ticks, 5))


def _measure(plant: PlantParams, x_now, x_prev, nz, latency_ticks: float):
    w = min(max(latency_ticks, 0.0), 1.0)
    seen = x_now + w * (x_prev - x_now)
    return (
        mocap_measurement(plant, seen, nz[0:2], xp=np),
        pressure_measurement(plant, x_now, nz[2:5], xp=np),
    )


def _outer_input(controller: Controller, state, mocap, p_filt):
    law = controller.law
    y_phys = np.array([mocap[0], mocap[1], p_filt[0] - p_filt[1]])
    p = law.C.shape[0]
    state, u = lqg_update(law, state, y_phys[:p] / law.y_scale, xp=np)
    return state, float(u[0])


def run_simulated(
    controller: Controller,
    plant: PlantParams,
    step: StepConfig,
    noise: np.ndarray,
    *,
    options: RunOptions,
    kicks: np.ndarray | None = None,
    on_tick=None,
) -> tuple[dict[str, np.ndarray], dict]:
    """Run the controller against the numpy plant; return (per-tick columns, summary).

    Args:
        noise: (n_ticks, 5) standard normals, see :func:`noise_rows`.
        kicks: (n_ticks,) pendulum-rate kicks [rad/s] (manual disturbances), or None.
        on_tick: optional callback ``f(k, record: dict)`` (telemetry, status line).
    """
    n_ticks = noise.shape[0]
    every, delay = controller.outer_every, controller.compute_delay_ticks
    latency = plant.sensors.mocap_latency * step.tick_rate
    kicks = np.zeros(n_ticks) if kicks is None else kicks
    ps = initial_state(plant, step, xp=np, beta=options.beta0)
    x_prev = ps.x
    mocap, p_meas = _measure(plant, ps.x, x_prev, noise[0], latency)
    pls = pressure_init(controller.pressure, p_meas, mocap[0], xp=np)
    ocs = lqg_init(controller.law, xp=np)
    u_old = u_new = 0.0
    cols = {
        k: np.zeros(n_ticks)
        for k in ("t", "alpha", "beta", "p_a", "p_b", "u", "late_s", "compute_s")
    }
    duties = np.zeros((n_ticks, 4))
    p_des = np.zeros((n_ticks, 2))
    period = 1.0 / step.tick_rate
    start = time.perf_counter()
    late = 0
    for k in range(n_ticks):
        if options.realtime:
            deadline = start + k * period
            lag = _wait_until(deadline)
            if lag > period:  # overrun: skip the missed deadlines, do not catch up
                start += (lag // period) * period
            cols["late_s"][k] = max(lag, 0.0)
            late += lag > 0.5e-3
        t0 = time.perf_counter()
        i = k % every
        if i == 0:
            mocap, _ = _measure(plant, ps.x, x_prev, noise[k], latency)
            ocs, u_new_k = _outer_input(controller, ocs, mocap, pls.p_filt)
            u_old, u_new = u_new, u_new_k
        u = u_old if i < delay else u_new
        mocap, p_meas = _measure(plant, ps.x, x_prev, noise[k], latency)
        pls, out = pressure_update(controller.pressure, pls, p_meas, mocap[0], u, xp=np)
        x = ps.x.copy()
        x[BETA_RATE] += kicks[k]
        x_prev = ps.x
        ps = advance_tick_unrolled(
            plant, PlantState(x, ps.dp_history, ps.duty_prev), out.duty, step, xp=np
        )
        cols["compute_s"][k] = time.perf_counter() - t0
        cols["t"][k] = (k + 1) * period
        cols["alpha"][k], cols["beta"][k] = ps.x[ALPHA], ps.x[BETA]
        cols["p_a"][k], cols["p_b"][k] = ps.x[P_A], ps.x[P_B]
        cols["u"][k] = float(out.u_total)
        duties[k], p_des[k] = out.duty, out.p_des
        if on_tick is not None:
            on_tick(k, {name: col[k] for name, col in cols.items()})
        if not np.all(np.isfinite(ps.x)):
            break
    for j in range(4):
        cols[f"duty_{j + 1}"] = duties[:, j]
    cols["p_a_des"], cols["p_b_des"] = p_des[:, 0], p_des[:, 1]
    return cols, summarize(cols, late_ticks=late, n_ticks=n_ticks)


def _wait_until(deadline: float) -> float:
    """Sleep until shortly before ``deadline``, spin the rest; return the lateness [s]."""
    now = time.perf_counter()
    if deadline - now > SPIN_S:
        time.sleep(deadline - now - SPIN_S)
    while time.perf_counter() < deadline:
        pass
    return time.perf_counter() - deadline


def summarize(cols: dict[str, np.ndarray], *, late_ticks: int, n_ticks: int) -> dict:
    """Balance and limit-cycle figures of a run (second half taken as steady state)."""
    beta, alpha = cols["beta"], cols["alpha"]
    finite = bool(np.all(np.isfinite(beta)))
    balanced = finite and bool(np.max(np.abs(beta)) < np.pi / 2)
    half = slice(n_ticks // 2, None)
    return {
        "balanced": balanced,
        "alpha_p2p_deg": float(np.degrees(np.ptp(alpha[half]))) if finite else None,
        "beta_rms_deg": float(np.degrees(np.sqrt(np.mean(beta[half] ** 2)))) if finite else None,
        "ticks": n_ticks,
        "late_ticks": int(late_ticks),
        "safe_state_entered": not finite,
        "compute_p99_us": float(np.percentile(cols["compute_s"], 99) * 1e6),
    }
