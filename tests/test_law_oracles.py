"""Oracles for parts of the laws that no other test pins (found by mutation testing of
runtime/control/): the pressure loop's arm-rate estimate, start, jitter path, eq. (15) and
default bounds; the LQG saturation check."""

import dataclasses

import numpy as np
import pytest

from runtime import scalarxp
from runtime.control.lqg import LqgParams, validate_lqg_params
from runtime.control.pressure import (
    default_pressure_params,
    flow_duties,
    pressure_init,
    pressure_update,
    set_points,
)
from runtime.errors import ConfigError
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


def test_loop_starts_at_the_first_measurement_at_rest():
    """pressure_init: the filters hold the first pressures, the rate estimate is 0 and the
    tick counter (the jitter's clock) starts at 0, whatever the first angle."""
    pr = default_pressure_params(PLANT)
    state = pressure_init(pr, (SRC, 1.7e5, 1.2e5), 0.3, xp=scalarxp)
    assert state.p_in == state.p_filt == (1.7e5, 1.2e5)
    assert (state.alpha_prev, state.alpha_rate, state.tick) == (0.3, 0.0, 0.0)


def test_jitter_rides_on_the_outer_input_through_the_loop():
    """Paper Sec. V-B: the binary jitter (0.04 bar, 60 flips per second) is added on top of
    the control signal: through one second of ticks u_total = u + jitter, starting at +A,
    with 59 sign changes within the second (sampled at 200 Hz)."""
    pr = default_pressure_params(PLANT, jitter_amp=0.04e5)
    p_meas, u = (SRC, 1.5e5, 1.5e5), 0.3
    state = pressure_init(pr, p_meas, 0.0, xp=scalarxp)
    totals = []
    for _ in range(int(pr.rate)):
        state, out = pressure_update(pr, state, p_meas, 0.0, u, xp=scalarxp)
        totals.append(out.u_total)
    jitter = np.array(totals) - u
    assert jitter[0] == pytest.approx(0.04, rel=1e-12)  # 0.04 bar in units of p_bar = 1 bar
    assert np.allclose(np.abs(jitter), 0.04, rtol=1e-12)
    assert np.count_nonzero(np.diff(np.sign(jitter))) == 59
    assert state.tick == pr.rate


def test_eq15_set_points_are_exact():
    """Eq. (15): p_A = max(p0, p0 + p_bar u), p_B = max(p0, p0 - p_bar u), to the last digit
    (no offset, the ambient floor exactly p0)."""
    pr = default_pressure_params(PLANT)
    for u, (p_a, p_b) in ((-1.0, (P0, P0 + 1e5)), (0.0, (P0, P0)), (0.5, (P0 + 0.5e5, P0))):
        got = set_points(pr, u, xp=scalarxp)
        assert got == (p_a, p_b)


def test_lqg_saturation_must_be_positive():
    """validate_lqg_params: u_max is a positive bound (inf for none); 0.5 (half a bar) is a
    valid bound, 0 is refused, naming lqg.u_max."""
    n, m, p = 4, 1, 2
    good = LqgParams(
        A_d=np.eye(n),
        B_d=np.ones((n, m)),
        C=np.ones((p, n)),
        K=np.ones((m, n)),
        L=np.ones((n, p)),
        u_max=np.array([0.5]),
        y_scale=np.ones(p),
        u_scale=np.full(m, 1e5),
        dt=0.02,
    )
    validate_lqg_params(good)
    with pytest.raises(ConfigError, match="lqg.u_max"):
        validate_lqg_params(dataclasses.replace(good, u_max=np.array([0.0])))


@pytest.mark.parametrize("xp", [np, scalarxp])
def test_a_valve_through_which_nothing_can_flow_is_not_pulsed(xp):
    """Eq. (11)-(13): the inlet of a bladder at supply pressure, and the exhaust of one at
    ambient, get duty 0 however much flow is asked of them (a valve pulsed against no
    pressure difference only heats up), while the other valve of the pair still works."""
    pr = default_pressure_params(PLANT)
    for mdot in (1e-3, 1.0):
        inlet, exhaust = flow_duties(pr, mdot, SRC, SRC, xp=xp)
        assert float(inlet) == 0.0 and float(exhaust) == 0.0
        inlet, exhaust = flow_duties(pr, -mdot, P0, SRC, xp=xp)
        assert float(inlet) == 0.0 and float(exhaust) == 0.0
    inlet, exhaust = flow_duties(pr, 1.0, 1.5e5, SRC, xp=xp)
    assert float(inlet) == 1.0 and float(exhaust) == 0.0
