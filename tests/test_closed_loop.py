"""The closed loop in jax at the true rates: balancing, PLANT.md finding 2, batching, gradients."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from runtime.control.pressure import default_pressure_params
from runtime.physics.params import reference_params
from runtime.physics.plant import ALPHA, BETA, StepConfig, initial_state
from synthesis.candidates import outer_controller
from synthesis.closed_loop import LoopConfig, lqg_outer, simulate_closed_loop, standard_noise
from synthesis.lqg import design
from synthesis.study import Candidate

PLANT = reference_params()


def run(law, *, seconds=20.0, jitter=0.0, seed=0, plant=PLANT, pwm="averaged", outer=None):
    config = LoopConfig(step=StepConfig(pwm=pwm), n_outer=int(seconds * 50))
    pressure = default_pressure_params(plant, jitter_amp=jitter)
    s0 = initial_state(plant, config.step, xp=jnp, beta=np.radians(5.0))  # beta0 = 5 deg
    noise = standard_noise(jax.random.PRNGKey(seed), config)
    kicks = jnp.zeros(config.n_ticks)
    sim = jax.jit(lambda o: simulate_closed_loop(plant, pressure, o, s0, noise, kicks, config))
    return sim(lqg_outer(law) if outer is None else outer)


@pytest.mark.slow
def test_pressure_aware_lqg_balances_the_nonlinear_plant_for_20_s():
    """Pressure-aware LQG (inner loop tau_p = 20 ms and delay in the model) from beta0 = 5 deg
    with the paper's jitter (0.04 bar, Sec. V-B), resolved PWM."""
    law = design("lqg-aware", u_max=3.0, delay=0.016).law
    trace = run(law, jitter=0.04e5, pwm="resolved")
    beta = np.asarray(trace.x)[:, BETA]
    assert int(trace.status) == 0
    assert np.max(np.abs(beta)) < np.radians(30.0)


@pytest.mark.slow
def test_mpc_balances_the_nonlinear_plant_for_20_s():
    """MPC over the pressure-limited model (input bounds from eq. (15), rate bound from the
    valve capacity, soft |alpha| bound), on the pressure-aware LQG's estimate, from 5 deg."""
    outer = outer_controller(Candidate(name="mpc", design="mpc"), PLANT)
    trace = run(None, outer=outer)
    beta = np.asarray(trace.x)[:, BETA]
    assert int(trace.status) == 0
    assert np.max(np.abs(beta)) < np.radians(30.0)
    assert np.max(np.abs(np.asarray(trace.u))) <= 3.0 + 1e-9  # input bounds, eq. (15)


@pytest.mark.slow
def test_paper_lqg_at_50hz_falls_behind_the_real_inner_loop():
    """PLANT.md finding 2, confirmed on the nonlinear plant: the discrete paper LQG (designed
    for an instantaneous inner loop) loses the pendulum when the pressure loop has
    tau_p = 20 ms and the arm a 6 ms delay; the pressure-aware design keeps it up."""
    paper = run(design("lqg-paper", u_max=3.0).law, seconds=6.0)
    aware = run(design("lqg-aware", u_max=3.0, delay=0.016).law, seconds=6.0)
    assert np.max(np.abs(np.asarray(paper.x)[:, BETA])) > np.pi / 2
    assert np.max(np.abs(np.asarray(aware.x)[:, BETA])) < np.radians(30.0)


@pytest.mark.slow
def test_closed_loop_vmaps_over_seeds_and_plants():
    law = design("lqg-aware", u_max=3.0, delay=0.016).law
    config = LoopConfig(n_outer=50)
    pressure = default_pressure_params(PLANT)
    s0 = initial_state(PLANT, config.step, xp=jnp, beta=np.radians(5.0))
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    noise = jax.vmap(lambda k: standard_noise(k, config))(keys)
    ks = jnp.asarray([1.6e-5, 1.86e-5, 2.1e-5])
    plants = jax.tree_util.tree_map(lambda a: jnp.full((3,), a), PLANT).replace(**{"arm.k": ks})
    kicks = jnp.zeros(config.n_ticks)

    def one(plant, nz):
        return simulate_closed_loop(plant, pressure, lqg_outer(law), s0, nz, kicks, config).x

    batched = np.asarray(jax.jit(jax.vmap(one))(plants, noise))
    single = np.asarray(jax.jit(one)(PLANT.replace(**{"arm.k": 2.1e-5}), noise[2]))
    assert batched.shape == (3, config.n_ticks, single.shape[-1])
    assert np.max(np.abs(batched[2] - single)) <= 1e-10 * np.max(np.abs(single))
    assert np.ptp(batched[:, -1, ALPHA]) > 0  # the members differ


@pytest.mark.slow
def test_closed_loop_is_differentiable_in_the_controller_gain():
    """d(cost)/dK by reverse mode against a central difference (short horizon, no noise)."""
    law = design("lqg-aware", u_max=3.0, delay=0.016).law
    config = LoopConfig(n_outer=10)
    pressure = default_pressure_params(PLANT)
    s0 = initial_state(PLANT, config.step, xp=jnp, beta=np.radians(5.0))
    noise = jnp.zeros((config.n_ticks, 5))
    kicks = jnp.zeros(config.n_ticks)

    def cost(scale):
        scaled = dataclasses.replace(law, K=law.K * scale)
        x = simulate_closed_loop(PLANT, pressure, lqg_outer(scaled), s0, noise, kicks, config).x
        return jnp.mean(x[:, BETA] ** 2)

    g = float(jax.jit(jax.grad(cost))(1.0))
    h = 1e-5
    forward = jax.jit(cost)
    fd = (float(forward(1.0 + h)) - float(forward(1.0 - h))) / (2 * h)
    assert np.isfinite(g) and g != 0.0
    assert g == pytest.approx(fd, rel=1e-3)
