"""The supervisor: a pure ``(init, update)`` state machine run every 200 Hz tick before the
controllers, deciding whether their duties may reach the valves.

Modes (:class:`Mode`):

- ``ARMED``: the controllers' duties are applied.
- ``HOLD``: one sensor period missing; repeat the previous tick's duties (zero-order hold;
  the estimator may predict without a measurement update).
- ``CLOSED``: two to four periods missing; all valves closed (duties 0). Recovers to ARMED by
  itself when fresh sensor values return.
- ``VENT``: disarmed safe state (at start and after :func:`disarm`), no fault.
- ``TRIPPED``: latched safe state after a fault; :attr:`SupervisorState.reason` says which.

VENT and TRIPPED apply :func:`safe_duties`: inlets closed, each exhaust held open (duty 1,
never pulsed) while its bladder is above ambient plus a margin, then all closed. Only
:func:`rearm` leaves them, and only when the latest sensor values would not trip.

Pressure limit: the bladders are rated 4.5 bar (paper Sec. II), read as gauge like the
3 bar source (PLANT.md), i.e. 5.51 bar absolute. The default trip ``p_max`` = 4.0 bar
absolute sits below the rating under either reading (1.5 bar below the gauge reading, 0.5
below the absolute one) and just below the 4.01 bar absolute supply, so a bladder only reaches
it when something is wrong (an inlet stuck open, a failed regulator): in normal operation a
bladder stays within about 1 bar of ambient, since 0.47 bar of Delta p already takes the arm
to the 50 deg working-range limit (k = 1.86 rad/bar, paper eq. (4)). The 1.5 bar margin to
the gauge-read rating covers the detection-to-vent latency (up to three 5 ms ticks) even at
the fill rate of a failed regulator at 6 bar absolute, about 0.25 bar per tick with an inlet
fully open. ``p_src_max`` = 4.5 bar absolute (nominal supply plus 0.5 bar) catches such a
regulator failure before the bladders fill.

All pressures are absolute [Pa], angles [rad], temperatures [K].
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

from runtime.errors import ConfigError, SafetyError
from runtime.io.protocol import CommandFlags
from runtime.units import BAR, P_ATM, RAD_PER_DEG

BLADDER_RATING = 4.5 * BAR + P_ATM
"""Bladder rating, 4.5 bar read as gauge (paper Sec. II), absolute [Pa]."""


class Mode(enum.Enum):
    ARMED = "armed"
    HOLD = "hold"
    CLOSED = "closed"
    VENT = "vent"
    TRIPPED = "tripped"


SAFE_MODES = frozenset({Mode.CLOSED, Mode.VENT, Mode.TRIPPED})


class Trip(enum.Enum):
    """Why the supervisor latched the safe state."""

    OVERPRESSURE = "overpressure"
    SOURCE_OVERPRESSURE = "source_overpressure"
    PRESSURE_IMPLAUSIBLE = "pressure_implausible"
    TEMPERATURE = "temperature"
    ALPHA_RANGE = "alpha_range"
    BETA_RANGE = "beta_range"
    NON_FINITE = "non_finite"
    STUCK_SENSOR = "stuck_sensor"
    SENSOR_TIMEOUT = "sensor_timeout"
    ESTIMATOR_DIVERGED = "estimator_diverged"
    OVERRUNS = "overruns"
    DEVICE_LATCHED = "device_latched"
    SENSOR_INVALID = "sensor_invalid"
    DEVICE_NOT_FOLLOWING = "device_not_following"
    DEVICE_FAULT = "device_fault"


@dataclass(frozen=True)
class SupervisorConfig:
    """Trip limits and ladder lengths.

    Attributes:
        p0: ambient pressure [Pa].
        p_max: bladder trip pressure [Pa, absolute]; must be below :data:`BLADDER_RATING`.
        p_src_max: source trip pressure [Pa] (regulator failure, nominal 4.01 bar).
        p_min: readings below this are implausible (sensor fault) [Pa].
        t_min, t_max: plausible temperature range [K].
        alpha_max: working range |alpha| [rad] (50 deg, inside the +-55 deg end stops).
        beta_max: |beta| beyond which balancing cannot recover [rad] (20 deg).
        close_after, vent_after: consecutive missing sensor periods giving CLOSED and the
            SENSOR_TIMEOUT trip (one missing period gives HOLD).
        stuck_ticks: a reading of p_a (or p_b) bit-identical to the previous one on this
            many consecutive fresh ticks while a valve of that bladder commands flow trips
            STUCK_SENSOR (10: 50 ms; a live sensor with 200 Pa noise never repeats).
        stuck_min_duty, stuck_min_dp: a valve commands flow when its duty is at least
            ``stuck_min_duty`` and the pressure drop across it exceeds ``stuck_min_dp`` [Pa].
        estimator_norm_max: bound on the estimator state norm (normalised units, paper
            Sec. III-C: 1 = pi rad or 10 pi rad/s, so 2 is physically impossible).
        overrun_k, overrun_m: trip when k of the last m ticks overran (m <= 64).
        device_grace_ticks: a device LATCHED status is ignored this many ticks after arming
            (frames already in flight were made before the device saw the safe command).
        follow_lag_ticks: while the host commands ARM, DEVICE_NOT_FOLLOWING trips when the
            newest ARM command that a fresh frame with the ARMED bit acknowledged (its
            ``ack_sequence``) was sent more than this many ticks ago (8: 40 ms, the device's
            own link timeout); the bookkeeping is the plant interface's
            (:class:`runtime.loop.UdpPlant`).
        vent_open_margin, vent_close_margin: an exhaust opens above p0 + open margin and,
            once open, closes below p0 + close margin [Pa].
    """

    p0: float = P_ATM
    p_max: float = 4.0 * BAR
    p_src_max: float = 4.5 * BAR
    p_min: float = 0.5 * BAR
    t_min: float = 273.15
    t_max: float = 333.15
    alpha_max: float = 50.0 * RAD_PER_DEG
    beta_max: float = 20.0 * RAD_PER_DEG
    close_after: int = 2
    vent_after: int = 5
    stuck_ticks: int = 10
    stuck_min_duty: float = 0.1
    stuck_min_dp: float = 5e3
    estimator_norm_max: float = 2.0
    overrun_k: int = 3
    overrun_m: int = 20
    device_grace_ticks: int = 4
    follow_lag_ticks: int = 8
    vent_open_margin: float = 2e3
    vent_close_margin: float = 5e2

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"supervisor.{f.name}", f"must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ConfigError(f"supervisor.{f.name}", f"must be finite, got {value!r}")
        checks = [
            ("p_max", self.p0 < self.p_max < BLADDER_RATING, "must lie in (p0, 5.51e5 Pa)"),
            ("p_src_max", self.p_src_max > self.p0, "must exceed p0"),
            ("p_min", 0.0 < self.p_min < self.p0, "must lie in (0, p0)"),
            ("t_max", 0.0 < self.t_min < self.t_max, "needs 0 < t_min < t_max"),
            ("alpha_max", self.alpha_max > 0.0, "must be positive"),
            ("beta_max", self.beta_max > 0.0, "must be positive"),
            (
                "vent_after",
                1 <= self.close_after < self.vent_after,
                "needs 1 <= close_after < vent_after",
            ),
            ("stuck_ticks", self.stuck_ticks >= 2, "must be at least 2"),
            ("estimator_norm_max", self.estimator_norm_max > 0.0, "must be positive"),
            ("overrun_m", 1 <= self.overrun_k <= self.overrun_m <= 64, "needs 1 <= k <= m <= 64"),
            ("device_grace_ticks", self.device_grace_ticks >= 0, "must be >= 0"),
            ("follow_lag_ticks", self.follow_lag_ticks >= 1, "must be >= 1"),
            (
                "vent_open_margin",
                0.0 < self.vent_close_margin < self.vent_open_margin,
                "needs 0 < vent_close_margin < vent_open_margin",
            ),
        ]
        for name, ok, message in checks:
            if not ok:
                raise ConfigError(f"supervisor.{name}", f"{message} (got {getattr(self, name)!r})")
        ints = (
            "close_after",
            "vent_after",
            "stuck_ticks",
            "overrun_k",
            "overrun_m",
            "device_grace_ticks",
            "follow_lag_ticks",
        )
        for name in ints:
            if not isinstance(getattr(self, name), int):
                raise ConfigError(f"supervisor.{name}", "must be an integer")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> SupervisorConfig:
        """Build from a parsed config table, rejecting unknown keys (SI units)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"supervisor.{unknown[0]}", f"unknown key; allowed: {sorted(names)}")
        return cls(**dict(data))


class Sensors(Protocol):
    """What the supervisor reads from a sensor sample (a SensorFrame qualifies)."""

    p_src: float
    p_a: float
    p_b: float
    temperature: float
    alpha: float
    beta: float


@dataclass(frozen=True, slots=True)
class SensorValues:
    """A sensor sample from the in-process plant: pressures [Pa], temperature [K], angles [rad]."""

    p_src: float
    p_a: float
    p_b: float
    temperature: float
    alpha: float
    beta: float


class SupervisorInput(NamedTuple):
    """What the loop knows at the start of a tick (a NamedTuple: built every 5 ms, and a
    tuple costs a fifth of a frozen dataclass to make).

    Attributes:
        tick: tick counter of the 200 Hz loop.
        sensors: the sample that arrived since the previous tick, None if none did.
        duties: (4,) duties applied during the previous tick (for the stuck-sensor check).
        overrun: the previous tick missed its deadline.
        estimator_norm: norm of the estimator state, None on ticks without an estimate.
        sensor_invalid: an authenticated sensor frame with invalid content (a reserved
            field or an undefined status bit set, non-finite values) was dropped since the
            previous tick (``SensorPoll.invalid > 0``): a device fault, SENSOR_INVALID.
        device_latched: the fresh frame's LATCHED status bit (device watchdog tripped).
        invalid_detail: what was invalid (the rejection reasons), for the trip detail.
        device_lag_ticks: ticks since the device last showed that it follows the host's ARM
            commands (0 while the host does not command ARM); see ``follow_lag_ticks``.
        device_fault: a description when a fresh frame broke the protocol's rules for an
            authenticated device (``time_ns`` not increasing, an acknowledged sequence the
            host never sent); "" otherwise. Trips DEVICE_FAULT.
    """

    tick: int
    sensors: Sensors | None
    duties: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    overrun: bool = False
    estimator_norm: float | None = None
    sensor_invalid: bool = False
    device_latched: bool = False
    invalid_detail: str = ""
    device_lag_ticks: int = 0
    device_fault: str = ""


class SupervisorState(NamedTuple):
    """Everything the supervisor carries between ticks (immutable; a NamedTuple, as
    :class:`SupervisorInput`).

    Attributes:
        mode, reason: current mode and, when TRIPPED, the first fault; detail says what
            value tripped it; trip_tick is the tick it happened.
        missing: consecutive ticks without fresh sensor values.
        last: the last fresh sensor sample (checked again by :func:`rearm`).
        stuck: consecutive fresh samples whose (p_a, p_b) repeat the previous fresh sample's
            while flow is commanded (ticks without a sample neither count nor reset).
        overruns: bit mask of the last ``overrun_m`` ticks' overrun flags (bit 0 newest).
        armed_tick: tick of the latest :func:`rearm` (None before the first one).
        exhaust_open: (A, B) exhausts held open by the vent sequence.
        duties: (4,) duties of the safe modes (CLOSED, VENT, TRIPPED); None otherwise.
    """

    mode: Mode
    reason: Trip | None = None
    detail: str = ""
    trip_tick: int | None = None
    missing: int = 0
    last: Sensors | None = None
    stuck: tuple[int, int] = (0, 0)
    overruns: int = 0
    armed_tick: int | None = None
    exhaust_open: tuple[bool, bool] = (False, False)
    duties: tuple[float, float, float, float] | None = (0.0, 0.0, 0.0, 0.0)


def init(config: SupervisorConfig) -> SupervisorState:
    """Disarmed (VENT): nothing reaches the valves until :func:`rearm`."""
    return SupervisorState(mode=Mode.VENT)


def _known(p) -> bool:
    return p is not None and math.isfinite(p)


def safe_duties(
    mode: Mode,
    p_a: float | None,
    p_b: float | None,
    p0: float,
    *,
    exhaust_open: tuple[bool, bool] = (False, False),
    open_margin: float = 2e3,
    close_margin: float = 5e2,
) -> tuple[tuple[float, float, float, float], tuple[bool, bool]]:
    """Duties of a safe mode and the exhausts' new open state.

    CLOSED: all closed. VENT and TRIPPED: inlets (valves 1, 3) closed; each exhaust (valves
    2, 4) held fully open (duty 1, so it switches once, never pulses) while its bladder is
    above ``p0 + open_margin``, or above ``p0 + close_margin`` once open (hysteresis, so
    sensor noise near ambient cannot chatter it); then closed, since no flow is possible.
    An unknown pressure (None or non-finite) keeps that exhaust open: venting is the safe
    direction and an open valve on an empty bladder does not switch.

    Args:
        p_a, p_b: bladder pressures [Pa]; p0: ambient [Pa]; margins [Pa].
        exhaust_open: the exhausts' state after the previous tick.

    Raises:
        ConfigError: for ARMED or HOLD, which have no safe duties.
    """
    if mode is Mode.CLOSED:
        return (0.0, 0.0, 0.0, 0.0), (False, False)
    if mode not in SAFE_MODES:
        raise ConfigError(
            "mode",
            f"{mode} is not a safe mode; expected one of {sorted(m.value for m in SAFE_MODES)}",
        )

    def exhaust(p, was_open):
        if not _known(p):
            return True
        return p > p0 + (close_margin if was_open else open_margin)

    open_a = exhaust(p_a, exhaust_open[0])
    open_b = exhaust(p_b, exhaust_open[1])
    return (0.0, float(open_a), 0.0, float(open_b)), (open_a, open_b)


def _flow_commanded(config: SupervisorConfig, duties, p_src: float, p: float, inlet: int) -> bool:
    """Does the inlet or exhaust of one bladder (valve index ``inlet``, ``inlet + 1``) move air?"""
    filling = duties[inlet] >= config.stuck_min_duty and p_src - p > config.stuck_min_dp
    venting = duties[inlet + 1] >= config.stuck_min_duty and p - config.p0 > config.stuck_min_dp
    return filling or venting


def _sample_fault(config: SupervisorConfig, s: Sensors) -> tuple[Trip, str] | None:
    """The first limit a fresh sample violates, with a description, or None."""
    values = {n: getattr(s, n) for n in ("p_src", "p_a", "p_b", "temperature", "alpha", "beta")}
    for name, value in values.items():
        if not math.isfinite(value):
            return Trip.NON_FINITE, f"{name} = {value}"
    for name in ("p_a", "p_b"):
        if values[name] > config.p_max:
            return Trip.OVERPRESSURE, f"{name} = {values[name]:.0f} Pa > {config.p_max:.0f} Pa"
    if values["p_src"] > config.p_src_max:
        return (
            Trip.SOURCE_OVERPRESSURE,
            f"p_src = {values['p_src']:.0f} Pa > {config.p_src_max:.0f} Pa",
        )
    for name in ("p_src", "p_a", "p_b"):
        if values[name] < config.p_min:
            return (
                Trip.PRESSURE_IMPLAUSIBLE,
                f"{name} = {values[name]:.0f} Pa < {config.p_min:.0f} Pa",
            )
    if not config.t_min <= values["temperature"] <= config.t_max:
        return Trip.TEMPERATURE, f"temperature = {values['temperature']:.2f} K"
    if abs(values["alpha"]) > config.alpha_max:
        return (
            Trip.ALPHA_RANGE,
            f"|alpha| = {abs(values['alpha']):.3f} rad > {config.alpha_max:.3f}",
        )
    if abs(values["beta"]) > config.beta_max:
        return Trip.BETA_RANGE, f"|beta| = {abs(values['beta']):.3f} rad > {config.beta_max:.3f}"
    return None


def _stuck_counts(
    config: SupervisorConfig, state: SupervisorState, s: Sensors, duties
) -> tuple[int, int]:
    if state.last is None:
        return (0, 0)
    counts = []
    for i, name in enumerate(("p_a", "p_b")):
        now, before = getattr(s, name), getattr(state.last, name)
        flowing = _flow_commanded(config, duties, s.p_src, now, inlet=2 * i)
        counts.append(state.stuck[i] + 1 if (now == before and flowing) else 0)
    return counts[0], counts[1]


def update(
    config: SupervisorConfig, state: SupervisorState, inp: SupervisorInput
) -> SupervisorState:
    """One tick: check every trip condition, then choose the mode and the safe duties.

    A fault seen in this call already gives this tick's safe duties. A TRIPPED state keeps
    its first reason until :func:`rearm`.
    """
    mask = (1 << config.overrun_m) - 1
    overruns = ((state.overruns << 1) | int(bool(inp.overrun))) & mask
    s = inp.sensors
    fault: tuple[Trip, str] | None = None
    stuck = state.stuck
    if s is None:
        missing, last = state.missing + 1, state.last
    else:
        missing, last = 0, s
        fault = _sample_fault(config, s)
        stuck = _stuck_counts(config, state, s, inp.duties) if fault is None else (0, 0)
        worst = max(stuck)
        if worst >= config.stuck_ticks:
            name = "p_a" if stuck[0] >= stuck[1] else "p_b"
            fault = Trip.STUCK_SENSOR, f"{name} repeated on {worst} ticks with flow commanded"
    if fault is None and inp.sensor_invalid:
        what = inp.invalid_detail or "invalid content"
        fault = Trip.SENSOR_INVALID, f"authenticated sensor frame rejected: {what}"
    if fault is None and inp.device_fault:
        fault = Trip.DEVICE_FAULT, inp.device_fault
    norm = inp.estimator_norm
    if (
        fault is None
        and norm is not None
        and not (math.isfinite(norm) and norm <= config.estimator_norm_max)
    ):
        fault = Trip.ESTIMATOR_DIVERGED, f"estimator norm {norm} > {config.estimator_norm_max}"
    if fault is None and bin(overruns).count("1") >= config.overrun_k:
        fault = (
            Trip.OVERRUNS,
            f"{bin(overruns).count('1')} of the last {config.overrun_m} ticks overran",
        )
    armed_for = None if state.armed_tick is None else inp.tick - state.armed_tick
    if (
        fault is None
        and inp.device_latched
        and state.mode not in (Mode.VENT, Mode.TRIPPED)
        and armed_for is not None
        and armed_for >= config.device_grace_ticks
    ):
        fault = Trip.DEVICE_LATCHED, "device watchdog latched while armed"
    if (
        fault is None
        and inp.device_lag_ticks > config.follow_lag_ticks
        and state.mode not in (Mode.VENT, Mode.TRIPPED)
    ):
        fault = (
            Trip.DEVICE_NOT_FOLLOWING,
            f"the newest ARM command the device acknowledged while armed was sent "
            f"{inp.device_lag_ticks} ticks ago (limit {config.follow_lag_ticks})",
        )
    if fault is None and missing >= config.vent_after:
        fault = Trip.SENSOR_TIMEOUT, f"{missing} consecutive sensor periods missing"

    reason, detail, trip_tick = state.reason, state.detail, state.trip_tick
    if state.mode is Mode.TRIPPED:
        mode = Mode.TRIPPED
    elif fault is not None:
        mode, (reason, detail), trip_tick = Mode.TRIPPED, fault, inp.tick
    elif state.mode is Mode.VENT:
        mode = Mode.VENT
    elif missing == 0:
        mode = Mode.ARMED
    elif missing < config.close_after:
        mode = Mode.HOLD
    else:
        mode = Mode.CLOSED

    exhaust_open, duties = (False, False), None
    if mode in SAFE_MODES:
        sample = s if s is not None else (last if missing == 1 else None)
        duties, exhaust_open = safe_duties(
            mode,
            None if sample is None else sample.p_a,
            None if sample is None else sample.p_b,
            config.p0,
            exhaust_open=state.exhaust_open,
            open_margin=config.vent_open_margin,
            close_margin=config.vent_close_margin,
        )
    return SupervisorState(
        mode=mode,
        reason=reason,
        detail=detail,
        trip_tick=trip_tick,
        missing=missing,
        last=last,
        stuck=stuck,
        overruns=overruns,
        armed_tick=state.armed_tick,
        exhaust_open=exhaust_open,
        duties=duties,
    )


def rearm(config: SupervisorConfig, state: SupervisorState, *, tick: int) -> SupervisorState:
    """Leave VENT or TRIPPED for ARMED: the explicit operator action.

    Raises:
        SafetyError: when already armed, when the latest tick had no fresh sensor sample,
            or when that sample would trip (the message says which limit).
    """
    if state.mode not in (Mode.VENT, Mode.TRIPPED):
        raise SafetyError(f"rearm: supervisor is {state.mode.value}, not vent/tripped")
    if state.last is None or state.missing > 0:
        raise SafetyError("rearm: no fresh sensor sample on the latest tick")
    fault = _sample_fault(config, state.last)
    if fault is not None:
        raise SafetyError(f"rearm: {fault[0].value}: {fault[1]}")
    return SupervisorState(mode=Mode.ARMED, last=state.last, armed_tick=tick, duties=None)


def disarm(state: SupervisorState) -> SupervisorState:
    """Operator stop: VENT (a TRIPPED state stays TRIPPED, keeping its reason)."""
    if state.mode is Mode.TRIPPED:
        return state
    return state._replace(mode=Mode.VENT, duties=(0.0, 0.0, 0.0, 0.0))


def select_duties(state: SupervisorState, *, controller, previous):
    """The duties to apply this tick: the controller's when ARMED, ``previous`` when HOLD,
    the safe duties otherwise."""
    if state.mode is Mode.ARMED:
        return controller
    if state.mode is Mode.HOLD:
        return previous
    return state.duties


def command_flags(mode: Mode) -> CommandFlags:
    """The command flag a UDP bridge sends for a mode (the device runs its own vent)."""
    if mode in (Mode.ARMED, Mode.HOLD):
        return CommandFlags.ARM
    if mode is Mode.CLOSED:
        return CommandFlags.CLOSED
    return CommandFlags.VENT
