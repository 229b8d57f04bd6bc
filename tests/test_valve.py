"""ISO 6358 flow and the PWM valve models (paper eq. (2), (3), Fig. 4)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from runtime.physics.params import reference_params
from runtime.physics.valve import (
    averaged_open_fraction,
    dead_band_duty,
    iso6358_flow,
    resolved_open_fraction,
)

P = reference_params()
V, GAS = P.valve, P.gas


def flow(p1, p2, xp=np):
    return iso6358_flow(p1, p2, V.C, V.b, V.r_lam, GAS, xp=xp)


@pytest.mark.parametrize("p_up", [4.0e5, 1.0e5, 0.5])
def test_choked_flow_is_iso6358_closed_form(p_up):
    """Any positive upstream pressure, down to a fraction of a pascal: the zero-pressure
    guard of the pressure ratio must not reach into the positive range."""
    expected = V.C * GAS.rho0 * p_up * np.sqrt(GAS.T0 / GAS.T)
    for r in (0.05, 0.2, V.b):
        assert flow(p_up, r * p_up) == pytest.approx(expected, rel=1e-14)
        assert flow(r * p_up, p_up) == pytest.approx(-expected, rel=1e-14)


@pytest.mark.parametrize("p_up", [3.0e5, 0.5])
def test_subsonic_flow_has_the_standard_square(p_up):
    # ISO 6358 subsonic term sqrt(1 - ((r - b)/(1 - b))^2); the seed's eq. (2) drops the square
    r = 0.7
    x = (r - V.b) / (1 - V.b)
    expected = V.C * GAS.rho0 * p_up * np.sqrt(GAS.T0 / GAS.T) * np.sqrt(1 - x**2)
    assert flow(p_up, r * p_up) == pytest.approx(expected, rel=1e-14)


def test_flow_direction_follows_the_pressures():
    assert flow(3e5, 2e5) > 0
    assert flow(2e5, 3e5) == pytest.approx(-flow(3e5, 2e5), rel=1e-15)
    assert flow(2e5, 2e5) == 0.0


@pytest.mark.parametrize("r", [V.b, V.r_lam, 1.0])
def test_flow_is_c1_with_finite_gradient_at_regime_boundaries(r):
    p_up = 3.0e5

    def f(p_down):
        return iso6358_flow(p_up, p_down, V.C, V.b, V.r_lam, GAS, xp=jnp)

    g = jax.grad(f)
    h = 1e-3  # Pa
    left, right = float(g(r * p_up - h)), float(g(r * p_up + h))
    at = float(g(r * p_up))
    assert np.isfinite(at) and np.isfinite(left) and np.isfinite(right)
    scale = V.C * GAS.rho0  # characteristic slope d(mdot)/d(p_down) [kg/(s Pa)]
    assert abs(left - right) <= 1e-3 * scale  # slope continuous across the boundary
    jump = abs(float(f(r * p_up - h)) - float(f(r * p_up + h)))
    assert jump <= 2 * h * max(abs(left), abs(right)) * 1.01 + 1e-18


def test_flow_is_monotone_in_downstream_pressure():
    p_down = np.linspace(0.0, 3.0e5, 3001)
    m = flow(3.0e5, p_down)
    assert np.all(np.diff(m) <= 0)


def test_averaged_dead_band_is_the_straight_line_of_fig4():
    mdot_f0 = np.linspace(0.0, 5e-3, 11)
    line = dead_band_duty(mdot_f0, V)
    assert np.allclose(np.diff(line, 2), 0.0)  # straight line in (dc, mdot_f0)
    below = averaged_open_fraction(line - 1e-9, mdot_f0, V, xp=np)
    above = averaged_open_fraction(line + 1e-9, mdot_f0, V, xp=np)
    assert np.all(below == 0.0)
    assert np.allclose(above, line + 1e-9)  # eq. (3): mdot = dc * mdot_f0 outside S_db


@pytest.mark.parametrize("dc", [0.0, 0.05, 0.2, 0.5, 0.93, 1.0])
@pytest.mark.parametrize("dc_prev", [0.0, 0.5, 1.0])
def test_resolved_pulse_averages_to_eq3(dc, dc_prev):
    """Over a period in steady PWM (dc_prev = dc) the open time is dc*P outside the dead band;
    with another previous duty, the tail of the previous pulse adds exactly its overhang."""
    mdot_f0 = 3e-3
    n = 40
    edges = np.linspace(0.0, 1.0 / V.f_pwm, n + 1)
    frac = resolved_open_fraction(dc, dc_prev, mdot_f0, edges[:-1], edges[1:], V, xp=np)
    mean = frac.mean()
    threshold = dead_band_duty(mdot_f0, V)
    own = dc if dc >= threshold else 0.0
    own_in_period = min(own, 1.0 - threshold) if own > 0 else 0.0
    tail = max(0.0, threshold + dc_prev - 1.0) if dc_prev >= threshold else 0.0
    overlap = max(0.0, tail - threshold) if own > 0 else 0.0
    assert mean == pytest.approx(own_in_period + tail - overlap, abs=1e-12)
    if dc == dc_prev:  # steady PWM: exactly eq. (3)
        assert mean == pytest.approx(own, abs=1e-12)


def test_resolved_fraction_is_continuous_in_duty_outside_the_dead_band():
    mdot_f0 = 2e-3
    edges = np.linspace(0.0, 1.0 / V.f_pwm, 21)
    dcs = np.linspace(dead_band_duty(mdot_f0, V) + 1e-6, 1.0, 2001)
    fr = np.array(
        [resolved_open_fraction(d, d, mdot_f0, edges[:-1], edges[1:], V, xp=np) for d in dcs]
    )
    step = dcs[1] - dcs[0]
    assert np.max(np.abs(np.diff(fr, axis=0))) <= 20 * step * 1.0001  # Lipschitz: no jumps


def test_flow_scales_with_the_iso6358_temperature_factor():
    """ISO 6358: mdot = C rho0 p_up sqrt(T0 / T_up) phi(r); the reference plant has T = T0, so
    the factor is checked with a warmer supply (330 K) in both regimes."""
    warm = dataclasses.replace(GAS, T=330.0)
    factor = np.sqrt(GAS.T0 / 330.0)
    for p_down in (0.5e5, 2.5e5):  # choked, subsonic
        got = iso6358_flow(3e5, p_down, V.C, V.b, V.r_lam, warm, xp=np)
        assert got == pytest.approx(factor * flow(3e5, p_down), rel=1e-14)


def test_dead_band_line_of_the_reference_valve():
    """PLANT.md sec. 2 (assumed): dc < a0 + a1 |mdot_f0| with a0 = 0.04, a1 = 15 s/kg (the
    straight line of paper Fig. 4): at no flow the threshold is a0, at 2 g/s it is 0.07."""
    assert (V.a0, V.a1) == (0.04, 15.0)
    assert dead_band_duty(0.0, V) == 0.04
    assert dead_band_duty(-2e-3, V) == pytest.approx(0.07, rel=1e-14)
    frac = averaged_open_fraction(
        np.array([0.069, 0.071, 0.039, 0.041]), np.array([2e-3, 2e-3, 0.0, 0.0]), V, xp=np
    )
    assert frac.tolist() == [0.0, 0.071, 0.0, 0.041]
    # S_db is the open set dc < a0 + a1 |mdot_f0| (eq. (3)): the line itself opens the valve
    assert averaged_open_fraction(0.04, 0.0, V, xp=np) == 0.04
    assert _mean_open_fraction("resolved", 0.04, 0.04, mdot_f0=0.0) == pytest.approx(
        0.04, abs=1e-15
    )


def _mean_open_fraction(model, dc, dc_prev, mdot_f0=3e-3):
    if model == "averaged":
        return averaged_open_fraction(dc, mdot_f0, V, xp=np)
    edges = np.linspace(0.0, 1.0 / V.f_pwm, 41)
    return resolved_open_fraction(dc, dc_prev, mdot_f0, edges[:-1], edges[1:], V, xp=np).mean()


@pytest.mark.parametrize("model", ["averaged", "resolved"])
def test_duties_beyond_one_saturate(model):
    """A duty above 1 is a valve held open (clipped to 1), below 0 one held shut."""
    full = _mean_open_fraction(model, 1.0, 1.0)
    assert _mean_open_fraction(model, 1.7, 1.7) == pytest.approx(full, abs=1e-15)
    assert _mean_open_fraction(model, 1.0, 1.7) == pytest.approx(full, abs=1e-15)
    # a previous pulse held open runs into this period by at most the switching delay
    tail = _mean_open_fraction(model, 0.0, 1.0)
    assert _mean_open_fraction(model, 0.0, 1.7) == pytest.approx(tail, abs=1e-15)
    assert _mean_open_fraction(model, -0.5, -0.5) == 0.0


def test_flow_at_zero_pressures_is_zero_with_a_finite_gradient():
    """The guard of the pressure ratio: with no pressure on either side nothing flows, without
    a 0/0 (numpy would warn, which this suite turns into an error) and with a finite slope."""
    assert flow(0.0, 0.0) == 0.0
    grad = jax.grad(lambda p: iso6358_flow(p, 0.0, V.C, V.b, V.r_lam, GAS, xp=jnp))(0.0)
    assert np.isfinite(float(grad))
