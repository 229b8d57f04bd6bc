"""numpy <-> jax.numpy <-> float parity of the plant and the laws, over random parameters and
states (hypothesis, derandomized so every run checks the same cases).

What is compared, each from a random state (one evaluation, no recursion):
- the plant right-hand side ``plant_rhs`` and one RK4 sub-step ``plant_substep`` (both PWM
  models), numpy against jitted jax;
- the ISO 6358 flow (eq. (2)) on numpy, jax and ``runtime.scalarxp`` floats;
- one tick of the pressure loop ``pressure_update`` (eq. (10)-(15)) on the three;
- one tick of the LQG law ``lqg_update`` (current estimator, saturation), numpy against jax.

Parameters are drawn inside the intervals the plant-file loader accepts (every drawn plant
goes through ``params_from_si``, the loader's own check): scale parameters log-uniformly
within a decade or two of the reference value, ratios uniformly over a sub-interval of their
admissible one. States cover the working range and beyond: bladder pressures from half the
ambient to 1.1 x the source, the arm past its end stops, the whole circle of beta.

Tolerances (float64 rounding, not tuned). Both namespaces evaluate the same sequence of
IEEE-754 operations; they may differ in the library functions (exp, expm1, sin, cos, tan:
numpy's libm or SIMD kernels against XLA's, a few ulp), in FMA contraction and in the order
of a reduction. Each evaluation is then the exact function of inputs perturbed by a relative
backward error of at most N u, u = 2^-53, with N a bound on the roundings along any path from
an input to the output (library functions counted as several), so to first order
    |y_a - y_b| <= 2 N u (|y| + sum_i |theta_i dy/dtheta_i|)
over every float input theta (parameters, state, inputs); the sensitivities are taken
exactly by jax forward-mode differentiation of the same function. N is stated per function
below. The LQG tick is linear algebra, where cancellation inside matrix products is not
covered by input sensitivities, so it gets the componentwise running bound of Higham
(Accuracy and Stability of Numerical Algorithms, sec. 3.5) for each product instead.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from jax.flatten_util import ravel_pytree

from runtime import scalarxp
from runtime.control.lqg import LqgParams, LqgState, lqg_update
from runtime.control.pressure import (
    MAPPING_BIAS,
    MAPPING_EQ15,
    PressureLoopState,
    default_pressure_params,
    pressure_update,
)
from runtime.physics.params import params_from_si, reference_params
from runtime.physics.plant import NX, PlantState, StepConfig, plant_rhs, plant_substep
from runtime.physics.valve import iso6358_flow
from synthesis.pytrees import register_pytrees

register_pytrees()  # the parameter dataclasses are traced as pytrees below

U = 2.0**-53


def _floats(lo, hi):
    """Floats in [lo, hi] without subnormals: XLA on CPU flushes them to zero (numpy keeps
    them), a platform choice with no physical meaning at 1e-308."""
    return st.floats(lo, hi, allow_subnormal=False)


REF = reference_params()
SETTINGS = settings(
    max_examples=60,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
# roundings along the longest input -> output path (see each function's count)
N_FLOW = 24  # ratio, (r - b)/(1 - b), square, 1 - x^2, sqrt, laminar coefficients, products
N_RHS = 48  # flow (24) + eq. (1) (8); LuGre (20) + eq. (5) (8) + eq. (6) (12)
N_STEP = 4 * N_RHS + 16  # four RK4 stages, the stage sums, open fractions and the history tap
N_PRESSURE = 64  # tan, filter (6), eq. (10) + (14) (10), volumes (5), flow (24), duty (4)


def _tolerance(f_jax, args):
    """2 N u (|y| + sum |theta dy/dtheta|) without N: the first-order rounding scale of
    ``f_jax(*args)`` (flattened outputs), sensitivities by forward-mode differentiation."""
    flat, unravel = ravel_pytree(args)

    def g(v):
        return ravel_pytree(f_jax(*unravel(v)))[0]

    y, jac = g(flat), jax.jacfwd(g)(flat)
    return 2.0 * U * (jnp.abs(y) + jnp.abs(jac) @ jnp.abs(flat))


def _flat(tree):
    return np.asarray(ravel_pytree(jax.tree_util.tree_map(jnp.asarray, tree))[0])


def assert_parity(a, b, scale, n):
    a, b = _flat(a), _flat(b)
    tol = n * np.asarray(scale)
    assert a.shape == b.shape == tol.shape
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
    bad = np.abs(a - b) > tol
    assert not np.any(bad), (np.flatnonzero(bad), a[bad], b[bad], tol[bad])


# ------------------------------------------------------------------ random plants


def _log(ref, decades):
    return _floats(-decades, decades).map(lambda e: ref * 10.0**e)


def _plant_strategy():
    r = REF.as_dict()
    fields = {k: st.just(v) for k, v in r.items()}  # sensors and L2 stay at reference
    for key in (
        "gas.R",
        "gas.rho0",
        "valve.C",
        "valve.a1",
        "valve.f_pwm",
        "bladder.V0",
        "bypass.C",
        "arm.k",
        "arm.omega0",
        "arm.stop_omega",
        "friction.Fc",
        "friction.sigma0",
        "friction.sigma1",
        "friction.vs",
        "pendulum.J2",
        "pendulum.L1",
        "pendulum.l2",
        "pendulum.m2",
        "pendulum.g",
    ):
        fields[key] = _log(r[key], 1.0)
    for key in ("gas.T", "gas.T0", "gas.p0"):
        fields[key] = _log(r[key], 0.25)
    fields.update(
        {
            "gas.kappa": _floats(1.0, 1.4),
            "valve.b": _floats(0.05, 0.7),
            "bypass.b": _floats(0.05, 0.7),
            "valve.r_lam": _floats(0.2, 0.999),  # fraction of the way from b to 1
            "valve.a0": _floats(0.0, 0.3),
            "supply.p_src": _floats(0.3, 5.0),  # gauge, in units of the ambient
            "bladder.V1": _floats(-1e-4, 1e-4),
            "bladder.V2": _floats(-3e-5, 3e-5),
            "bladder.V_min": _log(r["bladder.V_min"], 0.5),
            "bypass.enabled": st.sampled_from([0.0, 1.0]),
            "bypass.C_leak": st.one_of(st.just(0.0), _log(3e-10, 1.0)),  # none or a leak
            "arm.delta": _floats(0.0, 2.0),
            "arm.delay": _floats(0.0, 0.05),
            "arm.alpha_stop": _floats(0.3, 1.5),
            "arm.stop_zeta": _floats(0.0, 2.0),
            "friction.Fs": _floats(1.0, 3.0),  # times Fc
            "pendulum.d2": _log(r["pendulum.d2"], 2.0),
        }
    )

    def build(v):
        v = dict(v)
        b_max = max(v["valve.b"], v["bypass.b"])
        v["valve.r_lam"] = b_max + (1.0 - b_max) * v["valve.r_lam"]
        v["supply.p_src"] = v["gas.p0"] * (1.0 + v["supply.p_src"])
        v["friction.Fs"] = v["friction.Fc"] * v["friction.Fs"]
        return params_from_si(v, "drawn")  # the loader's own interval and consistency checks

    return st.fixed_dictionaries(fields).map(build)


plants = _plant_strategy()


def _states(plant):
    p0, src = plant.gas.p0, plant.supply.p_src
    g_max = plant.friction.Fs / plant.friction.sigma0  # bristle deflection scale
    return st.tuples(
        _floats(0.5 * p0, 1.1 * src),  # p_a
        _floats(0.5 * p0, 1.1 * src),  # p_b
        _floats(-1.5, 1.5),  # alpha, past the stops
        _floats(-20.0, 20.0),  # alpha'
        _floats(-math.pi, math.pi),  # beta
        _floats(-50.0, 50.0),  # beta'
        _floats(-2.0 * g_max, 2.0 * g_max),  # z
        _floats(-1e-3, 1e-3),  # m_a (carried, not read)
        _floats(-1e-3, 1e-3),  # m_b
        _floats(0.0, 1e-3),  # m_src
    ).map(np.array)


unit4 = st.tuples(*[_floats(0.0, 1.0)] * 4).map(np.array)


# ------------------------------------------------------------------ plant


@jax.jit
def _rhs_jax(params, x, fraction, dp):
    return plant_rhs(params, x, fraction, dp, xp=jnp, dt=1.0 / 4000.0)


_rhs_scale = jax.jit(lambda *a: _tolerance(_rhs_jax, a))


@SETTINGS
@given(data=st.data(), plant=plants, fraction=unit4, dp=_floats(-3e5, 3e5))
def test_plant_rhs_numpy_and_jax_agree(data, plant, fraction, dp):
    """dx/dt of the full plant (eq. (1)-(6), LuGre, end stops, bypass, leak), N = 48."""
    x = data.draw(_states(plant))
    ours = plant_rhs(plant, x, fraction, dp, xp=np, dt=1.0 / 4000.0)
    theirs = _rhs_jax(plant, jnp.asarray(x), jnp.asarray(fraction), dp)
    assert_parity(ours, theirs, _rhs_scale(plant, jnp.asarray(x), jnp.asarray(fraction), dp), N_RHS)


CONFIGS = {pwm: StepConfig(pwm=pwm, history=16) for pwm in ("averaged", "resolved")}


def _substep_increment(config):
    def f(params, x, history, duty_prev, duty, k):
        s = plant_substep(params, PlantState(x, history, duty_prev), duty, k, config, xp=jnp)
        return s.x - x, s.dp_history  # the increment: x itself is carried exactly

    return jax.jit(f)


_STEP = {pwm: _substep_increment(c) for pwm, c in CONFIGS.items()}
_STEP_SCALE = {pwm: jax.jit(lambda *a, f=f: _tolerance(f, a)) for pwm, f in _STEP.items()}


@pytest.mark.slow
@SETTINGS
@given(
    data=st.data(),
    plant=plants,
    pwm=st.sampled_from(sorted(CONFIGS)),
    duty=unit4,
    duty_prev=unit4,
    k=st.integers(0, 19),
)
def test_plant_substep_numpy_and_jax_agree(data, plant, pwm, duty, duty_prev, k):
    """One RK4 sub-step with the PWM open fractions (eq. (3) or resolved pulses) and the
    delayed Delta p read from a random history, N = 4 x 48 + 16; compared as the increment
    x_next - x (x is carried exactly, plus one rounding u |x_next| of the final sum)."""
    config = CONFIGS[pwm]
    x = data.draw(_states(plant))
    history = np.array(data.draw(st.lists(_floats(-3e5, 3e5), min_size=16, max_size=16)))
    s = plant_substep(plant, PlantState(x, history, duty_prev), duty, k, config, xp=np)
    args = (plant, jnp.asarray(x), jnp.asarray(history), jnp.asarray(duty_prev))
    args += (jnp.asarray(duty), jnp.asarray(float(k)))
    dx, hist = _STEP[pwm](*args)
    scale = np.array(_STEP_SCALE[pwm](*args))
    scale[:NX] += 2.0 * U * np.abs(s.x) / N_STEP
    assert_parity((s.x - x, s.dp_history), (dx, hist), scale, N_STEP)
    assert np.array_equal(s.duty_prev, duty_prev)


# ------------------------------------------------------------------ valve, three namespaces


def _flow(xp):
    return lambda p1, p2, c, b, r_lam, gas: iso6358_flow(p1, p2, c, b, r_lam, gas, xp=xp)


_flow_jax = jax.jit(_flow(jnp))
_flow_scale = jax.jit(lambda *a: _tolerance(_flow_jax, a))


@settings(max_examples=200, derandomize=True, deadline=None)
@given(
    plant=plants,
    p1=_floats(1e4, 2e6),
    ratio=st.one_of(_floats(0.0, 1.2), _floats(0.98, 1.02)),  # every regime, reversal
)
def test_iso6358_flow_numpy_jax_and_floats_agree(plant, p1, ratio):
    """Eq. (2) in the ISO 6358 form (choked, subsonic, laminar band, reversed), N = 24."""
    v, gas = plant.valve, plant.gas
    args = (p1, ratio * p1, v.C, v.b, v.r_lam, gas)
    ours = _flow(np)(*args)
    assert_parity(ours, _flow_jax(*args), _flow_scale(*args), N_FLOW)
    assert_parity(ours, _flow(scalarxp)(*args), _flow_scale(*args), N_FLOW)


# ------------------------------------------------------------------ pressure loop


def _pressure_strategy():
    def build(plant, rate, f_frac, tau_p, kappa, mapping, bias, p_max, bypass, c_bp, amp, flips):
        p0 = plant.gas.p0
        p_max = p0 + p_max * (plant.supply.p_src - p0)
        return default_pressure_params(
            plant,
            rate=rate,
            tau_p=tau_p,
            kappa=kappa,
            filter_hz=f_frac * rate,
            mapping=mapping,
            p_bias=p0 + bias * (p_max - p0),
            p_max=p_max,
            bypass_on=bypass,
            c_bypass=c_bp,
            jitter_amp=amp,
            jitter_flips=flips,
        )

    return st.builds(
        build,
        plants,
        _floats(50.0, 1000.0),  # rate [Hz]
        _floats(0.02, 0.45),  # filter -3 dB frequency as a fraction of the rate
        _log(0.02, 1.0),  # tau_p [s]
        _floats(1.0, 1.4),  # kappa
        st.sampled_from([MAPPING_EQ15, MAPPING_BIAS]),
        _floats(0.0, 1.0),  # p_bias, fraction of the way to p_max
        _floats(0.2, 1.2),  # p_max, in units of the source's gauge pressure
        st.sampled_from([0.0, 1.0]),
        _log(3e-9, 1.0),  # C_bypass
        _floats(0.0, 1e4),  # jitter amplitude [Pa]
        _floats(0.0, 120.0),  # jitter flips per second
    )


def _pressure_jax(pr, p_in, p_filt, alpha_prev, alpha_rate, tick, p_meas, alpha, u):
    state = PressureLoopState(p_in, p_filt, alpha_prev, alpha_rate, tick)
    return pressure_update(pr, state, p_meas, alpha, u, xp=jnp)


_pressure_jit = jax.jit(_pressure_jax)
_pressure_scale = jax.jit(lambda *a: _tolerance(_pressure_jax, a))


@SETTINGS
@given(data=st.data(), pr=_pressure_strategy(), u=_floats(-3.0, 3.0))
def test_pressure_loop_numpy_jax_and_floats_agree(data, pr, u):
    """One 200 Hz tick (filter, jitter, eq. (15) or bias set points, eq. (10) + (14), duties by
    eq. (11)-(13)) from a random loop state; numpy, jitted jax and the runtime's floats; the
    new state and every output compared, N = 64."""
    p0 = pr.gas.p0
    src = data.draw(_floats(1.05 * p0, 2e6))  # measured source pressure (absolute)
    pressures = _floats(0.5 * p0, 1.1 * src)
    p_in = (data.draw(pressures), data.draw(pressures))
    p_filt = (data.draw(pressures), data.draw(pressures))
    alpha_prev, alpha = data.draw(_floats(-1.0, 1.0)), data.draw(_floats(-1.0, 1.0))
    alpha_rate = data.draw(_floats(-20.0, 20.0))
    tick = float(data.draw(st.integers(0, 100_000)))
    p_meas = (src, data.draw(pressures), data.draw(pressures))
    args = (pr, p_in, p_filt, alpha_prev, alpha_rate, tick, p_meas, alpha, u)
    state = PressureLoopState(p_in, p_filt, alpha_prev, alpha_rate, tick)
    ours = pressure_update(pr, state, np.asarray(p_meas), alpha, u, xp=np)
    floats = pressure_update(pr, state, p_meas, alpha, u, xp=scalarxp)
    theirs = _pressure_jit(*args)
    scale = _pressure_scale(*args)
    assert_parity(ours, theirs, scale, N_PRESSURE)
    assert_parity(ours, floats, scale, N_PRESSURE)
    assert all(isinstance(d, float) for d in floats[1].duty)  # the float path stays float


# ------------------------------------------------------------------ LQG


def _gamma(k):
    return k * U / (1.0 - k * U)


def lqg_error_bound(params, state, y):
    """Componentwise bound on |computed - exact| of (x_hat, u) of one ``lqg_update`` in
    float64, for any summation order (Higham, sec. 3.5: |fl(A x) - A x| <= gamma_n |A||x|),
    propagated through x_pred, the innovation, the correction and u = clip(-K x_hat)."""
    a, b, c, k, gain = (np.abs(m) for m in (params.A_d, params.B_d, params.C, params.K, params.L))
    n, m = params.B_d.shape
    p = params.C.shape[0]
    x_pred = state.x_hat @ params.A_d.T + state.u_prev @ params.B_d.T
    innov = y - x_pred @ params.C.T
    x_hat = x_pred + innov @ params.L.T
    e_pred = _gamma(n + m) * (np.abs(state.x_hat) @ a.T + np.abs(state.u_prev) @ b.T)
    e_innov = e_pred @ c.T + _gamma(n + 1) * (np.abs(y) + np.abs(x_pred) @ c.T)
    e_x = e_pred + e_innov @ gain.T + _gamma(p + 1) * (np.abs(x_pred) + np.abs(innov) @ gain.T)
    e_u = e_x @ k.T + _gamma(n) * (np.abs(x_hat) @ k.T)  # clip is 1-Lipschitz
    return e_x, e_u


@st.composite
def lqg_cases(draw):
    n, p = draw(st.sampled_from([(4, 2), (5, 3)]))  # the paper's model and the pressure-aware
    m = 1
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    spread = draw(_floats(0.0, 3.0))  # entries over up to three decades

    def mat(*shape):
        return rng.standard_normal(shape) * 10.0 ** rng.uniform(-spread, 0.0, shape)

    u_max = np.array([draw(st.sampled_from([np.inf, 0.05, 0.5, 5.0]))])
    params = LqgParams(
        A_d=np.eye(n) + 0.1 * mat(n, n),
        B_d=mat(n, m),
        C=mat(p, n),
        K=10.0 * mat(m, n),
        L=mat(n, p),
        u_max=u_max,
        y_scale=np.ones(p),
        u_scale=np.full(m, 1e5),
        dt=0.02,
    )
    state = LqgState(x_hat=mat(n), u_prev=np.clip(mat(m), -u_max, u_max))
    return params, state, mat(p)


_lqg_jit = jax.jit(lambda params, state, y: lqg_update(params, state, y, xp=jnp))


@SETTINGS
@given(case=lqg_cases())
def test_lqg_update_numpy_and_jax_agree(case):
    """One 50 Hz tick of the LQG law (predict, correct, saturate) on numpy and jitted jax:
    each within the float64 error bound of the exact tick, so within twice it of each other."""
    params, state, y = case
    ours_state, ours_u = lqg_update(params, state, y, xp=np)
    theirs_state, theirs_u = _lqg_jit(params, state, jnp.asarray(y))
    e_x, e_u = lqg_error_bound(params, state, y)
    assert np.all(np.abs(ours_state.x_hat - np.asarray(theirs_state.x_hat)) <= 2.0 * e_x)
    assert np.all(np.abs(ours_u - np.asarray(theirs_u)) <= 2.0 * e_u)
    assert np.array_equal(ours_state.u_prev, ours_u)
    assert np.array_equal(np.asarray(theirs_state.u_prev), np.asarray(theirs_u))
