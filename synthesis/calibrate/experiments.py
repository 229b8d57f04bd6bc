"""The open-loop experiments run on a plant that plays the hidden robot (``calibrate
--simulate``): the data they write are all the calibration sees.

- valve: ``identify.simulate_valve_experiment`` (Fig. 4 grid, resolved PWM, noise);
- arm: ``identify.simulate_arm_experiment`` (Newman multisine, Fig. 6), recorded through
  the motion capture's latency ``sensors.mocap_latency`` as a real log is, then the
  sensor noise;
- steps: the pressure loop of eq. (9)-(13) (``closed_loop.simulate_pressure_schedule``)
  tracking the Fig. 8 staircase 0, 0.1, ..., 1 bar gauge on both bladders, first with the
  bypass closed, then open, with the controller's models taken from the prior (the user's
  controller), resolved PWM, sensor noise;
- log: the controller artifact balancing the plant in the runtime loop
  (``runtime.loop.run_simulated``, the numpy plant with resolved PWM, sensor noise from the
  seed), written as ``deploy --log`` writes it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.physics.params import PlantParams
from runtime.physics.plant import ALPHA, P_A, P_B, PlantState, StepConfig
from runtime.units import BAR
from synthesis import identify as ident
from synthesis.calibrate.arm import ArmSettings
from synthesis.calibrate.steps import StepData


@dataclass(frozen=True)
class StepSettings:
    """The staircase: step and top set point [Pa gauge], each level held hold_s [s]."""

    step: float = 0.1 * BAR
    top: float = 1.0 * BAR
    hold_s: float = 1.0


def simulate_arm(plant: PlantParams, settings: ArmSettings, *, seed: int) -> ident.ArmData:
    """The multisine experiment on ``plant`` with the capture latency and sensor noise."""
    s = settings
    excitation = ident.newman_multisine(period=s.period, f_min=s.f_min, f_max=s.f_max)
    clean = ident.simulate_arm_experiment(
        plant, excitation, n_periods=s.n_discard + s.n_average, noise=False
    )
    rng = np.random.default_rng(seed)
    alpha = np.interp(clean.t - plant.sensors.mocap_latency, clean.t, clean.alpha)
    sensors = plant.sensors
    dp = clean.dp + math.sqrt(2.0) * sensors.pressure_sigma * rng.standard_normal(clean.t.size)
    alpha = alpha + sensors.mocap_sigma * rng.standard_normal(clean.t.size)
    return ident.ArmData(t=clean.t, dp=dp, alpha=alpha)


@functools.cache
def _schedule():
    """``closed_loop.simulate_pressure_schedule``, jitted once per process."""
    import jax

    from synthesis.closed_loop import simulate_pressure_schedule

    return jax.jit(simulate_pressure_schedule, static_argnames=("step",))


def simulate_steps(
    plant: PlantParams, prior: PlantParams, settings: StepSettings, *, seed: int
) -> StepData:
    """The Fig. 8 staircase, bypass closed then open (one continuous run), logged."""
    import jax
    import jax.numpy as jnp

    from runtime.control.pressure import default_pressure_params
    from synthesis.simulate import STATUS_OK, initial_state_jax

    config = StepConfig(substeps=10, pwm="resolved")
    hold = round(settings.hold_s * config.tick_rate)
    levels = np.arange(round(settings.top / settings.step) + 1) * settings.step
    gauge = np.repeat(levels, hold)
    target = jnp.asarray(np.repeat((gauge + plant.gas.p0)[:, None], 2, axis=1))
    key = jax.random.PRNGKey(seed)
    state = initial_state_jax(plant, config)
    logs = []
    for run, enabled in enumerate((0.0, 1.0)):
        robot = dataclasses.replace(plant.replace(**{"bypass.enabled": enabled}), provenance=())
        models = dataclasses.replace(prior, provenance=())  # provenance: jit metadata
        controller = default_pressure_params(models, bypass_on=enabled, c_bypass=prior.bypass.C)
        noise = jax.random.normal(jax.random.fold_in(key, run), (gauge.size, 5))
        trace = _schedule()(robot, controller, state, target, noise, config)
        if int(trace.status) != STATUS_OK:
            raise RuntimeError(f"pressure-step simulation failed at tick {int(trace.failed_tick)}")
        x = np.asarray(trace.x)
        before = np.concatenate([np.asarray(state.x)[None], x[:-1]])
        nz = np.asarray(noise)
        s = plant.sensors
        logs.append(
            {
                "p_src": plant.supply.p_src + s.pressure_sigma * nz[:, 2],
                "p_a": before[:, P_A] + s.pressure_sigma * nz[:, 3],
                "p_b": before[:, P_B] + s.pressure_sigma * nz[:, 4],
                "alpha": before[:, ALPHA] + s.mocap_sigma * nz[:, 0],
                "duty": np.asarray(trace.duty),
                "bypass": np.full(gauge.size, enabled),
            }
        )
        dp = x[-1, P_A] - x[-1, P_B]
        state = PlantState(
            jnp.asarray(x[-1]),
            jnp.full(config.history, dp),
            jnp.asarray(np.asarray(trace.duty)[-1]),
        )
    joined = {k: np.concatenate([log[k] for log in logs]) for k in logs[0]}
    t = np.arange(joined["p_a"].size) / config.tick_rate
    return StepData(t=t, **joined)


BALANCE_STEP = StepConfig.covering(5, pwm="resolved")  # the robot of the balancing log


def simulate_balancing(
    plant: PlantParams, artifact_dir: Path, path: Path, *, seconds: float, seed: int
) -> dict:
    """The artifact balancing ``plant`` for ``seconds`` (from beta = 5 deg), logged to the
    MCAP ``path``; returns the run's summary (``runtime.loop.summarize``)."""
    from runtime import artifact
    from runtime.cli import open_log
    from runtime.loop import RunOptions, noise_rows, run_simulated

    controller = artifact.load(artifact_dir)
    n = round(seconds * controller.inner_hz)
    telemetry = open_log(path, controller, artifact_dir)
    try:
        _, summary = run_simulated(
            controller, plant, BALANCE_STEP, noise_rows(seed, n), options=RunOptions(),
            telemetry=telemetry,
        )  # fmt: skip
    finally:
        telemetry.close()
    return summary
