"""The emulated bridge device: command handling, the watchdog stages and the duties it
applies, on an explicit clock [ns] (no sockets, no plant; :mod:`runtime.io.emulator` runs it).

Device-side watchdog (:class:`DeviceLogic`), timed from the arrival of the last valid
command: stage 1 at 40 ms, inlets (valves 1, 3) forced closed, exhausts keep their last
commanded duty while the bladder is above ambient; stage 2 at 100 ms, vent: exhausts
(valves 2, 4) held open until the bladder is at ambient, then all closed. The device acts at
tick (PWM period) boundaries, so a stage starts at the first tick at which the command age
plus the time to the next tick plus 1 ms reaches its threshold (on schedule: an age of
34-39 ms and 94-99 ms; when the emulator runs behind, the time to the next tick is the
recent tick cost, so it acts earlier): the valves are in the stage's state no later than
40/100 ms after the last command unless the process is descheduled for more than 1 ms
beyond that expectation (each watchdog event records this ``overshoot_ms``). A stage that
interrupts ARM latches (status LATCHED, ARM refused) until a VENT or CLOSED command; after
the host's VENT or CLOSED (its clean shutdown) the stages run without latching. An ARM
refused while latched is acknowledged but does not restart the watchdog (docs/protocol.md).
"""

from __future__ import annotations

import math

from runtime.io.protocol import CommandFlags, CommandFrame, DeviceStatus
from runtime.paper import INNER_RATE_HZ
from runtime.supervisor import Mode, safe_duties

PERIOD_NS = round(1e9 / INNER_RATE_HZ)  # one PWM period (tick), 5 ms
INLET_TIMEOUT_NS = 40_000_000
VENT_TIMEOUT_NS = 100_000_000
TICK_MARGIN_NS = 1_000_000


def watchdog_stage(age_ns: int, *, next_ns: int = PERIOD_NS) -> int:
    """0 (link ok), 1 (inlets closed) or 2 (vent) for a tick starting ``age_ns`` after the
    last valid command, when the next tick (the next chance to change a valve) starts
    ``next_ns`` from now. A stage starts as soon as waiting for the next tick plus
    :data:`TICK_MARGIN_NS` would reach its threshold, so it holds by the threshold even for
    the worst phase of the command within the tick and a tick up to 1 ms late."""
    lead = next_ns + TICK_MARGIN_NS
    if age_ns + lead >= VENT_TIMEOUT_NS:
        return 2
    return 1 if age_ns + lead >= INLET_TIMEOUT_NS else 0


class DeviceLogic:
    """The bridge firmware's command handling and watchdog, on an explicit clock [ns].

    Args:
        start_ns: power-up time; counts as the last command until one arrives.
        p0: ambient pressure [Pa]; open_margin, close_margin: vent hysteresis [Pa].
    """

    def __init__(
        self, *, start_ns: int, p0: float, open_margin: float = 2e3, close_margin: float = 5e2
    ):
        self.p0, self.open_margin, self.close_margin = p0, open_margin, close_margin
        self.last: CommandFrame | None = None
        self.last_arrival_ns = start_ns
        self.link_ns: int | None = None
        self.ack = 0
        self.latched = True
        self.stage = 0
        self.exhaust_open = (False, False)
        self.commanded_exhaust = (0.0, 0.0)
        self.arm_refused = 0
        self.max_gap_ns = 0
        self.events: list[dict] = []
        self._start_ns = start_ns
        self._venting = False
        self._expected_ns: int | None = None

    def _event(self, now_ns: int, name: str, **extra) -> None:
        event = {
            "event": name,
            "t_s": (now_ns - self._start_ns) / 1e9,
            "device_ns": now_ns,
            "age_ms": (now_ns - self.last_arrival_ns) / 1e6,
            **extra,
        }
        if self.last is not None:
            event["last_command_sequence"] = self.last.sequence
            event["last_command_host_ns"] = self.last.time_ns
        self.events.append(event)

    def on_command(self, frame: CommandFrame, now_ns: int) -> None:
        """A valid command arrived at ``now_ns``.

        Every valid command is acknowledged (``ack``) and keeps LINK_OK. An ARM refused
        while latched changes nothing else: it neither becomes the command acted on nor
        restarts the watchdog, so a latched device goes on to stage 2 (vent) unless a VENT
        or CLOSED arrives. Any other command restarts the watchdog (stage 0); VENT and
        CLOSED clear the latch.
        """
        if self.link_ns is not None:
            self.max_gap_ns = max(self.max_gap_ns, now_ns - self.link_ns)
        self.link_ns, self.ack = now_ns, frame.sequence
        if frame.flags is CommandFlags.ARM and self.latched:
            self.arm_refused += 1
            return
        self.last, self.last_arrival_ns, self.stage = frame, now_ns, 0
        if frame.flags is CommandFlags.ARM:
            return
        self.commanded_exhaust = (0.0, 0.0)
        if self.latched:
            self.latched = False
            self._event(now_ns, "latch_cleared")

    def _vent(self, p_a: float, p_b: float) -> tuple[float, float, float, float]:
        duties, self.exhaust_open = safe_duties(
            Mode.VENT,
            p_a,
            p_b,
            self.p0,
            exhaust_open=self.exhaust_open,
            open_margin=self.open_margin,
            close_margin=self.close_margin,
        )
        return duties

    def step(
        self, now_ns: int, p_a: float, p_b: float, *, next_ns: int = PERIOD_NS
    ) -> tuple[tuple[float, ...], DeviceStatus]:
        """Duties for the tick starting at ``now_ns`` and the status bits to report.

        ``p_a``, ``p_b``: the device's own pressure readings [Pa] (NaN when a sensor fails);
        ``next_ns``: expected time to the next tick [ns] (longer than a period when the
        emulator runs behind, so the watchdog acts earlier).
        """
        age = now_ns - self.last_arrival_ns
        stage = watchdog_stage(age, next_ns=next_ns)
        # how much later than the previous tick expected this one starts: beyond
        # TICK_MARGIN_NS the process was descheduled and a stage may come late
        overshoot = 0 if self._expected_ns is None else now_ns - self._expected_ns
        self._expected_ns = now_ns + next_ns
        flags = None if self.last is None else self.last.flags
        if stage > self.stage:
            # a stage latches only when it interrupts ARM: after a VENT or CLOSED the host
            # had already made the device safe (its clean shutdown), see docs/protocol.md
            interrupts = flags is CommandFlags.ARM
            self.stage, self.latched = stage, self.latched or interrupts
            name = "watchdog_vent" if stage == 2 else "watchdog_inlets_closed"
            self._event(
                now_ns, name, next_ms=next_ns / 1e6, overshoot_ms=overshoot / 1e6,
                latched=self.latched,
            )  # fmt: skip
        status = DeviceStatus(0)
        if self.link_ns is not None and now_ns - self.link_ns < INLET_TIMEOUT_NS:
            status |= DeviceStatus.LINK_OK
        if self.latched:
            status |= DeviceStatus.LATCHED
        status |= (DeviceStatus(0), DeviceStatus.WD_INLETS_CLOSED, DeviceStatus.WD_VENT)[self.stage]
        # a VENT command keeps venting through stage 1; stage 2 vents whatever was commanded
        venting = self.stage == 2 or flags is CommandFlags.VENT
        if venting:
            duties = self._vent(p_a, p_b)
        else:
            self.exhaust_open = (False, False)
            duties = (0.0, 0.0, 0.0, 0.0)  # CLOSED, or power-up before any safe command
            if flags is CommandFlags.ARM and self.stage == 1:
                keep = [
                    d if math.isfinite(p) and p > self.p0 + self.open_margin else 0.0
                    for d, p in zip(self.commanded_exhaust, (p_a, p_b), strict=True)
                ]
                duties = (0.0, keep[0], 0.0, keep[1])
            elif flags is CommandFlags.ARM and not self.latched:
                duties = self.last.duties
                self.commanded_exhaust = (duties[1], duties[3])
                status |= DeviceStatus.ARMED
        if any(self.exhaust_open):
            status |= DeviceStatus.VENT_ACTIVE
        elif self._venting and venting:
            self._event(now_ns, "vent_complete")
        self._venting = venting and any(self.exhaust_open)
        return duties, status
