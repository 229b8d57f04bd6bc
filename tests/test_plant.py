"""The full plant: oracles for the integrator, the two array paths, PWM fidelity, mass,
gradients and the transport delay."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from runtime.control.pressure import default_pressure_params, desired_mass_flow
from runtime.physics.chamber import bladder_volumes, pressure_rate
from runtime.physics.mechanics import end_stop_acceleration, lugre
from runtime.physics.params import reference_params
from runtime.physics.plant import (
    ALPHA,
    ALPHA_RATE,
    BETA,
    M_A,
    M_B,
    M_SRC,
    MIN_COVERED_DELAY,
    NX,
    P_A,
    P_B,
    PlantState,
    StepConfig,
    advance_tick_unrolled,
    end_tick,
    initial_state,
    mocap_measurement,
    plant_rhs,
    pressure_measurement,
    restriction_flows,
    stored_air_mass,
)
from runtime.physics.valve import averaged_open_fraction, iso6358_flow
from synthesis.simulate import STATUS_NONFINITE, STATUS_OK, initial_state_jax, rollout

P = reference_params()
HANGING = np.pi - 0.1  # pendulum below the arm: bounded, so trajectories can be compared


def constant_duties(n_ticks, duty):
    return np.tile(np.asarray(duty, dtype=float), (n_ticks, 1))


def jax_rollout(params, config, duties, **init):
    s0 = initial_state_jax(params, config, **init)
    return jax.jit(lambda p, s, d: rollout(p, s, d, config))(params, s0, jnp.asarray(duties))


def test_rk4_matches_solve_ivp_dop853_on_the_same_rhs():
    """Smooth input (constant duties, averaged PWM, no delay): our fixed-step RK4 against
    DOP853 at rtol 1e-10 on the very same right-hand side, over 2 s."""
    params = P.replace(**{"arm.delay": 0.0})
    config = StepConfig(pwm="averaged", substeps=20)
    duty = np.array([0.4, 0.35, 0.35, 0.4])  # arm settles near 0.6 rad, clear of the stops
    n = 400
    ours = np.asarray(jax_rollout(params, config, constant_duties(n, duty), beta=HANGING).x)

    def f(_t, x):
        mdot_f0 = np.abs(restriction_flows(params, x[P_A], x[1], xp=np)[:4])
        frac = averaged_open_fraction(duty, mdot_f0, params.valve, xp=np)
        return plant_rhs(params, x, frac, x[P_A] - x[1], xp=np, dt=config.dt)

    x0 = initial_state(params, config, xp=np, beta=HANGING).x
    t_eval = np.arange(n + 1) / 200.0
    ref = solve_ivp(f, (0, t_eval[-1]), x0, method="DOP853", rtol=1e-10, atol=1e-12, t_eval=t_eval)
    assert ref.success
    ref_x = ref.y.T
    for j in (P_A, 1, ALPHA, BETA):
        scale = np.max(np.abs(ref_x[:, j] - (x0[j] if j in (P_A, 1) else 0.0))) + 1e-300
        err = np.max(np.abs(ours[:, j] - ref_x[:, j])) / scale
        assert err <= 1e-6, (j, err)


@pytest.mark.parametrize("pwm", ["averaged", "resolved"])
def test_numpy_and_jax_paths_agree(pwm):
    config = StepConfig(pwm=pwm)
    rng = np.random.default_rng(1)
    duties = rng.uniform(0.0, 0.8, size=(60, 4))
    x_jax = np.asarray(jax_rollout(P, config, duties, beta=0.05).x)
    s = initial_state(P, config, xp=np, beta=0.05)
    xs = [s.x]
    for d in duties:
        s = advance_tick_unrolled(P, s, d, config, xp=np)
        xs.append(s.x)
    x_np = np.array(xs)
    scale = np.max(np.abs(x_np), axis=0) + 1e-30
    assert np.max(np.abs(x_np - x_jax) / scale) <= 1e-10


def test_averaged_and_resolved_pwm_agree_on_mean_pressure_at_steady_duty():
    duty = [0.4, 0.3, 0.25, 0.35]
    n = 600  # 3 s; the last second is averaged
    means = {}
    for pwm in ("averaged", "resolved"):
        x = np.asarray(
            jax_rollout(P, StepConfig(pwm=pwm), constant_duties(n, duty), beta=HANGING).x
        )
        means[pwm] = x[-200:, :2].mean(axis=0) - P.gas.p0
    rel = np.abs(means["resolved"] - means["averaged"]) / np.abs(means["averaged"])
    assert np.all(rel <= 0.02), rel


def test_air_mass_is_conserved():
    """kappa = 1: integrated net valve flows equal the change of p V / (R T) in the bladders."""
    params = P.replace(**{"bypass.enabled": 1.0})
    rng = np.random.default_rng(2)
    duties = rng.uniform(0.0, 0.7, size=(300, 4))
    x = np.asarray(jax_rollout(params, StepConfig(pwm="resolved"), duties, beta=HANGING).x)
    stored = stored_air_mass(params, x, xp=np)
    moved = x[:, M_A] + x[:, M_B]
    rel = np.max(np.abs((stored - stored[0]) - moved)) / np.max(np.abs(moved))
    assert rel <= 1e-6


GRAD_NAMES = ("arm.k", "valve.C", "bladder.V0", "friction.Fc", "arm.delay")


@pytest.mark.slow
def test_gradient_matches_central_differences():
    """Reverse mode through the rollout against central differences, every parameter at once."""
    config = StepConfig(pwm="averaged")
    duties = jnp.asarray(constant_duties(60, [0.5, 0.25, 0.3, 0.35]))
    s0 = initial_state_jax(P, config, beta=HANGING)
    # The delay enters through a piecewise-linear interpolant of the Delta-p history, whose
    # derivative is one-sided at whole sub-steps (6 ms is one); test between grid points.
    values = {n: (0.00612 if n == "arm.delay" else P.as_dict()[n]) for n in GRAD_NAMES}

    def cost(v):
        x = rollout(P.replace(**v), s0, duties, config).x
        return jnp.mean(x[:, ALPHA] ** 2) + jnp.mean((x[:, P_A] / 1e5) ** 2)

    grads = jax.jit(jax.grad(cost))(values)
    forward = jax.jit(cost)
    for name in GRAD_NAMES:
        h = 1e-4 * abs(values[name])
        up = float(forward({**values, name: values[name] + h}))
        down = float(forward({**values, name: values[name] - h}))
        assert float(grads[name]) == pytest.approx((up - down) / (2 * h), rel=1e-5), name


def test_transport_delay_shifts_the_arm_response():
    """Ideal actuator: with delay T (a whole number of sub-steps) the arm response to a Delta p
    pulse equals the undelayed response shifted by T (paper eq. (4): e^{-Ts})."""
    config = StepConfig(substeps=20)
    n = 120
    dp = np.zeros(n + 1)
    dp[10:40] = 0.3e5
    out = {}
    for delay in (0.0, 0.005):  # 0.005 s = one 200 Hz tick
        params = P.replace(**{"arm.delay": delay})
        s0 = initial_state_jax(params, config, beta=HANGING)
        r = jax.jit(lambda p, s, d: rollout(p, s, d, config, ideal_actuator=True))(
            params, s0, jnp.asarray(dp)
        )
        out[delay] = np.asarray(r.x)[:, ALPHA]
    scale = np.max(np.abs(out[0.0]))
    assert scale > 1e-3
    assert np.max(np.abs(out[0.005][1:] - out[0.0][:-1])) <= 1e-9 * scale


def test_failures_are_values_in_a_batch():
    """A NaN parameter in one batch member flags that member; the others run normally."""
    config = StepConfig()
    batch = jax.tree_util.tree_map(lambda a: jnp.asarray([a, a, a]), P)
    batch = batch.replace(**{"valve.C": jnp.asarray([P.valve.C, jnp.nan, P.valve.C])})
    duties = jnp.asarray(constant_duties(20, [0.5, 0.2, 0.3, 0.3]))
    s0 = initial_state_jax(P, config, beta=0.05)
    r = jax.jit(jax.vmap(lambda p: rollout(p, s0, duties, config)))(batch)
    status = np.asarray(r.status)
    assert status.tolist() == [STATUS_OK, STATUS_NONFINITE, STATUS_OK]
    assert np.asarray(r.failed_tick)[1] == 0
    assert np.all(np.isfinite(np.asarray(r.x)[[0, 2]]))


@pytest.mark.slow
def test_vmap_over_parameters_matches_single_runs():
    config = StepConfig()
    ks = jnp.asarray([1.5e-5, 1.86e-5, 2.2e-5])
    batch = jax.tree_util.tree_map(lambda a: jnp.full((3,), a), P).replace(**{"arm.k": ks})
    duties = jnp.asarray(constant_duties(40, [0.5, 0.2, 0.3, 0.3]))
    s0 = initial_state_jax(P, config, beta=HANGING)
    sim = jax.jit(lambda p: rollout(p, s0, duties, config).x)
    batched = np.asarray(jax.vmap(sim)(batch))
    for i, k in enumerate(np.asarray(ks)):
        single = np.asarray(sim(P.replace(**{"arm.k": float(k)})))
        assert np.max(np.abs(batched[i] - single)) <= 1e-12 * np.max(np.abs(single))
    assert batched.shape == (3, 41, NX)


# ------------------------------------------------------------- eq. (1) with kappa != 1
# Every other test runs kappa = 1 (paper Sec. V); the plant admits 1.0-1.4 (PLANT.md sec. 2).


@pytest.mark.parametrize("kappa", [1.0, 1.2, 1.4])
def test_closed_bladders_follow_the_polytropic_law(kappa):
    """Eq. (1) with no mass flow is the polytropic process p V^kappa = const: all valves shut
    (duty 0, inside the dead band), no bypass, the arm released at -0.5 rad with 0.3 bar in
    bladder A, so that it swings and each bladder's volume changes by 19-31 %. A plant with
    kappa dropped keeps p V instead: off by 9 % at kappa = 1.4.

    Tolerance: the law is exact for the ODE; the drift is the RK4 truncation error at
    dt = 0.25 ms (measured <= 7e-12 relative, 16 times less at dt / 2: RK4's dt^4), bounded
    here by 1e-9."""
    params = P.replace(**{"gas.kappa": kappa, "bypass.enabled": 0.0})
    config = StepConfig(pwm="averaged")
    s = initial_state(params, config, xp=np, alpha=-0.5, beta=HANGING, p_a=P.gas.p0 + 0.3e5)
    xs = [s.x]
    for _ in range(60):  # 0.3 s: the arm swings through most of its response
        s = advance_tick_unrolled(params, s, np.zeros(4), config, xp=np)
        xs.append(s.x)
    x = np.array(xs)
    v_a, v_b, _, _ = bladder_volumes(x[:, ALPHA], params.bladder, xp=np)
    assert np.ptp(v_a) / v_a[0] > 0.15 and np.ptp(v_b) / v_b[0] > 0.15  # the volumes do change
    for p, v in ((x[:, P_A], v_a), (x[:, P_B], v_b)):
        invariant = p * v**kappa
        assert np.max(np.abs(invariant / invariant[0] - 1.0)) <= 1e-9


@settings(max_examples=200, derandomize=True, deadline=None)
@given(
    kappa_plant=st.floats(1.0, 1.4),
    kappa_ctrl=st.floats(1.0, 1.4),
    p=st.floats(0.5e5, 5e5),
    p_des=st.floats(0.5e5, 5e5),
    volume=st.floats(1e-5, 1e-3),
    volume_rate=st.floats(-1e-3, 1e-3),
)
def test_eq10_inverts_eq1_for_any_kappa(kappa_plant, kappa_ctrl, p, p_des, volume, volume_rate):
    """The desired flow of eq. (10) fed to eq. (1) gives dp/dt = (kappa_plant / kappa_ctrl)
    (p_des - p) / tau_p: eq. (9) when the controller's kappa is the plant's (paper
    Sec. IV-A), with the p dV/dt terms cancelling for every pair of kappas.

    Tolerance: ~16 roundings on each side over terms bounded by
    S = |p_des - p| / tau_p + 2 kappa_plant p |dV/dt| / V, so 2 * 16 * u * S (u = 2^-53)."""
    gas = P.gas.__class__(**{**vars(P.gas), "kappa": kappa_plant})
    pr = default_pressure_params(P, kappa=kappa_ctrl, bypass_on=0.0)
    mdot = desired_mass_flow(pr, p, p_des, volume, volume_rate)
    got = pressure_rate(p, volume, volume_rate, mdot, gas)
    want = kappa_plant / kappa_ctrl * (p_des - p) / pr.tau_p
    scale = abs(p_des - p) / pr.tau_p + 2.0 * kappa_plant * p * abs(volume_rate) / volume
    assert abs(got - want) <= 2 * 16 * 2.0**-53 * scale


# ------------------------------------------------------------- end stops and LuGre friction


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_end_stop_contact_is_the_damped_oscillator_of_its_parameters(side):
    """Against a stop the penetration x = |alpha| - alpha_stop obeys x'' = -w^2 x - 2 zeta w x'
    (natural frequency stop_omega, damping ratio stop_zeta): integrated here alone (own RK4,
    dt = T_contact / 1000) it follows x = v/w_d e^(-zeta w t) sin(w_d t) to 1e-8 of its
    amplitude (RK4 error ~ (w dt)^4 ~ 1e-10), on both stops."""
    arm = P.arm
    w, zeta = arm.stop_omega, arm.stop_zeta
    w_d = w * np.sqrt(1.0 - zeta**2)
    v = 2.0  # rad/s into the stop

    def exact(t):
        e = np.exp(-zeta * w * t)
        x = v / w_d * e * np.sin(w_d * t)
        x_dot = v * e * (np.cos(w_d * t) - zeta * w / w_d * np.sin(w_d * t))
        return x, x_dot

    def f(y):
        return np.array([y[1], float(end_stop_acceleration(y[0], y[1], arm, xp=np))])

    dt = np.pi / w_d / 1000.0
    t = 10 * dt  # start inside the contact, off the kink at x = 0
    x0, xd0 = exact(t)
    y = side * np.array([arm.alpha_stop + x0, xd0])
    worst = 0.0
    while t < 0.95 * np.pi / w_d:
        k1 = f(y)
        k2 = f(y + 0.5 * dt * k1)
        k3 = f(y + 0.5 * dt * k2)
        k4 = f(y + dt * k3)
        y, t = y + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), t + dt
        x, x_dot = exact(t)
        worst = max(worst, abs(side * y[0] - arm.alpha_stop - x), abs(side * y[1] - x_dot) / w_d)
    assert worst <= 1e-8 * v / w_d
    assert end_stop_acceleration(0.9 * arm.alpha_stop, 50.0, arm, xp=np) == 0.0  # free inside


STRIBECK = [0.3, 1.0, 3.0, -1.0]  # sliding speeds in units of vs


@pytest.mark.parametrize("speed", STRIBECK)
def test_lugre_steady_sliding_friction_is_the_stribeck_curve(speed):
    """LuGre (Canudas de Wit et al. 1995): at constant velocity the bristles settle and the
    friction is sign(v) (Fc + (Fs - Fc) exp(-(v/vs)^2)), Fs at rest, Fc when sliding fast.
    One step of the exact-relaxation rate over a long dt (1000 s: at the slowest speed here,
    lam dt > 2000, no transient left) lands on the steady state."""
    fr = P.friction
    v = speed * fr.vs
    _, rate0 = lugre(v, 0.0, fr, xp=np, dt=1e3)
    z_ss = 0.0 + 1e3 * rate0
    force, rate = lugre(v, z_ss, fr, xp=np, dt=1e3)
    stribeck = np.sign(v) * (fr.Fc + (fr.Fs - fr.Fc) * np.exp(-(speed**2)))
    assert abs(rate) <= 1e-12 * abs(v)  # at rest relative to the bristle steady state
    assert force == pytest.approx(stribeck, rel=1e-12)


def test_lugre_bristles_relax_exponentially_at_the_lugre_rate():
    """dz/dt = v - sigma0 |v| / g(v) z (LuGre), so at constant v, z relaxes to its steady
    state at the rate lam = sigma0 |v| / g(v); force = sigma0 z + sigma1 dz/dt. With dt = 0
    the rate is lam itself; with a step dt one Euler step of the returned rate is the exact
    exponential relaxation over dt (the plant's integrator guard, ``mechanics.lugre``)."""
    fr = P.friction
    v, z = 0.5 * fr.vs, -1e-4
    g = fr.Fc + (fr.Fs - fr.Fc) * np.exp(-0.25)
    lam, z_ss = fr.sigma0 * v / g, g / fr.sigma0
    force, rate = lugre(v, z, fr, xp=np, dt=0.0)
    assert rate == pytest.approx(v - lam * z, rel=1e-12)
    assert force == pytest.approx(fr.sigma0 * z + fr.sigma1 * rate, rel=1e-12)
    for dt in (1e-5, 2.5e-4, 1e-2):
        _, rate_dt = lugre(v, z, fr, xp=np, dt=dt)
        exact = z_ss + (z - z_ss) * np.exp(-lam * dt)
        assert z + dt * rate_dt == pytest.approx(exact, rel=1e-12)


def test_bladder_volume_slopes_are_the_derivatives_of_the_volumes():
    """dV/dalpha returned with V (used for p dV/dt in eq. (1) and (10)) is the derivative of
    V(alpha), also where V sits at its floor V_min (slope 0): a bladder with V1 = 1e-4 m^3/rad
    reaches the floor of 2e-5 m^3 within the arm's range. Central differences (h = 1e-6 rad,
    exact for the quadratic up to rounding, ~1e-10 relative) away from the kinks."""
    bladder = dataclasses.replace(P.bladder, V0=1e-4, V1=1e-4, V2=1e-5, V_min=2e-5)
    alpha = np.linspace(-1.2, 1.2, 241) + 1e-3  # off the grid of kinks
    h = 1e-6
    v_a, v_b, dv_a, dv_b = bladder_volumes(alpha, bladder, xp=np)
    up, down = (
        bladder_volumes(alpha + h, bladder, xp=np),
        bladder_volumes(alpha - h, bladder, xp=np),
    )
    floored = (v_a == bladder.V_min) | (v_b == bladder.V_min)
    assert 10 < np.count_nonzero(floored) < 200  # both regimes are visited
    for v_up, v_down, slope in ((up[0], down[0], dv_a), (up[1], down[1], dv_b)):
        fd = (v_up - v_down) / (2 * h)
        smooth = np.sign(v_up - bladder.V_min) == np.sign(v_down - bladder.V_min)
        assert np.all(np.abs(fd - slope)[smooth] <= 1e-6 * np.abs(bladder.V1))


@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
def test_initial_state_sensors_and_tick_end_are_what_they_say(batch):
    """The plant's bookkeeping, each against its definition, for any batch shape: the rest
    state holds the given angles and pressures with every rate, bristle and mass counter at
    zero and the Delta-p history filled with the initial difference; the sensors are truth
    plus sigma times the given standard-normal noise (motion capture: alpha, beta;
    pressures: p_src, p_A, p_B); closing a period makes its duties the previous ones."""
    config = StepConfig(substeps=4, history=9)
    state = initial_state(P, config, xp=np, alpha=0.1, beta=-0.2, p_a=3.0e5, p_b=2.2e5, batch=batch)
    expect = np.zeros(NX)
    expect[[P_A, P_B, ALPHA, BETA]] = 3.0e5, 2.2e5, 0.1, -0.2
    assert np.array_equal(state.x, np.broadcast_to(expect, batch + (NX,)))
    assert np.array_equal(state.dp_history, np.full(batch + (config.history,), 0.8e5))
    assert np.array_equal(state.duty_prev, np.zeros(batch + (4,)))
    ambient = initial_state(P, config, xp=np)
    assert ambient.x[P_A] == ambient.x[P_B] == P.gas.p0

    rng = np.random.default_rng(3)
    noise2, noise3 = rng.standard_normal(batch + (2,)), rng.standard_normal(batch + (3,))
    mocap = mocap_measurement(P, state.x, noise2, xp=np)
    assert np.array_equal(mocap, np.array([0.1, -0.2]) + P.sensors.mocap_sigma * noise2)
    pressures = pressure_measurement(P, state.x, noise3, xp=np)
    truth = np.array([P.supply.p_src, 3.0e5, 2.2e5])
    assert pressures.shape == batch + (3,)
    assert np.allclose(pressures, truth + P.sensors.pressure_sigma * noise3, rtol=1e-15, atol=0)

    duty = np.array([0.3, 0.0, 0.7, 0.1])
    closed = end_tick(state._replace(duty_prev=np.full(batch + (4,), 0.9)), duty)
    assert np.array_equal(closed.duty_prev, np.broadcast_to(duty, batch + (4,)))
    assert closed.x is state.x and closed.dp_history is state.dp_history


@pytest.mark.parametrize("bypass", [0.0, 1.0])
def test_each_restriction_is_iso6358_between_its_own_two_pressures(bypass):
    """Valves 1-4 connect source->A, A->ambient, source->B, B->ambient with the valve's C
    and b; the bypass throttles A->ambient and B->ambient with their own (Fig. 2), zero when
    the bypass is disabled. Each column against iso6358_flow between its two pressures."""
    params = dataclasses.replace(P, bypass=dataclasses.replace(P.bypass, enabled=bypass))
    v, bp, gas, src, amb = params.valve, params.bypass, params.gas, params.supply.p_src, P.gas.p0
    for p_a, p_b in ((3.0e5, 1.6e5), (1.2e5, 4.5e5), (amb, amb)):
        flows = restriction_flows(params, np.array(p_a), np.array(p_b), xp=np)
        valve = [(src, p_a), (p_a, amb), (src, p_b), (p_b, amb)]
        expect = [iso6358_flow(u, d, v.C, v.b, v.r_lam, gas, xp=np) for u, d in valve]
        expect += [
            bypass * iso6358_flow(p, amb, bp.C, bp.b, v.r_lam, gas, xp=np) for p in (p_a, p_b)
        ]
        assert np.allclose(flows, expect, rtol=1e-14, atol=0), (p_a, p_b)
    batch = restriction_flows(params, np.array([3.0e5, 1.2e5]), np.array([1.6e5, 4.5e5]), xp=np)
    assert batch.shape == (2, 6)  # a batch of states: one row of six flows each
    for row, (p_a, p_b) in zip(batch, ((3.0e5, 1.6e5), (1.2e5, 4.5e5)), strict=True):
        assert np.array_equal(row, restriction_flows(params, np.array(p_a), np.array(p_b), xp=np))


@pytest.mark.parametrize("substeps", [1, 2, 20])
@pytest.mark.parametrize("delay", [0.0, 0.004, MIN_COVERED_DELAY, 0.023])
def test_step_config_covers_the_delay_it_is_built_for(substeps, delay):
    """dt = 1 / (200 Hz * substeps) (Sec. III: 200 Hz PWM); the history represents the delay
    asked for, and at least MIN_COVERED_DELAY, with one sample to interpolate beyond it."""
    config = StepConfig.covering(substeps, delay=delay, pwm="resolved")
    assert config.dt == 1.0 / (200.0 * substeps) and config.pwm == "resolved"
    covered = max(delay, MIN_COVERED_DELAY)
    assert config.max_delay() >= covered + config.dt * (1 - 1e-9)
    assert config.max_delay() < covered + 2 * config.dt - 1e-12  # and no longer


@pytest.mark.parametrize(
    "fields", [{"pwm": "pulsed"}, {"substeps": 0}, {"history": 1}, {"substeps": -2, "history": 9}]
)
def test_step_config_refuses_what_it_cannot_integrate(fields):
    with pytest.raises(ValueError, match="pwm|substeps"):
        StepConfig(**fields)


def test_delayed_dp_interpolates_the_history_and_clamps_at_its_ends():
    """The transport delay reads the Delta-p history (newest first) linearly interpolated at
    a fractional number of sub-steps back, clamped to the buffer: a delay longer than the
    buffer reads its oldest sample (StepConfig.covering sizes the buffer so this never
    happens in a study), a negative one the newest."""
    from runtime.physics.plant import _history_value

    history = np.array([10.0, 20.0, 40.0, 80.0, 160.0])
    for back, expect in ((0.0, 10.0), (2.5, 60.0), (3.25, 100.0), (-1.0, 10.0)):
        assert _history_value(history, np.array(back), xp=np) == pytest.approx(expect, rel=1e-12)
    for back in (4.0, 5.0, 9.5):
        assert _history_value(history, np.array(back), xp=np) == pytest.approx(160.0, rel=1e-8)


@pytest.mark.parametrize("valve", range(4))
def test_each_valve_feeds_its_own_bladder_and_the_source_counts_the_inlets(valve):
    """Fig. 2: valve 1 fills A from the source, 2 vents A, 3 fills B, 4 vents B. With one
    valve open, the arm at rest and the bypass closed, only its bladder's pressure moves, at
    eq. (1)'s rate kappa R T mdot / V with mdot its ISO 6358 flow; the source's mass counter
    runs only for the inlets, and the bladders' counters with the flow."""
    params = dataclasses.replace(P, bypass=dataclasses.replace(P.bypass, enabled=0.0))
    gas = params.gas
    x = np.zeros(NX)
    x[P_A], x[P_B] = 2.0e5, 2.6e5
    fraction = np.zeros(4)
    fraction[valve] = 0.5
    rate = plant_rhs(params, x, fraction, 0.0, xp=np, dt=0.0)
    own = P_A if valve < 2 else P_B
    other = P_B if own == P_A else P_A
    up, down = [
        (params.supply.p_src, x[P_A]),
        (x[P_A], gas.p0),
        (params.supply.p_src, x[P_B]),
        (x[P_B], gas.p0),
    ][valve]
    mdot = 0.5 * iso6358_flow(
        up, down, params.valve.C, params.valve.b, params.valve.r_lam, gas, xp=np
    )
    mdot = mdot if valve in (0, 2) else -mdot
    volume = bladder_volumes(0.0, params.bladder, xp=np)[0 if own == P_A else 1]
    assert rate[own] == pytest.approx(gas.kappa * gas.R * gas.T * mdot / volume, rel=1e-12)
    assert rate[other] == 0.0
    assert rate[M_A if own == P_A else M_B] == pytest.approx(mdot, rel=1e-12)
    assert rate[M_SRC] == (pytest.approx(mdot, rel=1e-12) if valve in (0, 2) else 0.0)


def test_the_arm_row_includes_the_end_stop():
    """Beyond its stop the arm feels eq. (5) plus the stop's spring-damper (the plant's arm
    row), at rest within it eq. (5) alone."""
    arm = P.arm
    for alpha, stop in ((arm.alpha_stop + 0.02, True), (0.5 * arm.alpha_stop, False)):
        x = np.zeros(NX)
        x[P_A] = x[P_B] = P.gas.p0
        x[ALPHA], x[ALPHA_RATE] = alpha, 0.3
        rate = plant_rhs(P, x, np.zeros(4), 1.0e4, xp=np, dt=0.0)
        friction, _ = lugre(0.3, 0.0, P.friction, xp=np, dt=0.0)
        eq5 = (
            arm.omega0**2 * (arm.k * (1.0e4 - friction) - alpha) - 2 * arm.delta * arm.omega0 * 0.3
        )
        extra = end_stop_acceleration(alpha, 0.3, arm, xp=np)
        assert bool(extra != 0.0) is stop
        assert rate[ALPHA_RATE] == pytest.approx(eq5 + extra, rel=1e-12)


def test_the_bypass_bleeds_each_bladder_to_ambient():
    """Sec. III (bypass): with every valve closed, each bladder vents through its own
    throttle at eq. (1)'s rate, the ISO 6358 flow of the bypass to ambient; the source
    gives nothing."""
    params = dataclasses.replace(P, bypass=dataclasses.replace(P.bypass, enabled=1.0))
    gas, bp = params.gas, params.bypass
    x = np.zeros(NX)
    x[P_A], x[P_B] = 2.0e5, 2.6e5
    rate = plant_rhs(params, x, np.zeros(4), 0.0, xp=np, dt=0.0)
    v_a, v_b, _, _ = bladder_volumes(0.0, params.bladder, xp=np)
    for index, counter, volume in ((P_A, M_A, v_a), (P_B, M_B, v_b)):
        bleed = iso6358_flow(x[index], gas.p0, bp.C, bp.b, params.valve.r_lam, gas, xp=np)
        assert bleed > 0.0
        assert rate[counter] == pytest.approx(-bleed, rel=1e-12)
        assert rate[index] == pytest.approx(-gas.kappa * gas.R * gas.T * bleed / volume, rel=1e-12)
    assert rate[M_SRC] == 0.0


def test_a_fractional_delay_shifts_a_ramp_by_exactly_that_delay():
    """Eq. (5)'s transport delay of 1.4 sub-steps: on a Delta p ramp (history and imposed
    ramp of one line) the arm driven through a delay d moves exactly as the arm with no
    delay driven by the ramp shifted by d (the buffer's linear interpolation is exact on a
    line), so the delay is not rounded to whole sub-steps. (A delay shorter than one
    sub-step is applied only where the delayed time lies before the sub-step's start: the
    RK4 stages after it read the current Delta p; see the README, "Integration step".)"""
    from runtime.physics.plant import plant_substep

    config = StepConfig(substeps=4, history=8)
    dt, d, slope = config.dt, 1.4 * config.dt, 4.0e6  # Pa/s

    def ramp(t):  # Delta p [Pa] at time t [s] from the sub-step's start
        return 1.0e4 + slope * t

    x = np.zeros(NX)
    x[P_A] = x[P_B] = P.gas.p0
    x[ALPHA_RATE] = 0.2
    runs = []
    for delay, shift in ((d, 0.0), (0.0, d)):
        params = dataclasses.replace(P, arm=dataclasses.replace(P.arm, delay=delay))
        history = np.array([ramp(-k * dt - shift) for k in range(config.history)])
        state = PlantState(x, history, np.zeros(4))
        ramp_now = (np.array(ramp(-shift)), np.array(ramp(dt - shift)))
        runs.append(
            plant_substep(params, state, np.zeros(4), 0, config, xp=np, imposed_dp=ramp_now)
        )
    assert np.allclose(runs[0].x, runs[1].x, rtol=1e-13, atol=0)
    assert runs[0].x[ALPHA_RATE] != pytest.approx(x[ALPHA_RATE], rel=1e-3)  # the arm moved


def test_a_plant_without_leak_has_the_flows_it_had_before_the_leak():
    """``bypass.C_leak = 0`` (the default) gives bit for bit the restriction flows of the
    expression before the leak existed (valves at C, throttles at enabled * C_bypass), and a
    leak adds an always-open ISO 6358 path to ambient with the throttle's ratio (bypass.b)."""
    from runtime.physics.plant import restriction_flows
    from runtime.physics.valve import iso6358_flow

    rng = np.random.default_rng(3)
    p_a, p_b = (rng.uniform(1.05e5, 4.2e5, 200) for _ in range(2))  # above ambient
    for enabled in (0.0, 1.0):
        plant = P.replace(**{"bypass.enabled": enabled})
        v, bp, gas = plant.valve, plant.bypass, plant.gas
        src, amb = plant.supply.p_src + 0 * p_a, gas.p0 + 0 * p_a
        up = np.stack([src, p_a, src, p_b, p_a, p_b], axis=-1)
        down = np.stack([p_a, amb, p_b, amb, amb, amb], axis=-1)
        cols = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 1.0])
        before = iso6358_flow(
            up, down, v.C * (1 - cols) + enabled * bp.C * cols, v.b * (1 - cols) + bp.b * cols,
            v.r_lam, gas, xp=np,
        )  # fmt: skip
        assert np.array_equal(restriction_flows(plant, p_a, p_b, xp=np), before)
    leaky = P.replace(**{"bypass.C_leak": 3e-10})
    flows = restriction_flows(leaky, p_a, p_b, xp=np)
    for col, p in ((4, p_a), (5, p_b)):
        leak = iso6358_flow(p, leaky.gas.p0, 3e-10, leaky.bypass.b, leaky.valve.r_lam, P.gas, xp=np)
        np.testing.assert_allclose(flows[:, col], leak, rtol=1e-15, atol=0)
        assert np.all(leak > 0)
