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

Causality (:class:`KickTiming`): no input can react to a kick before a measurement shows
it, so the inputs decided before then are those of the plant at rest (0), and the kick
enters the model's time where the delay from it to the first input that can respond is
the plant's. With ``entry`` the LP starts at that input's tick from the state the kick
has grown into by then; without it, the input of the kick's own tick responds to it (a
looser bound, kept for comparison).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.optimize import linprog

from synthesis.linearize import STATE_SCALE

ALPHA_STATE, ALPHA_RATE_STATE, BETA_RATE_STATE = 0, 1, 3  # normalised model states


@dataclass(frozen=True)
class KickTiming:
    """When a kick acts in the design model's time, and which inputs cannot react (all s).

    The loop samples motion capture at the outer ticks t_j = j dt, seeing the state
    ``capture_latency`` old; the input decided at t_j is applied ``compute_delay`` later
    and the arm follows Delta p ``transport_delay`` after that. A kick ``phase`` after t_j
    (0 <= phase < dt; applied after that tick's measurement) is first seen at the tick
    t_j + held dt, :attr:`held` = floor((phase + capture_latency) / dt) + 1: the inputs of
    the ``held`` ticks before it are decided without it. The design model delays its
    input by ``model_delay`` instead of compute_delay + transport_delay (the pressure-aware
    model: ``synthesis.candidates.AWARE_DELAY``), so the kick enters it at
    t_j + :attr:`entry`, entry = phase + model_delay - compute_delay - transport_delay:
    from the kick to the first input that can respond, as long as on the plant.
    """

    dt: float
    phase: float
    capture_latency: float
    compute_delay: float
    transport_delay: float
    model_delay: float

    def __post_init__(self):
        if not 0.0 <= self.phase < self.dt:
            raise ValueError(f"phase {self.phase!r} s must lie in [0, dt = {self.dt!r}) s")
        if self.entry > self.held * self.dt:
            raise ValueError(
                f"the kick enters the model {self.entry!r} s after its tick, after the first "
                f"input that sees it ({self.held} ticks): the model's delay is too long"
            )

    @property
    def held(self) -> int:
        """Inputs decided before a measurement shows the kick (>= 1)."""
        return math.floor((self.phase + self.capture_latency) / self.dt + 1e-9) + 1

    @property
    def entry(self) -> float:
        """Model time [s] of the kick after the sampling instant before it."""
        return self.phase + self.model_delay - self.compute_delay - self.transport_delay

    def transition(self, a_c) -> np.ndarray:
        """(n, n) exp(A_c (held dt - entry)): the model state at the first tick whose input
        sees the kick, per unit state just after it (the inputs before it are 0).

        Args:
            a_c: (n, n) the continuous design model (normalised units) sampled as A_d.
        """
        return scipy.linalg.expm(np.asarray(a_c, float) * (self.held * self.dt - self.entry))


def impulse_bound(
    a_d,
    b_d,
    *,
    state: int,
    u_max: float,
    du_max: float,
    alpha_max: float,
    steps: int,
    entry=None,
) -> float:
    """Upper bound on a recoverable impulse of ``state`` [rad/s] (see the module docstring).

    Args:
        a_d: (n, n), b_d: (n, 1) discrete model in the paper's normalised units (Sec.
            III-C: x = (alpha, alpha', beta, beta') / (pi, 10 pi, pi, 10 pi), then any
            pressure-loop and delay states), u = Delta p_des / p_bar.
        state: the impulsive state, ALPHA_RATE_STATE (arm push) or BETA_RATE_STATE (kick).
        u_max: input bound [normalised]; du_max: largest change per tick (inf: none).
        alpha_max: arm travel bound [rad]; steps: ticks over which it is imposed.
        entry: None (the input u_0 of the kick's tick responds to it) or (n, n)
            :meth:`KickTiming.transition`: the LP then starts at the first tick whose input
            sees the kick, the inputs before it held at 0 (u_{-1} = 0 for the slew).

    Returns:
        The bound [rad/s] (inf when the LP is unbounded).
    """
    a, b = np.asarray(a_d, float), np.asarray(b_d, float)[:, 0]
    n = a.shape[0]
    kick = np.zeros(n)
    kick[state] = 1.0 / STATE_SCALE[state]  # 1 rad/s in normalised units
    if entry is not None:
        kick = np.asarray(entry, float) @ kick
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
