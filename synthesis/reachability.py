"""How large an impulse any controller could recover from, on a linear model (an LP).

An impulse (a kick of the pendulum rate, a push of the arm rate) moves the state from rest
to ``size * e``. For a recovery, some input sequence must keep the input in its range
|u_k| <= u_max, change it by at most du_max per tick (from u_{-1} = 0), keep the arm inside
|alpha_k| <= alpha_max, and leave every unstable mode where bounded inputs can still bring
it back: for a real mode z = w' x with z+ = mu z + (w' B) u that is |z| <= |w' B| u_max /
(|mu| - 1) (beyond it the mode grows whatever |u| <= u_max does). The largest ``size`` for
which such a sequence exists over ``steps`` ticks is a linear program; every condition is
necessary for recovery on the model, so its optimum bounds the envelope of every controller
on that model from above (unstable complex modes, if any, are left unconstrained, which
only loosens the bound). It says nothing about estimation, noise or the nonlinear plant.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linprog

from synthesis.linearize import STATE_SCALE

ALPHA_STATE, ALPHA_RATE_STATE, BETA_RATE_STATE = 0, 1, 3  # normalised model states


def impulse_bound(
    a_d, b_d, *, state: int, u_max: float, du_max: float, alpha_max: float, steps: int
) -> float:
    """Upper bound on a recoverable impulse of ``state`` [rad/s] (see the module docstring).

    Args:
        a_d: (n, n), b_d: (n, 1) discrete model in the paper's normalised units (Sec.
            III-C: x = (alpha, alpha', beta, beta') / (pi, 10 pi, pi, 10 pi), then any
            pressure-loop and delay states), u = Delta p_des / p_bar.
        state: the impulsive state, ALPHA_RATE_STATE (arm push) or BETA_RATE_STATE (kick).
        u_max: input bound [normalised]; du_max: largest change per tick (inf: none).
        alpha_max: arm travel bound [rad]; steps: ticks over which it is imposed.

    Returns:
        The bound [rad/s] (inf when the LP is unbounded).
    """
    a, b = np.asarray(a_d, float), np.asarray(b_d, float)[:, 0]
    n = a.shape[0]
    kick = np.zeros(n)
    kick[state] = 1.0 / STATE_SCALE[state]  # 1 rad/s in normalised units
    # x_k = X[k] @ (u_0 .. u_{steps-1}, size), built column by column
    x = np.zeros((n, steps + 1))
    x[:, steps] = kick
    rows, rhs = [], []
    for k in range(steps):
        x = a @ x
        x[:, k] += b
        alpha = STATE_SCALE[ALPHA_STATE] * x[ALPHA_STATE]
        rows += [alpha, -alpha]
        rhs += [alpha_max, alpha_max]
    if math.isfinite(du_max):
        diff = np.eye(steps, steps + 1) - np.eye(steps, steps + 1, k=-1)
        rows += list(diff) + list(-diff)
        rhs += [du_max] * (2 * steps)
    mu, left = np.linalg.eig(a.T)
    for i in np.flatnonzero((np.abs(mu) > 1.0) & (np.abs(mu.imag) < 1e-12)):
        w = left[:, i].real
        z = w @ x
        reach = abs(w @ b) * u_max / (abs(mu[i].real) - 1.0)
        rows += [z, -z]
        rhs += [reach, reach]
    cost = np.zeros(steps + 1)
    cost[steps] = -1.0
    bounds = [(-u_max, u_max)] * steps + [(0.0, None)]
    result = linprog(cost, A_ub=np.array(rows), b_ub=np.array(rhs), bounds=bounds, method="highs")
    if result.status == 3:
        return math.inf
    if result.status != 0:
        raise RuntimeError(f"reachability LP: {result.message}")
    return float(result.x[steps])
