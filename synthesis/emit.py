"""Emit a controller artifact after replaying it through the runtime's own numpy loop.

The design is evaluated on the jax closed loop for one seed; the artifact is written
through ``runtime.artifact.save``, loaded back (full validation), run in lockstep by
``runtime.loop`` against the numpy plant with the same noise, and the two pendulum traces
are compared: one controller, two engines, one trace.
"""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from runtime import artifact
from runtime.control.pressure import PressureLoopParams
from runtime.control.slew import flow_slew_model
from runtime.loop import RunOptions, noise_rows, run_simulated
from runtime.physics.params import PlantParams
from runtime.physics.plant import BETA, StepConfig, initial_state
from synthesis.closed_loop import LoopConfig, lqg_outer, mpc_outer, simulate_closed_loop
from synthesis.mpc import jax_qp
from synthesis.nmpc_loop import nmpc_outer

EQUIVALENCE_TOL = 1e-6  # rad, max |beta_jax - beta_numpy| over the replay


@dataclass(frozen=True)
class Replay:
    """Result of the two-engine replay: traces of beta [rad] and their largest difference."""

    beta_jax: np.ndarray
    beta_numpy: np.ndarray
    max_abs_dbeta: float
    summary: dict


def _source_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def replay(
    controller: artifact.Controller,
    plant: PlantParams,
    step: StepConfig,
    *,
    seed: int,
    options: RunOptions,
    kicks: np.ndarray | None = None,
    pushes: np.ndarray | None = None,
    supply: np.ndarray | None = None,
    reference: np.ndarray | None = None,
) -> Replay:
    """Run ``controller`` on the jax closed loop and in the runtime's lockstep loop (an
    NMPC's jax face calls the artifact's own library: ``synthesis.nmpc_loop``).

    Both engines see the same scenario: ``kicks``, ``pushes`` [rad/s], ``supply`` [Pa
    absolute] and the arm set point ``reference`` [rad], each None or (n_ticks,)
    (``synthesis.closed_loop.simulate_closed_loop``)."""
    scenario = {"kicks": kicks, "pushes": pushes, "supply": supply, "reference": reference}
    n_outer = int(round(options.duration * controller.outer_hz))
    config = LoopConfig(
        step=step,
        outer_every=controller.outer_every,
        compute_delay_ticks=controller.compute_delay_ticks,
        n_outer=n_outer,
    )
    noise = noise_rows(seed, config.n_ticks)
    s0 = initial_state(plant, step, xp=jnp, beta=options.beta0)
    traced = {k: None if v is None else jnp.asarray(v) for k, v in scenario.items()}
    impulses = jnp.zeros(config.n_ticks) if kicks is None else traced["kicks"]
    sim = jax.jit(
        lambda o: simulate_closed_loop(
            plant, controller.pressure, o, s0, jnp.asarray(noise), impulses, config,
            pushes=traced["pushes"], supply=traced["supply"], reference=traced["reference"],
        )
    )  # fmt: skip
    if controller.nmpc is not None:
        nmpc = controller.nmpc
        outer = nmpc_outer(controller.law, nmpc.tick(), nmpc.params)
    elif controller.mpc is None:
        outer = lqg_outer(controller.law)
    else:
        slew = flow_slew_model(controller.mpc, controller.pressure, controller.law.dt)
        outer = mpc_outer(controller.law, jax_qp(controller.mpc), slew)
    beta_jax = np.asarray(sim(outer).x)[:, BETA]
    cols, summary = run_simulated(controller, plant, step, noise, options=options, **scenario)
    beta_np = cols["beta_true"]
    return Replay(beta_jax, beta_np, float(np.max(np.abs(beta_jax - beta_np))), summary)


def emit(
    out: Path,
    *,
    name: str,
    law,
    pressure: PressureLoopParams,
    plant: PlantParams,
    step: StepConfig,
    compute_delay_ticks: int,
    seed: int,
    options: RunOptions,
    metrics: dict,
    mpc=None,
    solver: str | None = None,
    nmpc=None,
    nmpc_code: tuple[str, bytes] | None = None,
    scenario: dict | None = None,
) -> tuple[artifact.Controller, Replay]:
    """Write ``out`` (artifact directory) and check the two-engine replay; returns both.

    For an LQG law both engines do the same arithmetic and must agree within
    EQUIVALENCE_TOL. With ``mpc`` (runtime.control.mpc.MpcParams) the runtime solves the QP
    with ``solver`` (``"daqp"``, the default, or ``"osqp"``: ``runtime.artifact.save``)
    and jax with its interior-point solver. DAQP's input is the exact QP solution and the
    jax one is converged to scaled residuals of 1e-8 (input within 1e-6 of u_max), so a
    DAQP replay is gated at EQUIVALENCE_TOL like an LQG one; OSQP's input differs by up
    to ~1e-5 of u_max (eps 1e-5), so an OSQP replay's difference is reported, not gated.

    With ``nmpc`` (runtime.control.nmpc.NmpcParams) and ``nmpc_code`` (C source, library
    bytes: synthesis.nmpc.generate) the artifact is kind "nmpc": both engines run its
    library (jax through ``jax.pure_callback``), so its replay is gated like an LQG one.
    ``scenario``: the replay's ``kicks``, ``pushes``, ``supply`` and ``reference``
    (:func:`replay`; none by default).

    ``out`` is a new directory inside the caller's stage (runtime.outdir.staged_output),
    which discards it if this raises.

    Raises:
        RuntimeError: an LQG or DAQP replay does not match within EQUIVALENCE_TOL.
    """
    rng = np.random.default_rng(seed)
    known_y = 0.01 * rng.standard_normal((20, law.C.shape[0]))
    limits = {
        "p_trip": 4.0e5 + plant.gas.p0,
        "alpha_max": float(np.radians(50.0)),  # working range inside the +-55 deg end stops
        "beta_max": float(np.radians(30.0)),  # beyond recovery for these controllers
        "u_max": float(np.max(law.u_max)),
    }
    meta = {
        "plant_digest": plant.digest(),
        "plant": plant.stored_dict(),  # SI, for deploy's sim plant
        "source_commit": _source_commit(),
        "evaluation": {
            "seed": seed,
            "duration_s": options.duration,
            "substeps": step.substeps,
            "pwm": step.pwm,
        },
        "metrics": metrics,
    }
    artifact.save(
        out,
        name=name,
        law=law,
        pressure=pressure,
        limits=limits,
        compute_delay_ticks=compute_delay_ticks,
        meta=meta,
        known_y=known_y,
        mpc=mpc,
        solver=solver,
        nmpc=nmpc,
        nmpc_code=nmpc_code,
    )
    controller = artifact.load(out)
    result = replay(controller, plant, step, seed=seed, options=options, **(scenario or {}))
    gated = controller.mpc is None or controller.solver == "daqp"
    if gated and not result.max_abs_dbeta <= EQUIVALENCE_TOL:
        fallbacks = result.summary.get("mpc_fallbacks", 0)
        raise RuntimeError(
            f"runtime replay differs from the jax evaluation: max |dbeta| = "
            f"{result.max_abs_dbeta:.3e} rad > {EQUIVALENCE_TOL:g} rad"
            + (
                f"; the runtime MPC fell back to the LQG on {fallbacks} ticks (solver "
                "failure or time limit: a loaded machine can overrun it)"
                if fallbacks
                else ""
            )
        )
    return controller, result
