"""Closed-loop metrics of one run, computed in jax from a trace (vmappable).

Windows: the steady state is the span from 1.5 s after the last disturbance (or half the
run if there is none) to the end; beta RMS is taken from 1 s on. A run that falls
(|beta| > 90 deg) has NaN for the metrics that only make sense while balancing
(``WHEN_BALANCED``). Air: ``air_g`` [g] drawn from the source over the run,
``air_g_per_s`` [g/s] its mean rate (what an absolute air budget bounds).

Set-point moves (``MetricWindows.moves``, each lasting until the next move or the end):
``settled_rate`` the share of moves after which alpha comes within ``SETTLE_BAND`` of the
new reference and stays there for the move's last ``SETTLE_HOLD`` at least;
``settling_s`` the mean time from a move until alpha stays in the band (NaN when a move
did not settle); ``overshoot_deg`` the largest excursion past a new reference in the
direction of its move; ``tracking_error_deg`` the mean |alpha - alpha_ref| over the last
``SETTLE_HOLD`` of each move; ``move_beta_peak_deg`` the largest |beta| in the
``RECOVERY_WINDOW`` after a move. All NaN without moves, and for a run that fell.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from runtime.physics.plant import ALPHA, BETA, M_SRC, P_A, P_B
from runtime.units import BAR
from synthesis.study import TRACKING

FALL_ANGLE = jnp.pi / 2  # rad
RECOVERED_ANGLE = jnp.radians(3.0)  # rad: recovered once |beta| stays below this
RECOVERY_WINDOW = 2.5  # s after a disturbance in which recovery is sought
SETTLE_BAND = jnp.radians(2.0)  # rad: alpha settled once within this of its reference
SETTLE_HOLD = 1.0  # s: the span at the end of each move alpha must stay in the band
# metrics defined only for a run that stayed up (NaN for one that fell): a mean of these
# over runs is a mean over the balanced runs only
WHEN_BALANCED = ("alpha_p2p_deg", "beta_rms_deg", "beta_peak_deg", "recovery_s")


@dataclass(frozen=True)
class MetricWindows:
    """Static description of a run's timing (ticks at ``rate`` Hz); ``moves``: (tick, new
    alpha_ref [rad]) of each set-point move."""

    rate: float
    n_ticks: int
    disturbance_ticks: tuple[int, ...]
    moves: tuple[tuple[int, float], ...] = ()

    @property
    def steady_start(self) -> int:
        events = (*self.disturbance_ticks, *(tick for tick, _ in self.moves))
        if events:
            return min(max(events) + int(1.5 * self.rate), self.n_ticks - 1)
        return self.n_ticks // 2


def run_metrics(
    x, duty, p_des, windows: MetricWindows, *, p0: float, alpha_limit: float, p_limit: float
):
    """Metrics of one run from its per-tick trace: x (n, NX), duty (n, 4), p_des (n, 2)."""
    alpha, beta = x[:, ALPHA], x[:, BETA]
    fell = jnp.abs(beta) > FALL_ANGLE
    balanced = ~jnp.any(fell)
    t = jnp.arange(windows.n_ticks) / windows.rate
    fell_time = jnp.where(balanced, t[-1], t[jnp.argmax(fell)])
    nan = jnp.nan
    steady = slice(windows.steady_start, None)
    alpha_p2p = jnp.degrees(jnp.max(alpha[steady]) - jnp.min(alpha[steady]))
    beta_rms = jnp.degrees(jnp.sqrt(jnp.mean(beta[int(windows.rate) :] ** 2)))
    peaks, recoveries = [], []
    span = int(RECOVERY_WINDOW * windows.rate)
    for d in windows.disturbance_ticks:
        seg = jnp.abs(beta[d : d + span])
        peaks.append(jnp.max(seg))
        above = seg > RECOVERED_ANGLE
        last_above = jnp.max(jnp.where(above, jnp.arange(seg.shape[0]), -1))
        recoveries.append((last_above + 1) / windows.rate)
    beta_peak = (
        jnp.degrees(jnp.max(jnp.stack(peaks))) if peaks else jnp.degrees(jnp.max(jnp.abs(beta)))
    )
    recovery = jnp.mean(jnp.stack(recoveries)) if recoveries else jnp.asarray(0.0)
    tracking = tracking_metrics(alpha, beta, windows)
    p = jnp.stack([x[:, P_A], x[:, P_B]], axis=-1)
    track = jnp.sqrt(jnp.mean((p - p_des) ** 2)) / BAR
    pulses = jnp.sum(duty > 0.0) / (windows.n_ticks / windows.rate)
    violation = jnp.mean((jnp.abs(alpha) > 0.95 * alpha_limit) | (jnp.max(p, axis=-1) > p_limit))

    out = {
        "balanced_rate": balanced.astype(jnp.float64),
        "fell_time_s": fell_time,
        "alpha_p2p_deg": alpha_p2p,
        "beta_rms_deg": beta_rms,
        "beta_peak_deg": beta_peak,
        "recovery_s": recovery,
        "p_track_rms_bar": track,
        "air_g": 1e3 * x[-1, M_SRC],
        "air_g_per_s": 1e3 * x[-1, M_SRC] / (windows.n_ticks / windows.rate),
        "pulses_per_s": pulses,
        "p_peak_bar": (jnp.max(p) - p0) / BAR,
        "violation_rate": violation,
        **tracking,
    }
    masked = (*WHEN_BALANCED, *TRACKING)  # the set-point metrics too (and NaN without moves)
    return {k: jnp.where(balanced, v, nan) if k in masked else v for k, v in out.items()}


def tracking_metrics(alpha, beta, windows: MetricWindows) -> dict:
    """The set-point metrics of the module docstring from alpha, beta (n,) [rad] (NaN
    without moves; :func:`run_metrics` also masks them for a run that fell)."""
    if not windows.moves:
        return {k: jnp.asarray(jnp.nan) for k in TRACKING}
    hold, span = int(SETTLE_HOLD * windows.rate), int(RECOVERY_WINDOW * windows.rate)
    ends = [tick for tick, _ in windows.moves[1:]] + [windows.n_ticks]
    before = [0.0] + [a for _, a in windows.moves[:-1]]
    settled, times, overshoot, error, peak = [], [], [], [], []
    for (start, ref), end, prev in zip(windows.moves, ends, before, strict=True):
        err = alpha[start:end] - ref
        outside = jnp.abs(err) > SETTLE_BAND
        last_out = jnp.max(jnp.where(outside, jnp.arange(end - start), -1))
        ok = last_out < end - start - hold
        settled.append(ok)
        times.append(jnp.where(ok, (last_out + 1) / windows.rate, jnp.nan))
        direction = 1.0 if ref >= prev else -1.0
        overshoot.append(jnp.maximum(jnp.max(direction * err), 0.0))
        error.append(jnp.mean(jnp.abs(err[-hold:])))
        peak.append(jnp.max(jnp.abs(beta[start : start + span])))
    return {
        "settled_rate": jnp.mean(jnp.stack(settled).astype(jnp.float64)),
        "settling_s": jnp.mean(jnp.stack(times)),
        "overshoot_deg": jnp.degrees(jnp.max(jnp.stack(overshoot))),
        "tracking_error_deg": jnp.degrees(jnp.mean(jnp.stack(error))),
        "move_beta_peak_deg": jnp.degrees(jnp.max(jnp.stack(peak))),
    }
