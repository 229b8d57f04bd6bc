"""LQG designs (synthesis.lqg), the runtime laws (runtime.control.lqg) and `synthesize design`.

Paper anchors: weights, noise and the closed-loop poles -22.1 +- 27.5i are from the seed
paper, Sec. V-B; eq. (7) is the model; tau_p = 1/50 s is from Sec. V; T = 6 ms from eq. (4).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from runtime import paper as seed
from runtime.control.lqg import (
    LqgParams,
    lqg_as_state_space,
    lqg_init,
    lqg_update,
    ss_init,
    ss_update,
    validate_lqg_params,
    validate_ss_params,
)
from runtime.errors import ConfigError
from synthesis import cli
from synthesis import lqg as S

DT = 0.02


@pytest.fixture(scope="module")
def paper():
    return S.design("lqg-paper")


@pytest.fixture(scope="module")
def continuous():
    return S.design("lqg-paper-continuous")


@pytest.fixture(scope="module")
def aware():
    return S.design("lqg-aware")


def _upper(poles):
    return poles[np.imag(poles) > 0]


# ------------------------------------------------------------------ pole regressions


def test_continuous_design_reproduces_paper_poles(continuous):
    """Paper Sec. V-B: 'the faster poles of the resulting closed loop system are -22.1 +- 27.5i'."""
    fast, slow = sorted(_upper(continuous.poles_continuous), key=lambda p: p.real)
    assert fast == pytest.approx(-22.1 + 27.5j, abs=0.05)  # the paper's print precision
    assert fast == pytest.approx(-22.07 + 27.51j, abs=0.005)  # PLANT.md hand check
    assert slow == pytest.approx(-3.13 + 1.77j, abs=0.005)


def test_discrete_design_s_equivalent_poles_finding_1(paper, continuous):
    """PLANT.md finding 1: the 50 Hz design's s-equivalent fast poles are near -21.8 +- 27.7i.

    Measured: -21.80 +- 27.70i and -3.133 +- 1.770i (continuous: -22.07 +- 27.51i), a gap
    of 0.33 rad/s (0.94 % of |s|) on the fast pair and 1.7e-4 rad/s on the slow pair.
    """
    fast, slow = sorted(_upper(paper.poles_s_equivalent), key=lambda p: p.real)
    assert fast == pytest.approx(-21.8 + 27.7j, abs=0.05)
    assert slow == pytest.approx(-3.133 + 1.770j, abs=0.001)
    np.testing.assert_allclose(paper.poles_continuous, continuous.poles_continuous, rtol=1e-12)


def test_discrete_to_continuous_gap_vanishes_as_dt_squared(continuous):
    """The gap between s-equivalent and continuous poles is a sampling effect: it shrinks
    as dt^2 (measured 0.332, 0.084, 0.021 rad/s at 50, 100, 200 Hz on the fast pair; x4 per
    halving), so the 0.94 % at 50 Hz (omega dt = 0.71 rad) is no modelling error."""
    fast_c = min(_upper(continuous.poles_continuous), key=lambda p: p.real)
    gaps = []
    for rate in (50.0, 100.0, 200.0):
        s_eq = S.design("lqg-paper", rate=rate).poles_s_equivalent
        gaps.append(abs(min(_upper(s_eq), key=lambda p: p.real) - fast_c))
    assert gaps[0] / gaps[1] == pytest.approx(4.0, rel=0.05)
    assert gaps[1] / gaps[2] == pytest.approx(4.0, rel=0.05)
    assert gaps[0] == pytest.approx(0.332, abs=0.001)  # regression, 0.94 % of |s|


def test_our_linearisation_is_close_to_eq_7():
    """On our linearisation (A43 = 2.59 vs 2.47, B4 = 35.1 vs 33.84) the poles move a little."""
    ours = S.design("lqg-paper", model="ours")
    fast = min(_upper(ours.poles_continuous), key=lambda p: p.real)
    assert fast == pytest.approx(-22.47 + 27.80j, abs=0.01)
    assert ours.closed_loop_radius < 1.0


# ------------------------------------------------------------------ independent oracles


def test_lqr_gain_matches_scipy_riccati(paper):
    """K from scipy's DARE with Q dt, R dt; the dt scaling leaves K unchanged."""
    a, b = paper.law.A_d, paper.law.B_d
    q, r = seed.Q * DT, seed.R * DT
    x = scipy.linalg.solve_discrete_are(a, b, q, r)
    k = np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a)
    np.testing.assert_allclose(paper.K, k, rtol=1e-9)
    k_unscaled, _, _ = control.dlqr(a, b, seed.Q, seed.R)
    np.testing.assert_allclose(paper.K, k_unscaled, rtol=1e-9)


@pytest.mark.parametrize("name", ["lqg-paper", "lqg-aware"])
def test_current_estimator_gain_matches_riccati_and_dlqe(name, paper, aware):
    """L = P C^T (C P C^T + W/dt)^-1 with P from scipy's filter DARE (V dt, W / dt), and
    A_d L equals the predictor gain of an independent ``control.dlqe`` call."""
    res = {"lqg-paper": paper, "lqg-aware": aware}[name]
    law = res.law
    v = scipy.linalg.block_diag(seed.V, *([1.0, 0.0] if name == "lqg-aware" else []))
    w = scipy.linalg.block_diag(seed.W, *([1.0] if name == "lqg-aware" else []))
    p = scipy.linalg.solve_discrete_are(law.A_d.T, law.C.T, v * DT, w / DT)
    gain = p @ law.C.T @ np.linalg.inv(law.C @ p @ law.C.T + w / DT)
    np.testing.assert_allclose(law.L, gain, rtol=1e-8, atol=1e-12)
    predictor, _, _ = control.dlqe(law.A_d, np.eye(len(v)), law.C, v * DT, w / DT)
    np.testing.assert_allclose(law.A_d @ law.L, predictor, rtol=1e-8, atol=1e-12)


def _shift_register_plant(base, *, tau_p, delay, dt, substeps):
    """Independent sampled model: exact ZOH over dt / substeps with the delay as a shift
    register of sub-step inputs (delay a multiple of dt / substeps). Returns a step function."""
    h = dt / substeps
    shift = round(delay / h)
    n = base.A.shape[0]
    f = np.block([[base.A, base.B], [np.zeros((1, n)), np.array([[-1.0 / tau_p]])]])
    g = np.vstack([np.zeros((n, 1)), [[1.0 / tau_p]]])
    phi, gam = S._zoh(f, g, h)
    lag = math.exp(-h / tau_p)

    def step(z, p_now, queue, u):
        for _ in range(substeps):
            queue = [u, *queue]
            z = phi @ z + gam[:, 0] * queue.pop()  # the arm's lag state q sees u(t - delay)
            p_now = lag * p_now + (1 - lag) * u  # the undelayed pressure
        return z, p_now, queue

    return step, [0.0] * shift


def test_exact_inner_loop_plant_matches_a_fine_shift_register():
    base = S.base_model("paper")
    plant = S.inner_loop_plant(base, tau_p=0.02, delay=0.006, dt=DT)
    step, queue = _shift_register_plant(base, tau_p=0.02, delay=0.006, dt=DT, substeps=50)
    rng = np.random.default_rng(1)
    s, z, p_now = np.zeros(6), np.zeros(5), 0.0
    for u in rng.normal(size=30):
        s = plant.A @ s + plant.B[:, 0] * u
        z, p_now, queue = step(z, p_now, queue, u)
        y = plant.C @ s
        np.testing.assert_allclose(y, [z[0], z[2], p_now], rtol=1e-9, atol=1e-12)


def test_exact_inner_loop_plant_without_delay_is_zoh_of_the_lag_model():
    base = S.base_model("paper")
    exact = S.inner_loop_plant(base, tau_p=0.02, delay=0.0, dt=DT)
    zoh = control.c2d(S.inner_loop_model(base, tau_p=0.02, delay=0.0), DT, "zoh")
    np.testing.assert_allclose(exact.A[:5, :5], zoh.A, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(exact.B[:5], zoh.B, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(exact.A[:, 5], 0.0, atol=1e-15)


# ------------------------------------------------------------------ the runtime laws


def _numpy_run(update, params, state, ys):
    us = []
    for y in ys:
        state, u = update(params, state, y, xp=np)
        us.append(u)
    return np.array(us)


def _jax_run(update, params, state, ys):
    """lax.scan of the law under jit; the law's (state, u) is scan's (carry, output)."""

    def body(carry, y):
        return update(params, carry, y, xp=jnp)

    return np.asarray(jax.jit(lambda s, y: jax.lax.scan(body, s, y)[1])(state, jnp.asarray(ys)))


@pytest.mark.parametrize("name", ["lqg-paper", "lqg-aware", "lqg-paper-tustin"])
def test_numpy_and_jax_laws_agree(name):
    """Same law, same random measurements: numpy and jitted jax.numpy agree to 1e-12;
    u_max = 0.5 so that the saturation is exercised."""
    res = S.design(name, u_max=0.5)
    is_lqg = isinstance(res.law, LqgParams)
    init, update = (lqg_init, lqg_update) if is_lqg else (ss_init, ss_update)
    p = res.law.C.shape[0] if is_lqg else res.law.B.shape[1]
    ys = np.random.default_rng(0).normal(scale=0.05, size=(200, p))
    u_np = _numpy_run(update, res.law, init(res.law, xp=np), ys)
    with jax.numpy_rank_promotion("raise"):
        u_jax = _jax_run(update, res.law, init(res.law, xp=jnp), ys)
    assert np.abs(u_np).max() == pytest.approx(0.5)  # saturated at times
    np.testing.assert_allclose(u_jax, u_np, rtol=0, atol=1e-12)


def test_lqg_law_equals_its_state_space_form(aware):
    """lqg_as_state_space reproduces the law's inputs (unsaturated) on random data."""
    ys = np.random.default_rng(2).normal(size=(100, 3))
    u_law = _numpy_run(lqg_update, aware.law, lqg_init(aware.law, xp=np), ys)
    ss = lqg_as_state_space(aware.law)
    u_ss = _numpy_run(ss_update, ss, ss_init(ss, xp=np), ys)
    np.testing.assert_allclose(u_ss, u_law, rtol=1e-10, atol=1e-12)


def test_batched_state_runs_like_single_states(paper):
    ys = np.random.default_rng(3).normal(size=(3, 2))
    state = lqg_init(paper.law, xp=np)
    batch = type(state)(np.zeros((3, 4)), np.zeros((3, 1)))
    _, u_batch = lqg_update(paper.law, batch, ys, xp=np)
    for i in range(3):
        np.testing.assert_allclose(lqg_update(paper.law, state, ys[i], xp=np)[1], u_batch[i])


def test_validate_law_params(paper):
    validate_lqg_params(paper.law)
    bad = LqgParams(**{**paper.law.__dict__, "L": paper.law.L[:, :1]})
    with pytest.raises(ConfigError, match=r"lqg\.L.*shape \(4, 2\)"):
        validate_lqg_params(bad)
    nan = LqgParams(**{**paper.law.__dict__, "K": paper.law.K * np.nan})
    with pytest.raises(ConfigError, match=r"lqg\.K.*non-finite"):
        validate_lqg_params(nan)
    tustin = S.design("lqg-paper-tustin").law
    validate_ss_params(tustin)
    with pytest.raises(ConfigError, match=r"ss\.dt.*> 0 s"):
        validate_ss_params(type(tustin)(**{**tustin.__dict__, "dt": 0.0}))


# ------------------------------------------------------------------ closed loops


@pytest.mark.parametrize(
    ("name", "options"),
    [("lqg-paper", {}), ("lqg-aware", {}), ("lqg-paper", {"computation_delay": True}),
     ("lqg-aware", {"computation_delay": True})],
)  # fmt: skip
def test_discrete_law_stabilises_its_zoh_model(name, options):
    """Spectral radius < 1 (0.939: the slow pair -3.13 +- 1.77i gives exp(-3.13 dt)), and the
    runtime law itself, simulated against the ZOH plant, drives beta(0) = 1 deg to rest."""
    res = S.design(name, **options)
    assert res.closed_loop_radius < 0.95
    plant = res.plant_discrete
    x = np.zeros(plant.A.shape[0])
    x[2] = math.radians(1.0) / math.pi
    state = lqg_init(res.law, xp=np)
    for _ in range(250):  # 5 s
        state, u = lqg_update(res.law, state, plant.C @ x, xp=np)
        x = plant.A @ x + plant.B @ u
    assert np.abs(x).max() < 1e-4 * x.size


def test_tustin_emulation_is_stable_but_barely_damped(paper):
    """PLANT.md finding 1: Tustin at 50 Hz 'behaves badly'. On the ZOH plant it is stable
    (radius 0.969) but leaves a pair at -1.59 +- 43.86i (damping 0.036) that the discrete
    design does not have (its least-damped closed-loop pair has damping > 0.5)."""
    tustin = S.design("lqg-paper-tustin")
    assert 0.96 < tustin.closed_loop_radius < 0.98
    worst = min(_upper(tustin.poles_s_equivalent), key=lambda s: -s.real / abs(s))
    assert worst == pytest.approx(-1.59 + 43.86j, abs=0.02)
    loop = S.closed_loop_matrix(paper.plant_discrete, paper.law)
    s_eq = S.s_equivalent(np.linalg.eigvals(loop), DT)
    assert min(-s.real / abs(s) for s in _upper(s_eq)) > 0.5


# Measured spectral radii against the exact sampled plant with a first-order inner loop and
# a 6 ms transport delay (inner_loop_plant); the aware law is designed once, at tau_p = 20 ms.
FINDING_2 = {  # tau_p [s]: (paper LQG, pressure-aware LQG)
    0.01: (1.0640, 0.9382),
    0.02: (1.1191, 0.9392),
    0.03: (1.1398, 0.9455),
}


@pytest.mark.parametrize("tau_p", sorted(FINDING_2))
def test_finding_2_inner_loop_destabilises_paper_lqg_not_aware(tau_p, paper, aware):
    """PLANT.md finding 2, confirmed on the linear model: the discrete paper LQG is unstable
    behind a first-order inner loop (tau_p) plus 6 ms delay for every tau_p in 10-30 ms;
    the pressure-aware LQG designed for tau_p = 20 ms is stable for all three."""
    truth = S.inner_loop_plant(S.base_model("paper"), tau_p=tau_p, delay=0.006, dt=DT)
    r_paper = S.spectral_radius(S.closed_loop_matrix(truth, paper.law))
    r_aware = S.spectral_radius(S.closed_loop_matrix(truth, aware.law))
    assert r_paper > 1.0
    assert r_aware < 1.0
    assert (r_paper, r_aware) == pytest.approx(FINDING_2[tau_p], abs=1e-4)


def test_paper_lqg_is_unstable_with_the_lag_alone(paper):
    """Even without the 6 ms delay, tau_p = 20 ms alone destabilises it (radius 1.066)."""
    truth = S.inner_loop_plant(S.base_model("paper"), tau_p=0.02, delay=0.0, dt=DT)
    assert S.spectral_radius(S.closed_loop_matrix(truth, paper.law)) == pytest.approx(
        1.0659, abs=1e-4
    )


# ------------------------------------------------------------------ bad input


BAD = [
    ("lqg-paper", {"Q": np.diag([20.0, -0.5, 100.0, 0.5])}, "Q", "positive semidefinite"),
    ("lqg-paper", {"Q": np.ones((3, 3))}, "Q", r"shape \(4, 4\)"),
    ("lqg-paper", {"Q": np.diag([20.0, 0.5, np.inf, 0.5])}, "Q", "non-finite"),
    ("lqg-paper", {"R": 0.0}, "R", "positive definite"),
    ("lqg-paper-continuous", {"R": -10.0}, "R", "positive definite"),
    ("lqg-paper", {"V": np.diag([1.0, -1.0, 1.0, 1.0])}, "V", "positive semidefinite"),
    ("lqg-aware", {"W": np.diag([1.0, 0.0])}, "W", "positive definite"),
    ("lqg-paper", {"rate": 60.0}, "rate", "200 / k Hz"),
    ("lqg-paper-tustin", {"rate": float("nan")}, "rate", "nan"),
    ("lqg-aware", {"rate": -50.0}, "rate", "> 0"),
    ("lqg-aware", {"tau_p": float("nan")}, "tau_p", "nan"),
    ("lqg-aware", {"tau_p": 0.0}, "tau_p", "> 0"),
    ("lqg-aware", {"delay": -0.001}, "delay", ">= 0"),
    ("lqg-aware", {"w_p": 0.0}, "w_p", "> 0"),
    ("lqg-paper", {"u_max": float("nan")}, "u_max", "nan"),
    ("lqg-paper", {"model": "printed"}, "model", "'paper', 'ours'"),
    ("lqg-paper", {"computation_delay": 1}, "computation_delay", "true or false"),
    ("lqg-paper", {"tau_p": 0.02}, "tau_p", "not an option of lqg-paper"),
    ("lqg-mpc", {}, "controller", "unknown design"),
]


@pytest.mark.parametrize(("name", "options", "key", "text"), BAD)
def test_bad_input_raises_config_error_before_any_solve(name, options, key, text, monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("a Riccati solve ran before validation")

    for solver in ("lqr", "dlqr", "lqe", "dlqe", "c2d"):
        monkeypatch.setattr(control, solver, forbidden)
    with pytest.raises(ConfigError, match=text) as info:
        S.design(name, **options)
    assert info.value.key == key


def test_inner_loop_plant_refuses_a_delay_of_a_whole_period():
    with pytest.raises(ConfigError, match=r"delay.*\[0, dt = 0.02\)"):
        S.inner_loop_plant(S.base_model("paper"), tau_p=0.02, delay=0.02, dt=DT)


# ------------------------------------------------------------------ command and imports


def test_design_command_json(capsys, paper):
    assert cli.main(["design", "--controller", "lqg-paper", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    got = np.array([complex(re, im) for re, im in out["poles_continuous"]])
    np.testing.assert_allclose(got, paper.poles_continuous, rtol=1e-12)
    assert [-22.07, 27.51] == pytest.approx(out["poles_continuous"][1], abs=0.005)
    assert len(out["poles_discrete"]) == len(out["poles_s_equivalent"]) == 4
    assert np.shape(out["K"]) == (1, 4) and np.shape(out["L"]) == (4, 2)


def test_design_command_text_and_bad_rate(capsys):
    assert cli.main(["design", "--controller", "lqg-aware", "--tau-p", "0.03"]) == 0
    text = capsys.readouterr().out
    assert "design lqg-aware on model paper, 50 Hz" in text and "s-equivalent" in text
    assert cli.main(["design", "--controller", "lqg-paper", "--rate", "60"]) == 2
    assert "rate: 60 Hz is not 200 Hz / integer" in capsys.readouterr().err


def test_runtime_law_imports_no_synthesis_dependencies():
    code = (
        "import sys, runtime.control.lqg; "
        "mods = ('jax', 'control', 'cvxpy', 'casadi', 'synthesis'); "
        "print([m for m in mods if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
