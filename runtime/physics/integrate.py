"""Fixed-step integrator shared by the numpy and the JAX paths."""

from __future__ import annotations

from collections.abc import Callable


def rk4_step(f: Callable, x, dt: float):
    """One classical Runge-Kutta step of x' = f(x, theta).

    ``theta`` in {0, 1/2, 1} is the stage time as a fraction of the step, for inputs that
    vary within the step (interpolated delayed or imposed signals).
    """
    k1 = f(x, 0.0)
    k2 = f(x + 0.5 * dt * k1, 0.5)
    k3 = f(x + 0.5 * dt * k2, 0.5)
    k4 = f(x + dt * k3, 1.0)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
