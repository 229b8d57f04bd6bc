"""One identified plant parameter and the interval arithmetic the fits share.

An :class:`Estimate` is a value in SI units with its 95 % interval and the text of its
source ("identified from FILE by METHOD"). Two interval methods are used:

- :func:`gauss_newton_interval`: the Gauss-Newton covariance s^2 (J^T J)^-1 of a least
  squares fit, s^2 the residual variance RSS / (n - p) (white residuals: valve flow,
  pressure steps), with Student's t quantile;
- :func:`jackknife_interval`: the delete-one jackknife over independent replicates (the
  multisine periods), whose residuals are not white (the arm filters the noise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import t as student_t

from runtime.errors import ConfigError

LEVEL = 0.95  # two-sided coverage of every interval


@dataclass(frozen=True)
class Estimate:
    """An identified parameter: ``key`` the plant file's dotted name; ``value`` [SI];
    ``ci`` (lo, hi) its 95 % interval [SI], None for a value derived from the prior (no
    interval claimed); ``source`` the provenance text."""

    key: str
    value: float
    ci: tuple[float, float] | None
    source: str


def t_quantile(dof: int) -> float:
    """Two-sided LEVEL quantile of Student's t with ``dof`` degrees of freedom."""
    return float(student_t.ppf(0.5 + 0.5 * LEVEL, dof))


def gauss_newton_covariance(jac: np.ndarray, residual: np.ndarray, *, where: str) -> np.ndarray:
    """s^2 (J^T J)^-1, (p, p), for the Jacobian ``jac`` (n, p) and residuals (n,) at the
    solution, s^2 = RSS / (n - p).

    Raises:
        ConfigError: naming ``where`` when n <= p or J^T J is singular (a parameter the
            data do not determine).
    """
    n, p = jac.shape
    if n <= p:
        raise ConfigError(where, f"{n} residuals for {p} parameters: data too short")
    scale = np.linalg.norm(jac, axis=0)  # columns scaled to unit norm: units drop out
    if not np.all(np.isfinite(scale)) or np.any(scale == 0.0):
        raise ConfigError(
            where, "the fit's Jacobian has a zero column: a parameter is not determined"
        )
    jtj = (jac / scale).T @ (jac / scale)
    if np.linalg.cond(jtj) > 1e12:
        raise ConfigError(where, "the fit's Jacobian is singular: a parameter is not determined")
    s2 = float(residual @ residual) / (n - p)
    return s2 * np.linalg.inv(jtj) / np.outer(scale, scale)


def gauss_newton_interval(value: float, variance: float, dof: int) -> tuple[float, float]:
    """value -/+ t(dof) sqrt(variance)."""
    half = t_quantile(dof) * math.sqrt(max(variance, 0.0))
    return value - half, value + half


def jackknife_interval(value: float, replicates: np.ndarray) -> tuple[float, float]:
    """Delete-one jackknife: se^2 = (P - 1)/P sum (theta_i - mean)^2 over the P
    leave-one-out estimates ``replicates`` (P,); value -/+ t(P - 1) se."""
    r = np.asarray(replicates, dtype=float)
    p = r.size
    se = math.sqrt((p - 1) / p * float(np.sum((r - r.mean()) ** 2)))
    half = t_quantile(p - 1) * se
    return value - half, value + half
