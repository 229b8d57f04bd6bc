"""The one multi-rate schedule (runtime.control.schedule) that both drivers run."""

import jax.numpy as jnp
import numpy as np
import pytest

from runtime import scalarxp
from runtime.control.lqg import lqg_init, lqg_update
from runtime.control.pressure import default_pressure_params
from runtime.control.schedule import inner_tick, lqg_law, mpc_law, outer_tick, schedule_init
from runtime.physics.params import reference_params
from synthesis.lqg import design

PLANT = reference_params()
PRESSURE = default_pressure_params(PLANT, jitter_amp=4000.0)
LAW = design("lqg-aware").law
P0 = PLANT.gas.p0
P_MEAS = (P0 + 3e5, P0 + 0.6e5, P0 + 0.4e5)


def _period(xp, law_xp, delay, alpha=0.02, beta=-0.05):
    """One outer tick and four inner ticks from rest; returns the per-tick inputs."""
    ctrl = schedule_init(PRESSURE, lqg_init(LAW, xp=law_xp), P_MEAS, alpha, xp=xp)
    ctrl, ok = outer_tick(lqg_law, LAW, ctrl, alpha, beta, xp=law_xp)
    us = []
    for phase in range(4):
        ctrl, out = inner_tick(PRESSURE, ctrl, P_MEAS, alpha, phase, delay, xp=xp)
        us.append(float(out.u_total))
    return ctrl, ok, us


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_the_input_takes_effect_after_the_compute_delay(delay):
    ctrl, ok, us = _period(np, np, delay)
    y = np.array([0.02, -0.05, P_MEAS[1] - P_MEAS[2]])  # lqg-aware measures Delta p too
    _, u_direct = lqg_update(LAW, lqg_init(LAW, xp=np), y / LAW.y_scale, xp=np)
    jitter = [u - (0.0 if k < delay else float(u_direct[0])) for k, u in enumerate(us)]
    assert ok is True
    assert np.allclose(np.abs(jitter), 4000.0 / 1e5, rtol=0, atol=1e-12)  # only the jitter left


def test_numpy_jax_and_float_drivers_agree():
    _, _, u_np = _period(np, np, 1)
    _, _, u_jax = _period(jnp, jnp, 1)
    _, _, u_float = _period(scalarxp, np, 1)
    assert np.allclose(u_np, u_jax, rtol=0, atol=1e-12)
    assert np.allclose(u_np, u_float, rtol=0, atol=1e-12)


def test_mpc_law_falls_back_to_the_lqg_input():
    y = np.array([0.02, -0.05, 0.2e5])
    state = lqg_init(LAW, xp=np)
    _, u_lqg, _ = lqg_law(LAW, state, y, xp=np)
    for ok, expect in ((True, 0.123), (False, float(u_lqg))):
        new, u, flag = mpc_law((LAW, lambda x, u_prev, ok=ok: (0.123, ok)), state, y, xp=np)
        assert flag is ok and float(u) == pytest.approx(expect, abs=1e-15)
        assert float(new.u_prev[0]) == pytest.approx(expect, abs=1e-15)


def test_a_law_that_measures_angles_only_gets_the_angles():
    """The paper's LQG measures (alpha, beta), not Delta p (Sec. IV-B): the schedule hands it
    the first two measurements, scaled, whatever the length of its state."""
    paper = design("lqg-paper").law
    assert paper.C.shape[0] == 2 and paper.C.shape[1] > 2
    y = np.array([0.02, -0.05, 0.2e5])
    _, u, ok = lqg_law(paper, lqg_init(paper, xp=np), y, xp=np)
    _, u_direct = lqg_update(paper, lqg_init(paper, xp=np), y[:2] / paper.y_scale, xp=np)
    assert ok is True and float(u) == float(u_direct[0])
