"""Open-loop simulation of a scenario into a trace table (and its picture)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from runtime.physics.plant import ALPHA, BETA, P_A, P_B, STATE_NAMES
from synthesis.scenario import Scenario
from synthesis.simulate import STATUS_NAMES, initial_state_jax, rollout


def delayed_samples(x: np.ndarray, latency_ticks: float) -> np.ndarray:
    """State seen through a latency [ticks]: linear interpolation back in time, (n, NX)."""
    n = x.shape[0]
    t = np.arange(n) - latency_ticks
    return np.stack([np.interp(t, np.arange(n), x[:, j]) for j in range(x.shape[1])], axis=1)


def run_scenario(sc: Scenario) -> tuple[dict[str, np.ndarray], dict]:
    """Simulate ``sc`` open loop; return (columns of the trace, summary)."""
    state0 = initial_state_jax(
        sc.params, sc.config, alpha=sc.alpha0, beta=sc.beta0, p_a=sc.p_a0, p_b=sc.p_b0
    )
    ideal = sc.kind == "dp"
    drive = jnp.asarray(sc.drive())
    sim = jax.jit(lambda p, s, d: rollout(p, s, d, sc.config, ideal_actuator=ideal))
    t0 = time.perf_counter()
    compiled = sim.lower(sc.params, state0, drive).compile()
    t1 = time.perf_counter()
    result = compiled(sc.params, state0, drive)
    x = np.asarray(result.x)
    t2 = time.perf_counter()
    rng = np.random.default_rng(sc.seed)
    rate = sc.config.tick_rate
    seen = delayed_samples(x, sc.params.sensors.mocap_latency * rate)
    sens = sc.params.sensors
    columns = {"t": np.arange(x.shape[0]) / rate}
    columns.update({name: x[:, j] for j, name in enumerate(STATE_NAMES)})
    columns["alpha_meas"] = seen[:, ALPHA] + sens.mocap_sigma * rng.standard_normal(x.shape[0])
    columns["beta_meas"] = seen[:, BETA] + sens.mocap_sigma * rng.standard_normal(x.shape[0])
    columns["p_a_meas"] = x[:, P_A] + sens.pressure_sigma * rng.standard_normal(x.shape[0])
    columns["p_b_meas"] = x[:, P_B] + sens.pressure_sigma * rng.standard_normal(x.shape[0])
    drive_np = np.asarray(drive)
    if ideal:
        columns["dp_imposed"] = drive_np
    else:
        padded = np.vstack([drive_np, drive_np[-1:]])  # duty applied from each tick onward
        for j in range(4):
            columns[f"duty_{j + 1}"] = padded[:, j]
    status = int(result.status)
    summary = {
        "status": STATUS_NAMES[status],
        "failed_tick": int(result.failed_tick),
        "ticks": sc.n_ticks,
        "substeps_per_tick": sc.config.substeps,
        "pwm": sc.config.pwm,
        "compile_s": t1 - t0,
        "run_s": t2 - t1,
        "final": {name: float(x[-1, j]) for j, name in enumerate(STATE_NAMES)},
        "air_used_kg": float(x[-1, STATE_NAMES.index("m_src")]),
    }
    return columns, summary
