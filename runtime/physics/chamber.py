"""Bladder volumes and pressure dynamics, eq. (1)."""

from __future__ import annotations

from typing import Any


def bladder_volumes(alpha, bladder, *, xp: Any):
    """V_A, V_B [m^3] and their derivatives dV/dalpha [m^3/rad] at arm angle ``alpha`` [rad].

    V_A(alpha) = V0 + V1 alpha + V2 alpha^2 (second-order polynomial, Sec. III-A), floored
    at V_min; bladder B is the mirror image, V_B(alpha) = V_A(-alpha).
    """
    raw_a = bladder.V0 + bladder.V1 * alpha + bladder.V2 * alpha * alpha
    raw_b = bladder.V0 - bladder.V1 * alpha + bladder.V2 * alpha * alpha
    v_a = xp.maximum(raw_a, bladder.V_min)
    v_b = xp.maximum(raw_b, bladder.V_min)
    dv_a = xp.where(raw_a > bladder.V_min, bladder.V1 + 2.0 * bladder.V2 * alpha, 0.0)
    dv_b = xp.where(raw_b > bladder.V_min, -bladder.V1 + 2.0 * bladder.V2 * alpha, 0.0)
    return v_a, v_b, dv_a, dv_b


def pressure_rate(p, volume, volume_rate, mdot_in, gas):
    """Eq. (1) solved for dp/dt [Pa/s]: kappa/V (R T mdot - p dV/dt)."""
    return gas.kappa / volume * (gas.R * gas.T * mdot_in - p * volume_rate)
