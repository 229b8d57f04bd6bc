"""Turn a study candidate into the laws the closed loop runs (outer LQG + inner loop)."""

from __future__ import annotations

import numpy as np

from runtime import paper
from runtime.control.pressure import MAPPINGS, PressureLoopParams, default_pressure_params
from runtime.control.slew import flow_slew_model
from runtime.physics.params import PlantParams
from synthesis.lqg import design
from synthesis.study import Candidate

U_MAX = 3.0  # normalised: +-3 bar, the reachable Delta p with a 3 bar (gauge) source (eq. (15))
# Delay the pressure-aware design accounts for: arm transport delay (eq. (4), 6 ms), one
# motion-capture frame (5 ms) and one 200 Hz tick of computation delay (5 ms).
AWARE_DELAY = 0.016
AWARE_DESIGNS = ("lqg-aware", "mpc", "nmpc")  # designs on the pressure-aware model


def weights(candidate: Candidate) -> tuple[np.ndarray, np.ndarray]:
    """LQR weights (Q 4x4, R 1x1): the paper's (Sec. V-B), scaled, or tuned log-diagonals."""
    if candidate.q_log is not None:
        q = np.diag(np.exp(np.asarray(candidate.q_log)))
    else:
        q = paper.Q * candidate.q_scale
    r = (
        np.array([[np.exp(candidate.r_log)]])
        if candidate.r_log is not None
        else paper.R * candidate.r_scale
    )
    return q, r


def outer_design(candidate: Candidate):
    """The candidate's outer design (a ``synthesis.lqg.DesignResult``); for ``mpc`` the
    pressure-aware LQG whose estimator the MPC runs on (and the NMPC, ``nmpc``)."""
    q, r = weights(candidate)
    if candidate.design in AWARE_DESIGNS:
        tau = candidate.design_tau_p if candidate.design_tau_p is not None else candidate.tau_p
        return design("lqg-aware", u_max=U_MAX, Q=q, R=r, tau_p=tau, delay=AWARE_DELAY)
    return design(candidate.design, u_max=U_MAX, Q=q, R=r)


def model_delay(candidate: Candidate) -> float:
    """Input delay [s] the candidate's design model accounts for (0: none, eq. (7))."""
    return AWARE_DELAY if candidate.design in AWARE_DESIGNS else 0.0


def pressure_loop(candidate: Candidate, plant: PlantParams) -> PressureLoopParams:
    """The candidate's 200 Hz loop: jitter, bypass compensation, set-point mapping, tau_p."""
    return default_pressure_params(
        plant,
        tau_p=candidate.tau_p,
        jitter_amp=candidate.jitter_amp,
        jitter_flips=candidate.jitter_flips,
        bypass_on=1.0 if candidate.bypass else 0.0,
        c_bypass=candidate.c_bypass,
        mapping=MAPPINGS[candidate.mapping],
        p_bias=plant.gas.p0 + candidate.p_bias_offset,
    )


def plant_for(candidate: Candidate, plant: PlantParams) -> PlantParams:
    """The plant as configured for the candidate: the bypass throttle open or shut."""
    return plant.replace(
        **{"bypass.enabled": 1.0 if candidate.bypass else 0.0, "bypass.C": candidate.c_bypass}
    )


def extended_weights(candidate: Candidate, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The continuous weights on an n-state design model: Q (4) extended as the pressure-aware
    design does it (0.1 on the Delta-p state, 0 on the Pade state), and R."""
    q, r = weights(candidate)
    extra = [0.1] + [0.0] * (n - 5) if n > 4 else []
    return np.diag(np.concatenate([np.diag(q), extra])), r


def du_max(plant: PlantParams, dt: float) -> float:
    """Largest change of u per outer tick the valves allow [normalised]: one bladder filled
    by a fully open inlet at choked flow from the source, kappa R T mdot / V0, over dt."""
    gas, v = plant.gas, plant.valve
    mdot = v.C * gas.rho0 * plant.supply.p_src * np.sqrt(gas.T0 / gas.T)
    return float(gas.kappa * gas.R * gas.T * mdot / plant.bladder.V0 * dt / paper.U_SCALE_PA)


def mpc_params(candidate: Candidate, plant: PlantParams, law):
    """The MPC (runtime.control.mpc.MpcParams) on the estimator's model, same weights, so
    that with no active constraint it is the LQG's state feedback; the candidate's horizon,
    soft alpha bound and slew (defaults: 25 ticks, 50 deg, the constant du_max; the flow
    slew assumes the plant's supply pressure)."""
    from synthesis.mpc import design_mpc

    q, r = extended_weights(candidate, law.A_d.shape[0])
    flow = candidate.mpc_slew == "flow"
    return design_mpc(
        law.A_d, law.B_d, Q=q * law.dt, R=r * law.dt, u_min=-U_MAX, u_max=U_MAX,
        du_max=du_max(plant, law.dt), alpha_max=candidate.mpc_alpha_bound,
        horizon=candidate.mpc_horizon, slew=candidate.mpc_slew,
        slew_p_src=float(plant.supply.p_src) if flow else None,
    )  # fmt: skip


def artifact_parts(candidate: Candidate, plant: PlantParams, law) -> dict:
    """An ``nmpc`` candidate's artifact parts for ``synthesis.emit.emit`` (``nmpc``: its
    runtime.control.nmpc.NmpcParams, ``nmpc_code``: C source and library bytes); ``mpc``
    for an ``mpc`` candidate; nothing for an LQG."""
    if candidate.design == "mpc":
        return {"mpc": mpc_params(candidate, plant, law)}
    if candidate.design != "nmpc":
        return {}
    from synthesis.nmpc import for_candidate, runtime_params

    nmpc, code = for_candidate(candidate, plant, law)
    return {"nmpc": runtime_params(nmpc), "nmpc_code": (code.source, code.library)}


def outer_controller(candidate: Candidate, plant: PlantParams):
    """The jax outer controller of a candidate: LQG, or (N)MPC on the LQG's estimate (the
    NMPC's generated library through ``synthesis.nmpc_loop``)."""
    from synthesis.closed_loop import lqg_outer, mpc_outer
    from synthesis.mpc import jax_qp

    law = outer_design(candidate).law
    if candidate.design == "mpc":
        mpc = mpc_params(candidate, plant, law)
        slew = flow_slew_model(mpc, pressure_loop(candidate, plant), law.dt)
        return mpc_outer(law, jax_qp(mpc), slew)
    if candidate.design == "nmpc":
        from synthesis.nmpc import for_candidate, runtime_params
        from synthesis.nmpc_loop import load_tick, nmpc_outer

        nmpc, code = for_candidate(candidate, plant, law)
        params = runtime_params(nmpc)
        return nmpc_outer(law, load_tick(code.library, code.sha256, code.symbol, params), params)
    return lqg_outer(law)
