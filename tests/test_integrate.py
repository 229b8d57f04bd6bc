"""The fixed-step RK4 shared by the numpy and jax plants (runtime.physics.integrate),
against closed forms: stage times matter wherever an input varies within the step (the
interpolated transport delay, imposed Delta p)."""

import math

import numpy as np
import pytest

from runtime.physics.integrate import rk4_step


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_a_polynomial_input_within_the_step_is_integrated_exactly(degree):
    """x' = theta**degree over one step of length dt: RK4 is Simpson's rule on the input,
    exact up to degree 3 (x(dt) = dt / (degree + 1)). A wrong stage time fails it."""
    dt = 0.25e-3
    x = rk4_step(lambda x, theta: np.float64(theta) ** degree, 0.0, dt)
    assert x == pytest.approx(dt / (degree + 1), rel=1e-14, abs=0)


def test_fourth_order_on_a_driven_linear_system():
    """x' = -x + cos(t), x(0) = 0: x(t) = (sin t + cos t - e^-t) / 2. Halving the step
    divides the error at t = 1 by 2**4 (within 10%)."""

    def solve(n):
        dt, x = 1.0 / n, 0.0
        for k in range(n):
            x = rk4_step(lambda x, th, k=k, dt=dt: -x + math.cos((k + th) * dt), x, dt)
        return x

    exact = (math.sin(1.0) + math.cos(1.0) - math.exp(-1.0)) / 2
    errors = [abs(solve(n) - exact) for n in (10, 20)]
    assert errors[0] / errors[1] == pytest.approx(16.0, rel=0.1)
