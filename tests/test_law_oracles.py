"""Oracles for parts of the pressure loop that no other test pins (found by mutation testing
of runtime/control/pressure.py): the arm-rate estimate and the default set-point bounds."""

import numpy as np
import pytest

from runtime import scalarxp
from runtime.control.pressure import default_pressure_params, pressure_init, pressure_update
from runtime.physics.params import reference_params

PLANT = reference_params()
P0, SRC = PLANT.gas.p0, PLANT.supply.p_src


def test_arm_rate_estimate_has_unit_gain_on_a_ramp():
    """The loop differentiates the measured angle and smooths it (dV/dt = dV/dalpha alpha',
    eq. (10)): on a ramp alpha = 0.1 + 2 t sampled at the loop rate the estimate settles at
    2 rad/s. The smoother is first order with pole 1 - k (k of the 32 Hz filter, ~0.37), so
    after 100 ticks the start-up error is below (1 - k)^100 < 1e-19 of it."""
    pr = default_pressure_params(PLANT)
    p_meas = (SRC, 1.5e5, 1.5e5)
    state = pressure_init(pr, p_meas, 0.1, xp=scalarxp)
    for tick in range(1, 101):
        state, _ = pressure_update(pr, state, p_meas, 0.1 + 2.0 * tick / pr.rate, 0.0, xp=scalarxp)
    assert state.alpha_rate == pytest.approx(2.0, rel=1e-12)
    assert state.alpha_prev == pytest.approx(0.1 + 2.0 * 100 / pr.rate, rel=1e-15)


def test_arm_rate_estimate_lags_as_its_first_order_smoother():
    """After a unit step of the angle the raw difference is rate x 1 for one tick, then 0:
    the estimate jumps to k rate and decays by (1 - k) per tick."""
    pr = default_pressure_params(PLANT)
    p_meas = (SRC, 1.5e5, 1.5e5)
    w = np.tan(np.pi * pr.filter_hz / pr.rate)
    k = w / (1.0 + w)
    state = pressure_init(pr, p_meas, 0.0, xp=scalarxp)
    rates = []
    for _ in range(4):
        state, _ = pressure_update(pr, state, p_meas, 1.0, 0.0, xp=scalarxp)
        rates.append(state.alpha_rate)
    expected = [k * pr.rate * (1.0 - k) ** n for n in range(4)]
    assert rates == pytest.approx(expected, rel=1e-12)


def test_default_set_point_bounds():
    """The defaults of ``default_pressure_params`` (workbench assumptions, not the paper's):
    set points at most 3 bar gauge, the source pressure (paper Sec. V: 3 bar), and the bias
    mapping centred at 1 bar gauge."""
    pr = default_pressure_params(PLANT)
    assert pr.p_max == pytest.approx(P0 + 3.0e5, rel=1e-15)
    assert pr.p_bias == pytest.approx(P0 + 1.0e5, rel=1e-15)
