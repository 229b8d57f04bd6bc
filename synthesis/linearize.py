"""Exact linearisation of arm + pendulum at the upright trim, in the paper's coordinates.

The Jacobians come from ``jax.jacfwd`` of the very functions the plant integrates
(``runtime.physics.mechanics``), evaluated at (alpha, alpha', beta, beta') = 0 with
Delta p = 0, without friction or transport delay (as the paper's eq. (7)). The state is
normalised by (pi, 10 pi, pi, 10 pi) and the input by p_bar = 1e5 Pa (Sec. III-C).
"""

from __future__ import annotations

import control
import jax
import jax.numpy as jnp
import numpy as np

from runtime.paper import U_SCALE_PA
from runtime.physics.mechanics import arm_acceleration, pendulum_acceleration
from runtime.physics.params import PlantParams
from synthesis.jaxsetup import require_float64
from synthesis.pytrees import register_pytrees

register_pytrees()  # PlantParams and the law parameters as pytrees

STATE_SCALE = np.array([np.pi, 10 * np.pi, np.pi, 10 * np.pi])  # Sec. III-C

# Eq. (7) and (8) as printed in the paper.
PAPER_A = np.array(
    [
        [0.0, 10.0, 0.0, 0.0],
        [-50.0, -18.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 10.0],
        [-57.18, -20.59, 2.47, -0.01],
    ]
)
PAPER_B = np.array([[0.0], [29.59], [0.0], [33.84]])
PAPER_C = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
PAPER_D = np.zeros((2, 1))


def arm_pendulum_rhs(params: PlantParams, s, dp):
    """d/dt (alpha, alpha', beta, beta') for Delta p [Pa], frictionless, no delay (jax)."""
    alpha, alpha_rate, beta, beta_rate = s[0], s[1], s[2], s[3]
    alpha_acc = arm_acceleration(alpha, alpha_rate, dp, params.arm)
    beta_acc = pendulum_acceleration(
        beta, beta_rate, alpha_rate, alpha_acc, params.pendulum, xp=jnp
    )
    return jnp.stack([alpha_rate, alpha_acc, beta_rate, beta_acc])


def linearize(params: PlantParams) -> control.StateSpace:
    """Continuous LTI model (A, B, C, D) in normalised coordinates (compare eq. (7), (8))."""
    require_float64()
    s0 = jnp.zeros(4)
    jac_s = jax.jacfwd(arm_pendulum_rhs, argnums=1)(params, s0, 0.0)
    jac_u = jax.jacfwd(arm_pendulum_rhs, argnums=2)(params, s0, 0.0)
    scale = jnp.asarray(STATE_SCALE)
    a = np.asarray(jac_s * scale[None, :] / scale[:, None])
    b = np.asarray(jac_u * U_SCALE_PA / scale)[:, None]
    return control.ss(a, b, PAPER_C.copy(), PAPER_D.copy())


def paper_model() -> control.StateSpace:
    """Eq. (7), (8) exactly as printed."""
    return control.ss(PAPER_A, PAPER_B, PAPER_C, PAPER_D)


def compare_with_paper(sys: control.StateSpace) -> list[dict]:
    """Entry-by-entry comparison of (A, B) with eq. (7): rows of name, ours, paper, rel. diff."""
    rows = []
    for name, ours, paper in (("A", sys.A, PAPER_A), ("B", sys.B, PAPER_B)):
        for i, j in np.ndindex(paper.shape):
            o, p = float(ours[i, j]), float(paper[i, j])
            if o == 0.0 and p == 0.0:
                continue
            rel = abs(o - p) / abs(p) if p != 0.0 else float("inf")
            rows.append({"entry": f"{name}{i + 1}{j + 1}", "ours": o, "paper": p, "rel_diff": rel})
    return rows
