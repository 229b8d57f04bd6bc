"""Arm eq. (5) with LuGre joint friction and end stops, and the Furuta pendulum eq. (6)."""

from __future__ import annotations

from typing import Any


def lugre(velocity, z, friction, *, xp: Any, dt: float):
    """LuGre friction as an equivalent pressure difference.

    The bristle state obeys dz/dt = v - lam z with lam = sigma0 |v| / g(v) and
    g(v) = Fc + (Fs - Fc) exp(-(v/vs)^2); force = sigma0 z + sigma1 dz/dt. At sliding
    speed lam reaches 1e4 1/s, far beyond the stability limit of an explicit step, so with
    ``dt > 0`` (the integrator step) the relaxation rate is replaced by
    lam_eff = (1 - exp(-lam dt)) / dt, the rate of the exact exponential relaxation over
    one step: equal to lam to first order where lam dt << 1 (stiction, the regime that
    matters), bounded by 1/dt while sliding, where z sits at its steady state anyway.

    Args:
        velocity: joint angular velocity [rad/s]; z: bristle deflection [rad].
        dt: the integrator step [s], or 0 for the continuous rate lam.
    Returns:
        (force [Pa], dz/dt [rad/s]).
    """
    g = friction.Fc + (friction.Fs - friction.Fc) * xp.exp(-((velocity / friction.vs) ** 2))
    lam = friction.sigma0 * xp.abs(velocity) / g
    lam_eff = -xp.expm1(-lam * dt) / dt if dt > 0.0 else lam
    z_steady = xp.sign(velocity) * g / friction.sigma0
    z_rate = lam_eff * (z_steady - z)
    return friction.sigma0 * z + friction.sigma1 * z_rate, z_rate


def end_stop_acceleration(alpha, alpha_rate, arm, *, xp: Any):
    """Angular acceleration [rad/s^2] from the stiff spring-damper stops at +-alpha_stop."""
    penetration = xp.abs(alpha) - arm.alpha_stop
    inside = penetration > 0.0
    spring = -xp.sign(alpha) * arm.stop_omega**2 * xp.maximum(penetration, 0.0)
    damper = -2.0 * arm.stop_zeta * arm.stop_omega * alpha_rate
    return xp.where(inside, spring + damper, 0.0)


def arm_acceleration(alpha, alpha_rate, dp_effective, arm):
    """Eq. (5): alpha'' = omega0^2 (k dp - alpha) - 2 delta omega0 alpha' [rad/s^2].

    ``dp_effective`` [Pa] is the delayed pressure difference minus joint friction.
    """
    return (
        arm.omega0**2 * (arm.k * dp_effective - alpha) - 2.0 * arm.delta * arm.omega0 * alpha_rate
    )


def pendulum_acceleration(beta, beta_rate, alpha_rate, alpha_acc, pendulum, *, xp: Any):
    """Eq. (6), fully nonlinear, solved for beta'' [rad/s^2]."""
    pd = pendulum
    coupling = pd.L1 * pd.l2 * pd.m2 * xp.cos(beta) * alpha_acc
    centrifugal = 0.5 * pd.J2 * xp.sin(2.0 * beta) * alpha_rate**2
    gravity = pd.g * pd.l2 * pd.m2 * xp.sin(beta)
    return (coupling + centrifugal + gravity - pd.d2 * beta_rate) / pd.J2
