"""Gradient-based tuning through the differentiable closed-loop simulation.

Tuned parameters theta: log-diagonal LQR weights (log_q: 4, log_r: 1), the jitter
amplitude and the inner-loop time constant tau_p. The LQR gain is recomputed inside the
differentiated function by a structure-preserving doubling solver of the discrete
algebraic Riccati equation (:func:`dare`, unrolled, so ``jax.grad`` flows through it);
the Kalman gain stays that of the base design. The cost is the expected closed-loop
cost over the train seeds and plant draws (a short horizon, disturbances included):
mean beta^2 / (1 deg)^2 + var(alpha) / (2 deg)^2 over the metrics' steady window (where
alpha p2p is measured), plus a penalty on air use: a hinge on the air rate above an
absolute air budget, else a price per gram.

Each Adam step's cost and gradient are tasks, as the evaluation's are (``synthesis.tasks``):
the batch in chunks of the study's ``runs_per_task`` (the last padded, the padding masked
out), each chunk one :func:`gradient_task` returning the sums of its runs' costs and
gradients; the client adds them in task order, divides by the batch size and takes the
step. In-process and on a cluster the chunks and their order are the same, and so is the
tuning, bit for bit. A process builds the jitted program of a chunk once per (study, base,
chunk size) and reuses it every step.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from runtime.physics.params import PlantParams
from runtime.physics.plant import ALPHA, BETA, M_SRC, initial_state
from synthesis.candidates import outer_design, plant_for, pressure_loop, weights
from synthesis.closed_loop import lqg_outer, simulate_closed_loop
from synthesis.evaluate import RunSet, disturbances, loop_config, source_pressure, stack
from synthesis.metrics import MetricWindows
from synthesis.study import Candidate, Study
from synthesis.tasks import (
    DEFAULT_RUNS_PER_TASK,
    Executor,
    Task,
    TaskFailure,
    in_process,
    padded,
    split,
    study_key,
    task_inputs,
)

DOUBLING_STEPS = 40  # quadratic convergence: far more than enough for these models
AIR_WEIGHT = 0.5  # cost per gram of air over the horizon (no absolute air budget)
BUDGET_WEIGHT = 50.0  # cost per unit relative excess of the air rate over the budget
BETA_REF, ALPHA_REF = math.radians(1.0), math.radians(2.0)


def dare(a, b, q, r, *, steps: int = DOUBLING_STEPS):
    """Stabilising solution P of P = A'PA - A'PB (R + B'PB)^-1 B'PA + Q (jax, differentiable).

    Structure-preserving doubling: A_{k+1} = A_k W^-1 A_k, G_{k+1} = G_k + A_k W^-1 G_k A_k',
    H_{k+1} = H_k + A_k' H_k W^-1 A_k with W = I + G_k H_k, from A_0 = A, G_0 = B R^-1 B',
    H_0 = Q; H_k converges to P.
    """
    eye = jnp.eye(a.shape[0])
    g = b @ jnp.linalg.solve(r, b.T)

    def body(_, carry):
        ak, gk, hk = carry
        w = eye + gk @ hk
        w_a, w_g = jnp.linalg.solve(w, ak), jnp.linalg.solve(w, gk)
        return ak @ w_a, gk + ak @ w_g @ ak.T, hk + ak.T @ hk @ w_a

    _, _, p = jax.lax.fori_loop(0, steps, body, (a, g, q))
    return 0.5 * (p + p.T)


def dlqr_gain(a, b, q, r, *, steps: int = DOUBLING_STEPS):
    """K = (R + B'PB)^-1 B'PA with P from :func:`dare` (u = -K x)."""
    p = dare(a, b, q, r, steps=steps)
    return jnp.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)


def _extended_weights(log_q, log_r, n: int, dt: float):
    """The design's discrete weights for theta: Q (4) extended with the aware design's
    Delta-p weight 0.1 and zeros up to n states, times dt; R times dt."""
    q4 = jnp.exp(log_q)
    extra = jnp.zeros(n - 4).at[0].set(0.1) if n > 4 else jnp.zeros(0)
    return jnp.diag(jnp.concatenate([q4, extra])) * dt, jnp.exp(log_r) * jnp.eye(1) * dt


def initial_theta(candidate: Candidate) -> dict[str, jnp.ndarray]:
    q, r = weights(candidate)
    return {
        "log_q": jnp.log(jnp.diag(jnp.asarray(q))),
        "log_r": jnp.log(jnp.asarray(r[0, 0])),
        "jitter_amp": jnp.asarray(candidate.jitter_amp / 1e4),  # in units of 0.1 bar
        "tau_p": jnp.asarray(candidate.tau_p * 100.0),  # in units of 10 ms
    }


def _run_costs(
    study: Study, base: Candidate
) -> Callable[[dict, PlantParams, jnp.ndarray], jnp.ndarray]:
    """``costs(theta, plants, keys)``: the tuning cost of each run (plants stacked on a
    leading axis of n, ``keys`` (n, 2) their PRNG keys) -> (n,), as a jax function.

    Per run, over the steady window of the metrics (``MetricWindows.steady_start``: 1.5 s
    after the last kick within the horizon, else its second half; where alpha p2p is
    measured): mean beta^2 / (1 deg)^2 + var(alpha) / (2 deg)^2 (a smooth surrogate of
    the limit cycle: p2p = 2 sqrt(2) sigma for a sine), plus the air term over the whole
    horizon: with an absolute air budget, BUDGET_WEIGHT times the relative excess of the
    run's air rate over it (0 within the budget); otherwise AIR_WEIGHT per gram.
    """
    tuning = study.tuning
    config = loop_config(study, duration=tuning.horizon)
    law0 = outer_design(base).law
    n = law0.A_d.shape[0]
    s0 = initial_state(study.plant, config.step, xp=jnp, beta=study.scenarios.beta0)
    scenario = disturbances(study, config)
    pressure0 = pressure_loop(base, study.plant)
    budget = study.selection.air_budget  # kg/s or None
    kicks_in = [t for t in study.scenarios.disturbance_times if t < tuning.horizon]
    late = MetricWindows(
        rate=config.step.tick_rate,
        n_ticks=config.n_ticks,
        disturbance_ticks=tuple(int(round(t * config.step.tick_rate)) for t in kicks_in),
    ).steady_start

    def air_term(m_src):
        if budget is None:
            return AIR_WEIGHT * 1e3 * m_src
        return BUDGET_WEIGHT * jax.nn.relu(m_src / tuning.horizon / budget - 1.0)

    def costs(theta, plants, keys):
        q_d, r_d = _extended_weights(theta["log_q"], theta["log_r"], n, law0.dt)
        law = dataclasses.replace(
            law0, K=dlqr_gain(jnp.asarray(law0.A_d), jnp.asarray(law0.B_d), q_d, r_d)
        )
        pressure = dataclasses.replace(
            pressure0,
            jitter_amp=jnp.abs(theta["jitter_amp"]) * 1e4,
            tau_p=jnp.abs(theta["tau_p"]) / 100.0,
        )

        def one(plant, key):
            noise = jax.random.normal(key, (config.n_ticks, 5), dtype=jnp.float64)
            x = simulate_closed_loop(
                plant, pressure, lqg_outer(law), s0, noise, scenario.kicks, config,
                pushes=scenario.pushes, supply=source_pressure(scenario.supply, plant),
            ).x  # fmt: skip
            beta_term = jnp.mean(x[late:, BETA] ** 2) / BETA_REF**2
            alpha_term = jnp.var(x[late:, ALPHA]) / ALPHA_REF**2
            return beta_term + alpha_term + air_term(x[-1, M_SRC])

        return jax.vmap(one)(plants, keys)

    return costs


def _batch(base: Candidate, runs: RunSet, labels) -> tuple[PlantParams, jnp.ndarray]:
    """The plants of ``labels`` (seed, plant index into ``runs``), stacked, and their keys."""
    plants = stack([plant_for(base, runs.plants[i]) for _, i in labels])
    return plants, jnp.stack([jax.random.PRNGKey(s) for s, _ in labels])


def tuning_cost(
    study: Study, base: Candidate, runs: RunSet
) -> tuple[Callable[[dict], jnp.ndarray], dict[str, jnp.ndarray]]:
    """The expected tuning cost over the first ``tuning.batch`` train runs (seeds x plant
    draws, in ``runs.labels`` order) as one jax function of theta (the mean of
    :func:`_run_costs`), and theta of ``base``. :func:`tune` computes the same mean as
    tasks (:func:`gradient_task`); this whole-batch form is for studies of the landscape."""
    costs = _run_costs(study, base)
    plants, keys = _batch(base, runs, runs.labels[: study.tuning.batch])
    return lambda theta: jnp.mean(costs(theta, plants, keys)), initial_theta(base)


_PROGRAMS: dict[tuple, Callable] = {}  # this process's jitted chunk programs
MAX_PROGRAMS = 8  # the oldest is dropped beyond this many (studies x bases x chunk sizes)


def _chunk_program(study: Study, base: Candidate, size: int) -> Callable:
    """The jitted ``value_and_grad`` of a chunk's masked cost sum, ``(theta, plants, keys,
    mask) -> (sum, grad)``, built once per (study, base, chunk size) in this process (a
    worker's steps reuse it: no retracing; its compilation persists through the jax
    cache set up by ``synthesis.cluster.worker_task``)."""
    key = (study_key(study, size), base, size)
    if key not in _PROGRAMS:
        costs = _run_costs(study, base)

        def chunk_sum(theta, plants, keys, mask):
            return jnp.sum(jnp.where(mask, costs(theta, plants, keys), 0.0))

        if len(_PROGRAMS) >= MAX_PROGRAMS:
            del _PROGRAMS[next(iter(_PROGRAMS))]
        _PROGRAMS[key] = jax.jit(jax.value_and_grad(chunk_sum))
    return _PROGRAMS[key]


@dataclasses.dataclass(frozen=True)
class GradientResult:
    """A chunk's sum of run costs, the sum of their gradients (theta's keys, numpy) and
    its wall time [s] where it ran."""

    value: float
    grad: dict[str, np.ndarray]
    seconds: float


def gradient_task(
    study: Study, base: Candidate, runs: RunSet, task: Task, theta: dict[str, np.ndarray]
) -> GradientResult:
    """The cost and gradient sums of one tuning chunk at ``theta`` (a worker's task; the
    padded runs masked out of both sums). ``runs``: the chunk's plants only
    (``synthesis.tasks.task_inputs``)."""
    from synthesis.jaxsetup import enable_float64

    enable_float64()
    t0 = time.perf_counter()
    plants, keys = _batch(base, runs, padded(task))
    mask = jnp.arange(task.size) < len(task.labels)
    value, grad = _chunk_program(study, base, task.size)(
        {k: jnp.asarray(v) for k, v in theta.items()}, plants, keys, mask
    )
    grad = {k: np.asarray(g) for k, g in grad.items()}
    return GradientResult(float(value), grad, time.perf_counter() - t0)


class TuningFailed(Exception):
    """A chunk of a tuning step raised: the base cannot be tuned; ``failures`` name them
    (their inputs with the step and theta)."""

    def __init__(self, failures: list[TaskFailure]):
        super().__init__(f"{len(failures)} tuning task(s) failed")
        self.failures = failures


def tuning_tasks(study: Study, base: Candidate, runs: RunSet, runs_per_task: int) -> list[Task]:
    """A step's chunks: the first ``tuning.batch`` runs of ``runs`` (``labels`` order) in
    tasks of ``runs_per_task`` (``synthesis.tasks.split``, the last padded), set "tuning"."""
    return split(base.name, "tuning", runs.labels[: study.tuning.batch], runs_per_task)


def chunk_jobs(
    study: Study, base: Candidate, runs: RunSet, tasks: list[Task], theta: dict
) -> list[tuple[Task, tuple]]:
    """``(task, gradient_task arguments)`` of each chunk at ``theta`` (sent as numpy)."""
    sent = {k: np.asarray(v) for k, v in theta.items()}
    return [(t, (*task_inputs(study, {base.name: base}, {t.which: runs}, t), sent)) for t in tasks]


def _value_and_grad(
    study: Study, base: Candidate, runs: RunSet, tasks: list[Task], executor: Executor, theta,
    step: int,
) -> tuple[float, dict[str, np.ndarray]]:  # fmt: skip
    """The batch mean cost and gradient at ``theta``: every chunk through ``executor``,
    summed in task order, divided by the batch's runs."""
    jobs = chunk_jobs(study, base, runs, tasks, theta)
    done, failures = {}, []
    for task, outcome in executor(gradient_task, jobs):
        if isinstance(outcome, TaskFailure):
            shown = {k: np.asarray(v).tolist() for k, v in theta.items()}
            failures.append(
                dataclasses.replace(
                    outcome, inputs={**outcome.inputs, "step": step, "theta": shown}
                )
            )
        else:
            done[task] = outcome
    if failures:
        order = {t.name: i for i, t in enumerate(tasks)}
        raise TuningFailed(sorted(failures, key=lambda f: order[f.name]))
    parts = [done[t] for t in tasks]
    n = sum(len(t.labels) for t in tasks)
    value, grad = parts[0].value, parts[0].grad
    for p in parts[1:]:
        value, grad = value + p.value, {k: grad[k] + p.grad[k] for k in grad}
    return value / n, {k: g / n for k, g in grad.items()}


def tune(
    study: Study,
    base: Candidate,
    runs: RunSet,
    *,
    runs_per_task: int = DEFAULT_RUNS_PER_TASK,
    executor: Executor = in_process,
    on_step: Callable[[], None] | None = None,
) -> tuple[Candidate, list[float]]:
    """Adam on the expected cost over the first ``tuning.batch`` train runs (``runs``,
    ``labels`` order); returns the tuned candidate and the cost history.

    Each step's cost and gradient are tasks (:func:`gradient_task`): the batch cut into
    chunks of ``runs_per_task`` (``synthesis.tasks.split``, the last padded), mapped
    through ``executor``; the chunks' sums are added here in task order, so every
    executor gives the same numbers, bit for bit.

    Raises:
        TuningFailed: a chunk raised (no tuned candidate).
    """
    tuning = study.tuning
    free = set(tuning.parameters)
    tasks = tuning_tasks(study, base, runs, runs_per_task)
    theta = initial_theta(base)
    m = jax.tree_util.tree_map(jnp.zeros_like, theta)
    v = jax.tree_util.tree_map(jnp.zeros_like, theta)
    history, best = [], (math.inf, theta)
    for step in range(1, tuning.iterations + 1):
        value, grad = _value_and_grad(study, base, runs, tasks, executor, theta, step)
        history.append(value)
        if value < best[0]:
            best = (value, theta)
        grad = {
            k: (
                jnp.asarray(g) if k in free and np.all(np.isfinite(g)) else jnp.zeros_like(theta[k])
            )
            for k, g in grad.items()
        }
        m = {k: 0.9 * m[k] + 0.1 * grad[k] for k in theta}
        v = {k: 0.999 * v[k] + 0.001 * grad[k] ** 2 for k in theta}
        theta = {
            k: theta[k]
            - tuning.learning_rate
            * (m[k] / (1 - 0.9**step))
            / (jnp.sqrt(v[k] / (1 - 0.999**step)) + 1e-8)
            for k in theta
        }
        if on_step is not None:
            on_step()
    chosen = best[1]
    tuned = dataclasses.replace(
        base,
        name=f"{base.name}-tuned",
        group="tuned",
        q_log=tuple(float(x) for x in np.asarray(chosen["log_q"])),
        r_log=float(chosen["log_r"]),
        jitter_amp=float(abs(chosen["jitter_amp"])) * 1e4,
        tau_p=float(abs(chosen["tau_p"])) / 100.0,
        design_tau_p=base.design_tau_p if base.design_tau_p is not None else base.tau_p,
    )
    return tuned, history
