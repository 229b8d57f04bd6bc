"""Eq. (6), the Furuta pendulum on the arm tip, derived here twice from rigid-body mechanics
and checked against the plant's pendulum acceleration at large angles and rates.

Model (paper Sec. III-C): the arm turns about the vertical axis e_z by alpha; the pendulum
hangs on a revolute joint at the arm tip P = L1 e1 whose axis is the arm direction e1; beta
is its deflection from upright. Its longitudinal principal moment of inertia is negligible
and both lateral ones about the joint equal J2, so I_P = J2 (1 - d d^T) with d the unit
vector from the joint along the pendulum; its centre of mass is at l2 d. The joint carries
the viscous torque -d2 beta'. The arm motion (alpha, alpha', alpha'') is imposed: the paper
neglects the pendulum's reaction on the arm (Sec. III-B).

Sign of beta: d = cos(beta) e_z - sin(beta) e2 (e2 = e_z x e1). The other choice flips only
the sign of the coupling term L1 l2 m2 cos(beta) alpha''; the centrifugal term
1/2 J2 sin(2 beta) alpha'^2 and the gravity term are the same for both, so the
derivations pin their signs without any convention.

Derivation 1 (Newton-Euler, numpy): the moment balance about the moving joint P,
M_P = I_P w' + w x (I_P w) + m2 rho_c x a_P, projected on the joint axis e1.
Derivation 2 (Lagrange, jax autodiff in place of sympy, which is not installed): the
kinetic energy of the body from its rotation matrix R(alpha, beta) and pivot P(alpha),
T = 1/2 m2 |v_P|^2 + m2 v_P . (w x rho_c) + 1/2 w . I_P w with [w]x = R' R^T, the potential
m2 g (rho_c . e_z), and the Euler-Lagrange equation of beta with the damping as its
generalised force, every derivative taken by jax (exact up to rounding).

Tolerance: both sides are sums of products of at most ~30 float64 roundings each (u = 2^-53)
over terms bounded by S = (L1 l2 m2 (|alpha''| + alpha'^2 + |alpha' beta'|)
+ J2 (alpha'^2 + |alpha' beta'|) + g l2 m2 + d2 |beta'|) / J2, so
|difference| <= 2 * 32 * u * S. No term of eq. (6) can change sign or be dropped within it
at the rates drawn here (the centrifugal term alone is up to ~1e3 S u^-1 larger).
"""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from runtime.physics.params import reference_params
from runtime.physics.plant import ALPHA_RATE, BETA, BETA_RATE, NX, Z, plant_rhs

P = reference_params()
U = 2.0**-53
TOL_FACTOR = 2 * 32 * U


def _frame(alpha):
    e1 = np.array([np.cos(alpha), np.sin(alpha), 0.0])
    e2 = np.array([-np.sin(alpha), np.cos(alpha), 0.0])
    return e1, e2, np.array([0.0, 0.0, 1.0])


def newton_euler_beta_acc(pd, alpha, alpha_rate, alpha_acc, beta, beta_rate):
    """beta'' from the moment balance about the joint axis e1 (derivation 1)."""
    e1, e2, ez = _frame(alpha)
    d = np.cos(beta) * ez - np.sin(beta) * e2
    inertia = pd.J2 * (np.eye(3) - np.outer(d, d))  # about the joint P
    rho_c = pd.l2 * d
    w = alpha_rate * ez + beta_rate * e1
    # w' = alpha'' e_z + beta'' e1 + beta' de1/dt, de1/dt = alpha' e2; beta'' enters linearly
    w_dot_0 = alpha_acc * ez + beta_rate * alpha_rate * e2
    a_p = pd.L1 * alpha_acc * e2 - pd.L1 * alpha_rate**2 * e1  # tip of the turning arm
    gravity = np.cross(rho_c, pd.m2 * np.array([0.0, 0.0, -pd.g]))
    rest = inertia @ w_dot_0 + np.cross(w, inertia @ w) + pd.m2 * np.cross(rho_c, a_p)
    return (e1 @ gravity - pd.d2 * beta_rate - e1 @ rest) / (e1 @ inertia @ e1)


def _rot_z(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _lagrangian(consts, q, q_dot):
    j2, l1, l2, m2, g = consts
    ez = jnp.array([0.0, 0.0, 1.0])

    def pose(q):
        rot = _rot_z(q[0]) @ _rot_x(q[1])  # body z axis = d = cos b e_z - sin b e2
        pivot = _rot_z(q[0]) @ jnp.array([l1, 0.0, 0.0])
        return rot, pivot

    (rot, pivot), (rot_dot, v_p) = jax.jvp(pose, (q,), (q_dot,))
    skew = rot_dot @ rot.T
    w = jnp.array([skew[2, 1], skew[0, 2], skew[1, 0]])
    d = rot @ ez
    inertia = j2 * (jnp.eye(3) - jnp.outer(d, d))
    rho_c = l2 * d
    kinetic = 0.5 * m2 * v_p @ v_p + m2 * v_p @ jnp.cross(w, rho_c) + 0.5 * w @ inertia @ w
    return kinetic - m2 * g * (rho_c @ ez)


@jax.jit
def lagrange_beta_acc(consts, d2, q, q_dot, alpha_acc):
    """beta'' from the Euler-Lagrange equation of beta (derivation 2)."""
    p_of = jax.grad(_lagrangian, argnums=2)  # generalised momenta dL/dq'
    mass = jax.jacfwd(p_of, argnums=2)(consts, q, q_dot)  # d2L/dq'^2
    mixed = jax.jacfwd(p_of, argnums=1)(consts, q, q_dot)  # d2L/dq' dq
    force = jax.grad(_lagrangian, argnums=1)(consts, q, q_dot)  # dL/dq
    # d/dt dL/dbeta' = mass[1] . q'' + mixed[1] . q' ; = dL/dbeta - d2 beta'
    rhs = force[1] - d2 * q_dot[1] - mixed[1] @ q_dot - mass[1, 0] * alpha_acc
    return rhs / mass[1, 1]


def code_accelerations(pd, alpha, alpha_rate, beta, beta_rate, dp):
    """(alpha'', beta'') from the plant's right-hand side (ideal actuator, Delta p imposed)."""
    params = P.replace(**{f"pendulum.{k}": v for k, v in vars(pd).items()})
    x = np.zeros(NX)
    x[:2] = P.gas.p0
    x[2], x[ALPHA_RATE], x[BETA], x[BETA_RATE], x[Z] = alpha, alpha_rate, beta, beta_rate, 0.0
    rhs = plant_rhs(params, x, np.zeros(4), dp, xp=np, dt=0.0, pneumatics=False)
    return rhs[ALPHA_RATE], rhs[BETA_RATE]


def scale(pd, alpha_rate, alpha_acc, beta_rate):
    coupling = pd.L1 * pd.l2 * pd.m2
    return (
        coupling * (abs(alpha_acc) + alpha_rate**2 + abs(alpha_rate * beta_rate))
        + pd.J2 * (alpha_rate**2 + abs(alpha_rate * beta_rate))
        + pd.g * pd.l2 * pd.m2
        + pd.d2 * abs(beta_rate)
    ) / pd.J2


def _around(ref, decades, lo, hi):
    """Log-uniform within `decades` of the Table I value, inside the loader's interval."""
    return st.floats(-decades, decades).map(lambda e: float(np.clip(ref * 10.0**e, lo, hi)))


PD = P.pendulum
pendulums = st.builds(
    lambda J2, L1, l2, m2, d2, g: type(PD)(J2=J2, L1=L1, L2=PD.L2, l2=l2, m2=m2, d2=d2, g=g),
    J2=_around(PD.J2, 1.0, 1e-9, 10.0),
    L1=_around(PD.L1, 1.0, 1e-6, 10.0),
    l2=_around(PD.l2, 1.0, 1e-6, 10.0),
    m2=_around(PD.m2, 1.0, 1e-9, 100.0),
    d2=_around(PD.d2, 2.0, 0.0, 100.0),
    g=_around(PD.g, 0.5, 1e-6, 100.0),
)
# large angles and rates: the whole circle of beta, arm rates to 30 rad/s (the stops at
# 0.96 rad included), pendulum rates to 60 rad/s, Delta p to +-3 bar
states = st.tuples(
    st.floats(-1.2, 1.2),  # alpha [rad]
    st.floats(-30.0, 30.0),  # alpha' [rad/s]
    st.floats(-np.pi, np.pi),  # beta [rad]
    st.floats(-60.0, 60.0),  # beta' [rad/s]
    st.floats(-3e5, 3e5),  # Delta p [Pa]
)


@settings(
    max_examples=150, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(pd=pendulums, state=states)
@example(
    pd=PD, state=(0.3, 12.0, np.pi / 4, -20.0, 1e5)
)  # sin(2 beta) = 1: centrifugal at its peak
@example(pd=PD, state=(-0.5, -20.0, -3 * np.pi / 4, 40.0, -2e5))
@example(pd=PD, state=(1.1, 25.0, 2.0, 5.0, 3e5))  # beyond the end stop
def test_pendulum_acceleration_is_rigid_body_mechanics(pd, state):
    """The plant's beta'' equals both derivations for the alpha'' the plant computes."""
    alpha, alpha_rate, beta, beta_rate, dp = state
    alpha_acc, beta_acc = code_accelerations(pd, alpha, alpha_rate, beta, beta_rate, dp)
    tol = TOL_FACTOR * scale(pd, alpha_rate, alpha_acc, beta_rate)
    ne = newton_euler_beta_acc(pd, alpha, alpha_rate, alpha_acc, beta, beta_rate)
    consts = jnp.array([pd.J2, pd.L1, pd.l2, pd.m2, pd.g])
    lagrange = float(
        lagrange_beta_acc(
            consts, pd.d2, jnp.array([alpha, beta]), jnp.array([alpha_rate, beta_rate]), alpha_acc
        )
    )
    assert abs(beta_acc - ne) <= tol, (beta_acc, ne, tol)
    assert abs(beta_acc - lagrange) <= tol, (beta_acc, lagrange, tol)


def test_only_the_coupling_term_depends_on_the_sign_convention_of_beta():
    """Mirroring beta (d = cos b e_z + sin b e2) flips the coupling term of eq. (6) alone: the
    centrifugal and gravity terms, which the mutants of issue 11 touch, are convention-free."""
    pd, alpha, alpha_rate, alpha_acc, beta, beta_rate = PD, 0.2, 9.0, 150.0, 0.9, -7.0
    e1, e2, ez = _frame(alpha)
    # the mirrored pendulum at +beta is the original at -beta seen in the mirror e2 -> -e2:
    # its equation is the original's with beta -> -beta and the result negated
    mirrored = -newton_euler_beta_acc(pd, alpha, alpha_rate, alpha_acc, -beta, -beta_rate)
    original = newton_euler_beta_acc(pd, alpha, alpha_rate, alpha_acc, beta, beta_rate)
    coupling = pd.L1 * pd.l2 * pd.m2 * np.cos(beta) * alpha_acc / pd.J2
    tol = TOL_FACTOR * scale(pd, alpha_rate, alpha_acc, beta_rate)
    assert abs((original - mirrored) - 2.0 * coupling) <= tol
    assert abs(coupling) > 1e6 * tol
