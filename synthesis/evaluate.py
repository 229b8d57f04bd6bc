"""Evaluate candidates on the nonlinear jax plant, vmapped over seeds x parameter draws.

Two disjoint run sets per study: ``train`` (seeds 0.., draws from one stream; used for
sweeps and tuning) and ``heldout`` (other seeds and draws; the numbers that rank). Each
set contains the nominal plant and ``*_draws`` Monte-Carlo plants, each uncertain
parameter drawn uniformly on its interval (``synthesis.study.Draw``: relative, a range or
the plant file's ci95); a draw that breaks a check across fields (Fs >= Fc, ...) is
drawn again. The controllers are designed on the nominal plant; only the simulated
plant is drawn.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from runtime import paper
from runtime.errors import ConfigError
from runtime.physics.params import PlantParams, check_consistency
from runtime.physics.plant import ALPHA, BETA, P_A, P_B, StepConfig, initial_state
from synthesis.candidates import outer_controller, plant_for, pressure_loop
from synthesis.closed_loop import LoopConfig, kick_sequence, simulate_closed_loop
from synthesis.metrics import MetricWindows, run_metrics
from synthesis.study import MAX_REDRAWS, Candidate, Study

SET_OFFSETS = {"train": 0, "heldout": 1000}  # seed offsets keep the two sets disjoint


@dataclass(frozen=True)
class RunSet:
    """The runs of one set: plants (plant 0 nominal, then the draws), seeds, labels."""

    plants: list[PlantParams]
    seeds: list[int]

    def drawn(self, keys) -> dict[str, np.ndarray]:
        """Per run (``labels`` order): the value [SI] of each drawn parameter in ``keys``."""
        values = [p.as_dict() for p in self.plants]
        return {k: np.asarray([values[i][k] for _, i in self.labels]) for k in keys}

    @property
    def labels(self) -> list[tuple[int, int]]:
        """(seed, plant index) of every run, plant 0 nominal, in evaluation order."""
        return [(s, i) for s in self.seeds for i in range(len(self.plants))]


def step_config(study: Study) -> StepConfig:
    """The study's integration settings; the delay buffer covers every drawn arm delay."""
    return StepConfig.covering(study.substeps, pwm=study.pwm, delay=study.max_delay)


def loop_config(study: Study, duration: float | None = None) -> LoopConfig:
    return LoopConfig(
        step=step_config(study),
        n_outer=int(round((duration or study.duration) * paper.OUTER_RATE_HZ)),
    )


def run_set(study: Study, which: str) -> RunSet:
    sc = study.scenarios
    n_seeds = sc.train_seeds if which == "train" else sc.heldout_seeds
    n_draws = sc.train_draws if which == "train" else sc.heldout_draws
    offset = SET_OFFSETS[which] + study.seed
    rng = np.random.default_rng(offset)
    plants = [study.plant]
    for _ in range(n_draws):
        plants.append(draw_plant(study, rng))
    return RunSet(plants=plants, seeds=[offset + i for i in range(n_seeds)])


def draw_plant(study: Study, rng: np.random.Generator) -> PlantParams:
    """One Monte-Carlo plant: every uncertain parameter uniform on its interval, in the
    study's order, redrawn (all together) while a check across fields fails."""
    for _ in range(MAX_REDRAWS):
        changes = {k: rng.uniform(d.lo, d.hi) for k, d in study.scenarios.uncertainty.items()}
        plant = study.plant.replace(**changes)
        try:
            check_consistency(plant)
        except ConfigError:
            continue
        return plant
    raise ConfigError(
        "scenarios.uncertainty",
        f"{MAX_REDRAWS} draws in a row broke a check across fields (check_consistency); "
        "narrow the intervals",
    )


def stack(trees):
    """Stack equal pytrees along a new leading axis."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(v) for v in a]), *trees)


def kicks_for(study: Study, config: LoopConfig):
    """(n_ticks,) pendulum-rate kicks [rad/s] of the study's disturbances."""
    return _impulses(study, config, study.scenarios.kick)


def _impulses(study: Study, config: LoopConfig, size: float):
    times = study.scenarios.disturbance_times
    times = [t for t in times if t < config.n_ticks / config.step.tick_rate]
    return kick_sequence(times, [size] * len(times), config)


class Disturbances(NamedTuple):
    """A study's scenario as per-tick sequences (n_ticks,) for ``simulate_closed_loop``:
    pendulum kicks and arm pushes [rad/s]; supply: None (no drop) or the source pressure
    [Pa absolute] after the drop, NaN before it (:func:`source_pressure`); reference: None
    (no set point) or the arm reference alpha_ref [rad] during each tick."""

    kicks: Any
    pushes: Any
    supply: Any
    reference: Any = None


def disturbances(study: Study, config: LoopConfig) -> Disturbances:
    """The kicks, arm pushes, supply-pressure drop and set point of ``study.scenarios``."""
    sc = study.scenarios
    supply = reference = None
    t = np.arange(config.n_ticks) / config.step.tick_rate
    if sc.supply_drop is not None:
        at, p_src = sc.supply_drop
        supply = jnp.where(jnp.asarray(t) >= at, p_src, jnp.nan)
    if sc.setpoint is not None:
        reference = jnp.asarray(sc.setpoint.at(t))
    kicks, pushes = kicks_for(study, config), _impulses(study, config, sc.push)
    return Disturbances(kicks, pushes, supply, reference)


def set_point_moves(study: Study, rate: float) -> tuple[tuple[int, float], ...]:
    """(tick, new alpha_ref [rad]) of each move of the study's set point (metrics windows)."""
    sc = study.scenarios.setpoint
    return () if sc is None else tuple((int(round(t * rate)), a) for t, a in sc.moves())


def source_pressure(supply, plant: PlantParams):
    """(n_ticks,) source pressure [Pa] of ``plant`` under ``supply`` (:class:`Disturbances`):
    its own p_src until the drop; None without one."""
    if supply is None:
        return None
    return jnp.where(jnp.isnan(supply), plant.supply.p_src, supply)


@partial(jax.jit, static_argnames=("config",))
def _batch_traces(plants, pressure, outer, s0, keys, scenario: Disturbances, config):
    def one(plant, key):
        noise = jax.random.normal(key, (config.n_ticks, 5), dtype=jnp.float64)
        tr = simulate_closed_loop(
            plant, pressure, outer, s0, noise, scenario.kicks, config,
            pushes=scenario.pushes, supply=source_pressure(scenario.supply, plant),
            reference=scenario.reference,
        )  # fmt: skip
        return tr.x, tr.duty, tr.p_des, tr.u, tr.status

    return jax.vmap(one)(plants, keys)


@partial(jax.jit, static_argnames=("windows", "p0", "alpha_limit", "p_limit"))
def _batch_metrics(x, duty, p_des, status, windows, p0, alpha_limit, p_limit):
    def one(x_, duty_, p_des_, status_):
        m = run_metrics(x_, duty_, p_des_, windows, p0=p0, alpha_limit=alpha_limit, p_limit=p_limit)
        m["status"] = status_.astype(jnp.float64)
        return m

    return jax.vmap(one)(x, duty, p_des, status)


@dataclass(frozen=True)
class Evaluation:
    """Per-run metrics (``runs.labels`` order) and the trace of the first run (nominal plant)."""

    metrics: dict[str, np.ndarray]
    trace: dict[str, np.ndarray]


def evaluate_candidate(
    study: Study, candidate: Candidate, runs: RunSet, labels: list[tuple[int, int]] | None = None
) -> Evaluation:
    """Simulate one candidate over a run set (one vmapped call) and compute its metrics;
    ``labels``: the (seed, plant index) runs of one task (``synthesis.tasks``), all by
    default. Metrics and trace follow ``labels`` order (the trace: its first run)."""
    config = loop_config(study)
    outer = outer_controller(candidate, study.plant)
    plants = [plant_for(candidate, p) for p in runs.plants]
    pressure = pressure_loop(candidate, study.plant)
    labels = runs.labels if labels is None else labels
    batch = stack([plants[i] for _, i in labels])
    keys = jnp.stack([jax.random.PRNGKey(s) for s, _ in labels])
    s0 = initial_state(study.plant, config.step, xp=jnp, beta=study.scenarios.beta0)
    scenario = disturbances(study, config)
    x, duty, p_des, u, status = _batch_traces(batch, pressure, outer, s0, keys, scenario, config)
    windows = MetricWindows(
        rate=config.step.tick_rate,
        n_ticks=config.n_ticks,
        disturbance_ticks=tuple(int(round(t * 200)) for t in study.scenarios.disturbance_times),
        moves=set_point_moves(study, config.step.tick_rate),
    )
    metrics = _batch_metrics(
        x,
        duty,
        p_des,
        status,
        windows,
        float(study.plant.gas.p0),
        float(study.plant.arm.alpha_stop),
        float(pressure.p_max),
    )
    x0, p0_des = np.asarray(x[0]), np.asarray(p_des[0])
    trace = {
        "t": np.arange(1, x0.shape[0] + 1) / config.step.tick_rate,
        "alpha": x0[:, ALPHA],
        "beta": x0[:, BETA],
        "p_a": x0[:, P_A],
        "p_b": x0[:, P_B],
        "p_a_des": p0_des[:, 0],
        "p_b_des": p0_des[:, 1],
        "u": np.asarray(u[0]),
    }
    if scenario.reference is not None:
        trace["alpha_ref"] = np.asarray(scenario.reference)
    return Evaluation({k: np.asarray(v) for k, v in metrics.items()}, trace)
