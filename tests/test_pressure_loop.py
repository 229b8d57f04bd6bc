"""The 200 Hz pressure loop (paper Sec. IV-A): filter, eq. (10)-(15), jitter, Fig. 8 steps."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from runtime import scalarxp
from runtime.control.pressure import (
    MAPPING_BIAS,
    _lowpass_coefficients,
    default_pressure_params,
    desired_mass_flow,
    flow_duties,
    jitter_value,
    pressure_init,
    pressure_update,
    set_points,
)
from runtime.paper import U_SCALE_PA
from runtime.physics.params import reference_params
from runtime.physics.plant import StepConfig, initial_state
from runtime.physics.valve import dead_band_duty, iso6358_flow
from synthesis.closed_loop import simulate_pressure_schedule

PLANT = reference_params()
PR = default_pressure_params(PLANT)
P0, SRC = PLANT.gas.p0, PLANT.supply.p_src


def test_lowpass_is_3db_down_at_32hz():
    """Paper Sec. IV-A: -3 dB bandwidth of 32 Hz (discrete filter at 200 Hz)."""
    k, a1 = _lowpass_coefficients(PR, xp=np)
    z = np.exp(1j * 2 * np.pi * 32.0 / 200.0)
    gain = abs(k * (1 + 1 / z) / (1 + a1 / z))
    assert gain == pytest.approx(1 / math.sqrt(2), rel=1e-12)
    assert k * 2 / (1 + a1) == pytest.approx(1.0)  # unit DC gain


def test_duty_inverts_the_valve_model_outside_the_dead_band():
    """Eq. (11), (12): dc * mdot_f0 = desired flow; one valve per bladder open."""
    p = 2.0e5
    f_in = iso6358_flow(SRC, p, PLANT.valve.C, PLANT.valve.b, PLANT.valve.r_lam, PLANT.gas, xp=np)
    f_out = iso6358_flow(p, P0, PLANT.valve.C, PLANT.valve.b, PLANT.valve.r_lam, PLANT.gas, xp=np)
    for mdot in (2e-3, -1.5e-3):
        dc_in, dc_out = (d[0] for d in flow_duties(PR, np.array([mdot]), np.array([p]), SRC, xp=np))
        assert (dc_in == 0.0) != (dc_out == 0.0)
        assert (dc_in * f_in if mdot > 0 else -dc_out * f_out) == pytest.approx(mdot, rel=1e-12)


def test_dead_band_duties_are_zeroed():
    """Eq. (13): a duty inside S_db is set to zero."""
    p = 2.0e5
    f_in = iso6358_flow(SRC, p, PLANT.valve.C, PLANT.valve.b, PLANT.valve.r_lam, PLANT.gas, xp=np)
    just_below = 0.99 * dead_band_duty(f_in, PLANT.valve) * f_in
    just_above = 1.01 * dead_band_duty(f_in, PLANT.valve) * f_in

    def duties(mdot):
        return tuple(
            float(d[0]) for d in flow_duties(PR, np.array([mdot]), np.array([p]), SRC, xp=np)
        )

    assert duties(just_below) == (0.0, 0.0)
    assert duties(just_above)[0] > 0.0


def test_no_valve_is_pulsed_when_no_flow_is_possible():
    """An inlet with the bladder at source pressure, or an exhaust at ambient, stays shut."""
    dc_in, dc_out = flow_duties(PR, np.array([1e-3, -1e-3]), np.array([SRC, P0]), SRC, xp=np)
    assert np.all(dc_in == 0.0) and np.all(dc_out == 0.0)


def test_desired_flow_is_eq10_plus_eq14():
    pr = default_pressure_params(PLANT, bypass_on=1.0, c_bypass=3e-9)
    v, dv, p, p_des = 1e-4, 2e-5, 1.5e5, 1.6e5
    gas = PLANT.gas
    expected = (v / (1.0 * 0.02) * (p_des - p) + p * dv) / (gas.R * gas.T) + gas.rho0 * 3e-9 * p
    assert desired_mass_flow(pr, p, p_des, v, dv) == pytest.approx(expected, rel=1e-14)


def test_set_points_follow_eq15_and_the_bias_mapping():
    u = np.array([-1.0, 0.0, 0.5])
    p = set_points(PR, u, xp=np)
    assert np.allclose(p[0], [P0, P0, P0 + 0.5 * U_SCALE_PA])  # eq. (15): max(p0, p0 + p_bar u)
    assert np.allclose(p[1], [P0 + U_SCALE_PA, P0, P0])
    bias = default_pressure_params(PLANT, mapping=MAPPING_BIAS, p_bias=P0 + 1e5)
    pb = set_points(bias, u, xp=np)
    assert np.allclose(pb[0] - pb[1], U_SCALE_PA * u)
    big = np.array(set_points(bias, np.array([10.0]), xp=np))
    assert np.all(big >= P0) and np.all(big <= bias.p_max)


def test_jitter_is_binary_with_60_flips_per_second():
    """Paper Sec. V-B: binary jitter, amplitude 0.04 bar, "switching at 60 Hz" (60 flips/s)."""
    pr = default_pressure_params(PLANT, jitter_amp=0.04e5)
    j = jitter_value(pr, np.arange(200.0), xp=np)
    assert set(np.round(j * U_SCALE_PA, 9)) == {4000.0, -4000.0}
    assert np.count_nonzero(np.diff(np.sign(j))) == 59  # flips within one second, sampled at 200 Hz


def test_numpy_jax_and_scalar_pressure_loops_agree():
    """One law, three namespaces: numpy arrays, jax arrays, and the runtime's floats."""
    rng = np.random.default_rng(3)
    pr = default_pressure_params(PLANT, jitter_amp=4000.0, bypass_on=1.0)
    p_meas = np.column_stack([np.full(50, SRC), rng.uniform(P0, 3e5, (50, 2))])
    alpha, u = rng.uniform(-0.5, 0.5, 50), rng.uniform(-2, 2, 50)
    outs = {}
    for xp, convert in ((np, np.asarray), (jnp, jnp.asarray), (scalarxp, _floats)):
        s = pressure_init(pr, convert(p_meas[0]), float(alpha[0]), xp=xp)
        duties = []
        for k in range(50):
            s, out = pressure_update(pr, s, convert(p_meas[k]), float(alpha[k]), float(u[k]), xp=xp)
            duties.append(np.asarray(out.duty))
        outs[xp.__name__] = np.array(duties)
    assert np.max(np.abs(outs["numpy"] - outs["jax.numpy"])) <= 1e-12
    assert np.max(np.abs(outs["numpy"] - outs["runtime.scalarxp"])) <= 1e-12
    assert np.count_nonzero(outs["numpy"]) > 20


def _floats(row) -> tuple[float, ...]:
    return tuple(float(v) for v in row)


def pressure_steps(bypass: float):
    """Set points of both bladders in 0.1 bar steps from 0 to 1 bar (gauge), 1 s each."""
    plant = PLANT.replace(**{"bypass.enabled": bypass})
    step = StepConfig(pwm="resolved")
    levels = np.repeat(np.arange(11) * 0.1e5, 200) + P0
    p_des = jnp.asarray(np.stack([levels, levels], axis=1))
    noise = jax.random.normal(jax.random.PRNGKey(0), (levels.size, 5))
    s0 = initial_state(plant, step, xp=jnp)
    run = jax.jit(lambda p, pr, s, d, n: simulate_pressure_schedule(p, pr, s, d, n, step))
    x = np.asarray(run(plant, default_pressure_params(plant), s0, p_des, noise).x)
    return np.array(
        [x[200 * i + 150 : 200 * i + 200, 0].mean() - levels[200 * i] for i in range(1, 11)]
    )


@pytest.mark.slow
def test_pressure_steps_fig8_bypass_reduces_the_dead_band_error():
    """Paper Fig. 8 / Sec. V-A: without the bypass the dead band leaves the pressure short of
    each 0.1 bar step, and the bypass improves tracking. Reference plant (PLANT.md
    assumptions, not calibrated): steady errors -0.053 bar at every step without bypass;
    with it -0.017 bar at 0.1-0.2 bar and under 0.01 bar from 0.5 bar up. The paper sees the
    improvement shrink at high pressure; this plant does not (its bypass throttle is
    subsonic, so eq. (14) over- rather than underestimates the leak at low pressure)."""
    without, with_bp = pressure_steps(0.0), pressure_steps(1.0)
    assert np.all(without < -0.02e5)  # dead band: small corrections impossible (Sec. IV-A)
    assert np.all(np.abs(with_bp) < np.abs(without))
    assert np.mean(np.abs(with_bp[:3])) < 0.5 * np.mean(np.abs(without[:3]))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_scalar_loop_never_raises_on_non_finite_sensors(bad):
    """The runtime's float path never raises on a NaN or infinite reading, also while the
    reading sits in the filter state over the following ticks, and every duty stays a
    number in [0, 1]; keeping them from the valves is the supervisor's job (it trips on
    the reading the same tick, tests/test_supervisor.py)."""
    pr = default_pressure_params(PLANT, jitter_amp=4000.0, bypass_on=1.0)
    good = (SRC, 1.5e5, 1.5e5)
    for bad_tick in ((SRC, bad, 1.5e5), (bad, 1.5e5, 1.5e5), (SRC, 1.5e5, bad)):
        for alpha_bad in (False, True):
            s = pressure_init(pr, good, 0.0, xp=scalarxp)
            for k in range(6):
                p_meas, alpha = (bad_tick, bad if alpha_bad else 0.0) if k == 1 else (good, 0.0)
                s, out = pressure_update(pr, s, p_meas, alpha, 0.5, xp=scalarxp)
                assert all(math.isfinite(d) and 0.0 <= d <= 1.0 for d in out.duty)


def test_measurement_must_be_one_sample():
    """A batched (N, 3) array without vmap is refused instead of read as three samples."""
    with pytest.raises(ValueError, match="p_meas"):
        pressure_init(PR, np.full((4, 3), P0), 0.0, xp=np)
