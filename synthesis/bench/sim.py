"""``synthesize bench sim``: simulator throughput, one run, same physics in three engines.

Engines: the jitted JAX rollout at batch 1, 64 and 1024; the same plant code with numpy
vectorised over the batch (a Python loop over sub-steps); and a loop of scipy
``solve_ivp`` calls (RK45, one call per 200 Hz tick because the duties are piecewise
constant) on the same right-hand side. Throughput is quoted as integrator sub-steps per
second: trajectories x simulated time / dt per wall-clock second (for scipy, the
equivalent number of our fixed sub-steps). All engines run averaged PWM with the
transport delay set to zero, so they integrate exactly the same ODE; compile time is
reported apart. ``grad_over_forward`` is reverse-mode gradient time over forward time (gradient with
respect to ``GRAD_PARAMETERS``).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp

from runtime.cliutil import add_json_flag, integer, number, print_json, seed
from runtime.physics.params import reference_params
from runtime.physics.plant import (
    ALPHA,
    StepConfig,
    advance_tick_unrolled,
    initial_state,
    plant_rhs,
    restriction_flows,
)
from runtime.physics.valve import averaged_open_fraction
from synthesis.pytrees import register_pytrees
from synthesis.simulate import rollout

register_pytrees()  # PlantParams and the law parameters as pytrees


def add_arguments(parser) -> None:
    parser.add_argument(
        "--seconds",
        type=number(0.0, 3600.0, "s", open_lo=True),
        default=10.0,
        help="simulated time per jax run [s]",
    )
    parser.add_argument(
        "--numpy-seconds",
        type=number(0.0, 3600.0, "s", open_lo=True),
        default=0.1,
        help="simulated time, numpy [s]",
    )
    parser.add_argument(
        "--scipy-seconds",
        type=number(0.0, 3600.0, "s", open_lo=True),
        default=0.5,
        help="simulated time, scipy [s]",
    )
    parser.add_argument(
        "--grad-seconds",
        type=number(0.0, 3600.0, "s", open_lo=True),
        default=2.0,
        help="simulated time, gradient [s]",
    )
    parser.add_argument("--batches", type=integer(1, 1 << 20), nargs="+", default=[1, 64, 1024])
    parser.add_argument("--grad-batch", type=integer(1, 1 << 16), default=256)
    parser.add_argument("--seed", type=seed, default=0)
    add_json_flag(parser)


def _duties(rng: np.random.Generator, batch: int, n_ticks: int) -> np.ndarray:
    """Antagonistic sinusoidal duties (batch, n_ticks, 4), random frequency and phase."""
    t = np.arange(n_ticks) / 200.0
    f = rng.uniform(0.3, 2.0, size=(batch, 1))
    phase = rng.uniform(0, 2 * np.pi, size=(batch, 1))
    u = 0.15 * np.sin(2 * np.pi * f * t[None, :] + phase)
    base = np.array([0.25, 0.15, 0.25, 0.15])
    sign = np.array([1.0, -1.0, -1.0, 1.0])
    return np.clip(base + sign * u[..., None], 0.0, 1.0)


def _jax_runner(params, config):
    def one(s, d):
        return rollout(params, s, d, config).x[-1]

    return jax.jit(jax.vmap(one))


def _batched_state(params, config, batch):
    s = initial_state(params, config, xp=jnp, beta=np.pi - 0.1)
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (batch,) + a.shape), s)


def _time_jax(params, config, duties) -> tuple[float, float]:
    """(compile seconds, best-of-2 run seconds) of a vmapped rollout."""
    run = _jax_runner(params, config)
    state = _batched_state(params, config, duties.shape[0])
    d = jnp.asarray(duties)
    t0 = time.perf_counter()
    compiled = run.lower(state, d).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        compiled(state, d).block_until_ready()
        times.append(time.perf_counter() - t0)
    return compile_s, min(times)


def _time_numpy(params, config, duties) -> float:
    state = initial_state(params, config, xp=np, beta=np.pi - 0.1, batch=(duties.shape[0],))
    t0 = time.perf_counter()
    for k in range(duties.shape[1]):
        state = advance_tick_unrolled(params, state, duties[:, k], config, xp=np)
    return time.perf_counter() - t0


def _time_scipy(params, config, duties) -> float:
    """One solve_ivp call per tick for each trajectory (sequential loop)."""
    state = initial_state(params, config, xp=np, beta=np.pi - 0.1)
    t0 = time.perf_counter()
    for traj in duties:
        x = state.x.copy()
        for duty in traj:

            def f(_t, xs, duty=duty):
                mdot_f0 = np.abs(restriction_flows(params, xs[0], xs[1], xp=np)[:4])
                frac = averaged_open_fraction(duty, mdot_f0, params.valve, xp=np)
                return plant_rhs(params, xs, frac, xs[0] - xs[1], xp=np, dt=0.0)

            x = solve_ivp(f, (0.0, 1.0 / 200.0), x, method="RK45", rtol=1e-6, atol=1e-9).y[:, -1]
    return time.perf_counter() - t0


GRAD_PARAMETERS = ("arm.k", "arm.omega0", "valve.C", "bladder.V0")


def _time_gradient(params, config, duties) -> tuple[float, float]:
    """(forward s, gradient s), best of 3, of a scalar cost of the batch with respect to
    the continuous plant parameters an identification or tuning would adjust."""
    state = _batched_state(params, config, duties.shape[0])
    d = jnp.asarray(duties)
    values = {k: params.as_dict()[k] for k in GRAD_PARAMETERS}

    def cost(v):
        p = params.replace(**v)
        xs = jax.vmap(lambda s, dd: rollout(p, s, dd, config).x)(state, d)
        return jnp.mean(xs[..., ALPHA] ** 2)

    fwd = jax.jit(cost)
    grad = jax.jit(jax.grad(cost))
    fwd(values).block_until_ready()
    jax.block_until_ready(grad(values))
    t_fwd, t_grad = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        fwd(values).block_until_ready()
        t_fwd.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        jax.block_until_ready(grad(values))
        t_grad.append(time.perf_counter() - t0)
    return min(t_fwd), min(t_grad)


def run(args) -> int:
    params = reference_params().replace(**{"arm.delay": 0.0})
    config = StepConfig(pwm="averaged")
    rng = np.random.default_rng(args.seed)
    steps_per_s = config.tick_rate * config.substeps
    rows, summary = [], {"substeps_per_tick": config.substeps, "dt_s": config.dt}
    n_ticks = int(round(args.seconds * config.tick_rate))
    jax_rate = {}
    for batch in args.batches:
        compile_s, run_s = _time_jax(params, config, _duties(rng, batch, n_ticks))
        jax_rate[batch] = batch * args.seconds * steps_per_s / run_s
        rows.append((f"jax batch {batch}", batch, args.seconds, run_s, jax_rate[batch], compile_s))
    big = max(args.batches)
    np_ticks = max(1, int(round(args.numpy_seconds * config.tick_rate)))
    np_s = _time_numpy(params, config, _duties(rng, big, np_ticks))
    np_rate = big * np_ticks / config.tick_rate * steps_per_s / np_s
    rows.append((f"numpy batch {big}", big, np_ticks / config.tick_rate, np_s, np_rate, 0.0))
    sp_ticks = max(1, int(round(args.scipy_seconds * config.tick_rate)))
    sp_traj = 2
    sp_s = _time_scipy(params, config, _duties(rng, sp_traj, sp_ticks))
    sp_rate = sp_traj * sp_ticks / config.tick_rate * steps_per_s / sp_s
    rows.append(("scipy solve_ivp loop", sp_traj, sp_ticks / config.tick_rate, sp_s, sp_rate, 0.0))
    g_ticks = int(round(args.grad_seconds * config.tick_rate))
    t_fwd, t_grad = _time_gradient(params, config, _duties(rng, args.grad_batch, g_ticks))
    summary.update(
        {
            "engines": [
                {
                    "engine": r[0],
                    "batch": r[1],
                    "sim_seconds": r[2],
                    "wall_s": r[3],
                    "substeps_per_s": r[4],
                    "compile_s": r[5],
                }
                for r in rows
            ],
            "ratio_vs_scipy": jax_rate[big] / sp_rate,
            "ratio_vs_numpy": jax_rate[big] / np_rate,
            "grad_over_forward": t_grad / t_fwd,
            "grad_batch": args.grad_batch,
            "grad_forward_s": t_fwd,
            "grad_s": t_grad,
        }
    )
    if args.json:
        print_json(summary)
        return 0
    print(
        f"{'engine':24s} {'batch':>6s} {'sim s':>7s} {'wall s':>8s} "
        f"{'substeps/s':>12s} {'compile s':>9s}"
    )
    for r in rows:
        print(f"{r[0]:24s} {r[1]:6d} {r[2]:7.2f} {r[3]:8.3f} {r[4]:12.3e} {r[5]:9.2f}")
    print(f"ratio vs scipy (batch {big}): {summary['ratio_vs_scipy']:.1f}   target >= 50")
    print(f"ratio vs numpy (batch {big}): {summary['ratio_vs_numpy']:.1f}   target >= 3")
    print(
        f"gradient / forward (batch {args.grad_batch}): "
        f"{summary['grad_over_forward']:.2f}   target <= 8"
    )
    return 0
