"""Valve flow: ISO 6358 for a fully open valve and the PWM duty with its dead band.

All functions are array-namespace generic (``xp`` is ``numpy`` or ``jax.numpy``), use no
Python branching on array values, and keep gradients finite at every regime boundary
(choked/subsonic at r = b, subsonic/laminar at r = r_lam, flow reversal at r = 1) by the
double-``where`` guard around square roots and divisions.
"""

from __future__ import annotations

from typing import Any

from runtime.xputil import clip


def _iso6358_ratio_factor(r, b, r_lam, *, xp: Any):
    """phi(r) in [0, 1]: flow of a fully open valve relative to choked flow, r = p_down/p_up.

    phi = 1 for r <= b (choked); sqrt(1 - ((r - b)/(1 - b))**2) for b < r <= r_lam
    (ISO 6358 subsonic, with the square the seed's eq. (2) drops); and for r_lam < r <= 1 a
    quadratic in (1 - r) that matches value and slope at r_lam and reaches 0 at r = 1 with a
    finite slope (laminar band), so the flow is C1 through the flow reversal.
    """
    x = clip((r - b) / (1.0 - b), 0.0, 1.0, xp=xp)
    subsonic_arg = xp.where(r > b, 1.0 - x * x, 1.0)
    subsonic = xp.sqrt(xp.where(subsonic_arg > 0.0, subsonic_arg, 1.0))
    # laminar band: phi = a*s + c*s**2 with s = 1 - r; matches phi and phi' at r_lam
    x_l = (r_lam - b) / (1.0 - b)
    phi_l = xp.sqrt(1.0 - x_l * x_l)
    slope_l = x_l / ((1.0 - b) * phi_l)  # -dphi/dr at r_lam
    e = 1.0 - r_lam
    c = (slope_l - phi_l / e) / e
    a = phi_l / e - c * e
    s = clip(1.0 - r, 0.0, 1.0, xp=xp)
    laminar = a * s + c * s * s
    return xp.where(r <= b, 1.0, xp.where(r <= r_lam, subsonic, laminar))


def iso6358_flow(p_1, p_2, C, b, r_lam, gas, *, xp: Any):
    """Mass flow through a fully open restriction, positive from side 1 to side 2 [kg/s].

    ISO 6358: mdot = C rho0 p_up sqrt(T0/T_up) phi(p_down/p_up), with the upstream side set
    by the pressures (the flow reverses when p_2 > p_1).

    Args:
        p_1, p_2: absolute pressures on either side [Pa], broadcastable.
        C: sonic conductance [m^3/(s Pa)]; b: critical pressure ratio; r_lam: start of
            the laminar band near r = 1.
        gas: :class:`~runtime.physics.params.GasParams` (rho0, T0, T).
    """
    forward = p_1 >= p_2
    p_up = xp.where(forward, p_1, p_2)
    p_down = xp.where(forward, p_2, p_1)
    safe_up = xp.where(p_up > 0.0, p_up, 1.0)
    r = xp.where(p_up > 0.0, p_down / safe_up, 1.0)
    magnitude = (
        C * gas.rho0 * p_up * xp.sqrt(gas.T0 / gas.T) * _iso6358_ratio_factor(r, b, r_lam, xp=xp)
    )
    return xp.where(forward, magnitude, -magnitude)


def dead_band_duty(mdot_f0, valve):
    """Smallest duty that lets the valve open: the straight dead band line of Fig. 4.

    (dc, mdot_f0) lies in the dead band S_db when dc < a0 + a1 |mdot_f0| (eq. (3)).
    """
    return valve.a0 + valve.a1 * abs(mdot_f0)


def averaged_open_fraction(duty, mdot_f0, valve, *, xp: Any):
    """Eq. (3): mean open fraction of a PWM valve, dc outside the dead band, 0 inside it."""
    dc = clip(duty, 0.0, 1.0, xp=xp)
    return xp.where(dc >= dead_band_duty(mdot_f0, valve), dc, 0.0)


def _overlap(t0, t1, a, b, xp: Any):
    """Length of the intersection of [t0, t1] and [a, b] (zero when disjoint)."""
    return xp.maximum(0.0, xp.minimum(t1, b) - xp.maximum(t0, a))


def resolved_open_fraction(duty, duty_prev, mdot_f0, t0, t1, valve, *, xp: Any):
    """Exact fraction of the sub-step [t0, t1] (phase in the PWM period, s) the valve is open.

    Each period starts a pulse of length dc*P. The valve opens and closes with the same
    switching delay t_d = P (a0 + a1 |mdot_f0|), so it is open on [t_d, t_d + dc P] and
    the mean flow is dc*mdot_f0 as in eq. (3); a pulse shorter than t_d never opens it,
    which is the dead band. A pulse that runs past the period end (t_d + dc P > P) keeps
    the valve open into the next period: ``duty_prev`` supplies that tail. The tail ends
    by t_d (dc_prev <= 1), where the current pulse opens at the earliest, so the two never
    overlap and their open times add.
    """
    period = 1.0 / valve.f_pwm
    threshold = dead_band_duty(mdot_f0, valve)
    t_d = period * threshold
    dc = clip(duty, 0.0, 1.0, xp=xp)
    dc_prev = clip(duty_prev, 0.0, 1.0, xp=xp)
    opens = dc >= threshold
    opened_prev = dc_prev >= threshold
    cur_end = t_d + dc * period
    tail_end = xp.where(opened_prev, t_d + dc_prev * period - period, 0.0)
    cur = xp.where(opens, _overlap(t0, t1, t_d, cur_end, xp), 0.0)
    tail = _overlap(t0, t1, 0.0, tail_end, xp)
    return (cur + tail) / (t1 - t0)
