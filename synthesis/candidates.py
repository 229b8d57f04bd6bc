"""Turn a study candidate into the laws the closed loop runs (outer LQG + inner loop)."""

from __future__ import annotations

import numpy as np

from runtime.control.pressure import PressureLoopParams, default_pressure_params
from runtime.physics.params import PlantParams
from synthesis.lqg import PAPER_Q, PAPER_R, design
from synthesis.study import MAPPINGS, Candidate

U_MAX = 3.0  # normalised: +-3 bar, the reachable Delta p with a 3 bar (gauge) source (eq. (15))
# Delay the pressure-aware design accounts for: arm transport delay (eq. (4), 6 ms), one
# motion-capture frame (5 ms) and one 200 Hz tick of computation delay (5 ms).
AWARE_DELAY = 0.016


def weights(candidate: Candidate) -> tuple[np.ndarray, np.ndarray]:
    """LQR weights (Q 4x4, R 1x1): the paper's (Sec. V-B), scaled, or tuned log-diagonals."""
    if candidate.q_log is not None:
        q = np.diag(np.exp(np.asarray(candidate.q_log)))
    else:
        q = PAPER_Q * candidate.q_scale
    r = (
        np.array([[np.exp(candidate.r_log)]])
        if candidate.r_log is not None
        else PAPER_R * candidate.r_scale
    )
    return q, r


def outer_design(candidate: Candidate):
    """The candidate's outer design (a ``synthesis.lqg.DesignResult``)."""
    q, r = weights(candidate)
    if candidate.design == "lqg-aware":
        tau = candidate.design_tau_p if candidate.design_tau_p is not None else candidate.tau_p
        return design("lqg-aware", u_max=U_MAX, Q=q, R=r, tau_p=tau, delay=AWARE_DELAY)
    return design(candidate.design, u_max=U_MAX, Q=q, R=r)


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
