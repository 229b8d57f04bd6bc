"""Linearisation at the upright trim against eq. (7) and against the nonlinear plant."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from runtime.paper import U_SCALE_PA
from runtime.physics.params import reference_params
from runtime.physics.plant import ALPHA, BETA, StepConfig
from synthesis.linearize import STATE_SCALE, compare_with_paper, linearize
from synthesis.simulate import initial_state_jax, rollout

P = reference_params()


def test_arm_rows_reproduce_eq7():
    """Rows 1-2 of eq. (7) follow from eq. (5) with k, omega0, delta of eq. (4)."""
    rows = {r["entry"]: r for r in compare_with_paper(linearize(P))}
    assert rows["A21"]["ours"] == pytest.approx(-50.0, rel=1e-3)  # -omega0^2/10, eq. (7)
    assert rows["A22"]["ours"] == pytest.approx(-18.0, rel=0.01)  # -2 delta omega0 = -17.89
    assert rows["B21"]["ours"] == pytest.approx(29.59, rel=1e-3)  # omega0^2 k p_bar / (10 pi)


def test_pendulum_row_differs_from_eq7_by_a_few_percent():
    """Row 4 with Table I as printed: A43 = 2.585 vs 2.47, B4 = 35.10 vs 33.84 (PLANT.md:
    Table I reproduces eq. (7) to a few percent; J2 near 0.00176 fits the printed row)."""
    rows = {r["entry"]: r for r in compare_with_paper(linearize(P))}
    for entry in ("A41", "A42", "A43", "B41"):
        assert 0.02 < rows[entry]["rel_diff"] < 0.05, rows[entry]
    refit = {
        r["entry"]: r for r in compare_with_paper(linearize(P.replace(**{"pendulum.J2": 0.00176})))
    }
    for entry in ("A41", "A42", "A43", "B41"):
        assert refit[entry]["rel_diff"] < rows[entry]["rel_diff"]


def test_linear_model_predicts_the_small_signal_nonlinear_response():
    """Ideal actuator, no delay, negligible friction: a 0.002 bar Delta-p pulse from the
    upright trim; the nonlinear plant and the linear model agree to 1% of the response."""
    params = P.replace(
        **{"arm.delay": 0.0, "friction.Fs": 1e-6, "friction.Fc": 1e-6, "friction.sigma1": 0.0}
    )
    config = StepConfig()
    n = 100  # 0.5 s
    dp = np.zeros(n + 1)
    dp[4:10] = 200.0  # Pa
    s0 = initial_state_jax(params, config)
    sim = jax.jit(lambda p, s, d: rollout(p, s, d, config, ideal_actuator=True))
    x = np.asarray(sim(params, s0, jnp.asarray(dp)).x)
    sys = linearize(params)
    t = np.arange(n + 1) / 200.0

    def f(tt, xn):
        return sys.A @ xn + sys.B[:, 0] * np.interp(tt, t, dp) / U_SCALE_PA

    ref = solve_ivp(f, (0, t[-1]), np.zeros(4), t_eval=t, rtol=1e-10, atol=1e-14, max_step=1e-3)
    ref_alpha, ref_beta = ref.y[0] * STATE_SCALE[0], ref.y[2] * STATE_SCALE[2]
    assert np.max(np.abs(x[:, ALPHA] - ref_alpha)) <= 0.01 * np.max(np.abs(ref_alpha))
    assert np.max(np.abs(x[:, BETA] - ref_beta)) <= 0.01 * np.max(np.abs(ref_beta))
