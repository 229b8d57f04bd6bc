"""The runtime loop: 200 Hz inner loop, 50 Hz outer loop, supervisor first, every tick.

Each 200 Hz tick reads the sensors, runs the supervisor, then the pressure loop and jitter
on the measured pressures and angle, and writes four duties; every ``outer_every``-th tick
the outer law runs first on the motion-capture measurement, and its input is applied
``compute_delay_ticks`` ticks later. The duties reach the valves only through the
supervisor (:func:`runtime.supervisor.select_duties`): safe duties when it is not armed.

Plants: :class:`SimPlant` (in-process numpy plant, the default) and :class:`UdpPlant`
(a bridge to hardware or to the plant emulator). With the simulated plant the order of
operations, the measurement model and the noise rows are those of
``synthesis.closed_loop``, so a lockstep run reproduces synthesis's jax evaluation.

Pacing: ``lockstep`` runs as fast as possible (simulated plant only); ``realtime`` paces
each tick to an absolute deadline (sleep, then spin the last stretch); an overrun is
counted and its missed deadlines are skipped, never caught up in a burst.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from runtime import scalarxp
from runtime import supervisor as sv
from runtime.artifact import Controller
from runtime.control.lqg import lqg_init, reference_point, reference_unit
from runtime.control.mpc import DaqpSettings, MpcSolver
from runtime.control.schedule import (
    inner_tick,
    lqg_law,
    mpc_law,
    outer_tick,
    schedule_init,
)
from runtime.control.slew import flow_slew, flow_slew_model
from runtime.errors import ConfigError
from runtime.io.protocol import CONTENT_REJECTS, CommandFlags, DeviceStatus  # not per tick
from runtime.paper import INNER_RATE_HZ
from runtime.physics.params import PlantParams
from runtime.physics.plant import (
    ALPHA,
    ALPHA_RATE,
    BETA,
    BETA_RATE,
    P_A,
    P_B,
    PlantState,
    StepConfig,
    advance_tick_unrolled,
    initial_state,
    mocap_measurement,
    pressure_measurement,
)

SPIN_S = 1.5e-3  # normal scheduling: sleep until this long before a deadline, then spin
# Under SCHED_FIFO the wake-up is prompt but on a shared VM can still overshoot by a few
# tenths of a ms, so the last 0.5 ms is spun (10% of a tick): the shortest spin tried with which
# no tick was late (measurements: README.md, "Runtime: deploy").
SPIN_FIFO_S = 5e-4
LATE_S = 0.5e-3  # a tick starting later than this after its deadline counts as late


@dataclass(frozen=True)
class RunOptions:
    """duration [s]; beta0 [rad] initial pendulum deflection (simulated plant); pacing."""

    duration: float = 10.0
    beta0: float = float(np.radians(5.0))
    realtime: bool = False


def noise_rows(seed: int, n_ticks: int) -> np.ndarray:
    """(n_ticks, 5) standard normals (mocap alpha, beta; p_src, p_A, p_B) for a seed."""
    return np.random.default_rng(seed).standard_normal((n_ticks, 5))


class LinkHealth(NamedTuple):
    """What a plant interface knows about its link at the start of a tick (supervisor
    inputs, see :class:`runtime.supervisor.SupervisorInput`)."""

    sensor_invalid: bool = False
    invalid_detail: str = ""
    device_latched: bool = False
    device_lag_ticks: int = 0
    device_fault: str = ""


HEALTHY = LinkHealth()


class SimPlant:
    """The numpy plant with the sensor model of ``synthesis.closed_loop``.

    Motion capture sees the state through its latency (interpolated between tick states),
    pressure sensors see the current state; noise row ``k`` serves tick ``k``. Scenario
    disturbances as in ``synthesis.closed_loop.simulate_closed_loop``: ``kicks`` and
    ``pushes`` (n_ticks,) add to the pendulum and arm rates [rad/s] at the start of a
    tick; ``supply`` (n_ticks,) is the source pressure [Pa absolute] of each tick (None:
    the plant's own).
    """

    def __init__(
        self,
        plant: PlantParams,
        step: StepConfig,
        noise,
        *,
        beta0: float,
        kicks=None,
        pushes=None,
        supply=None,
    ):
        self.plant, self.step, self.noise = plant, step, noise
        self.kicks = np.zeros(noise.shape[0]) if kicks is None else kicks
        self.pushes = np.zeros(noise.shape[0]) if pushes is None else pushes
        self.supply = supply
        self._by_supply: dict[float, PlantParams] = {}  # a drop has two values: build each once
        self.state = initial_state(plant, step, xp=np, beta=beta0)
        self.x_prev = self.state.x
        self.latency = min(max(plant.sensors.mocap_latency * step.tick_rate, 0.0), 1.0)

    def _plant_at(self, k: int) -> PlantParams:
        if self.supply is None:
            return self.plant
        p_src = float(self.supply[k])
        if p_src not in self._by_supply:  # replace() validates the whole file: not per tick
            self._by_supply[p_src] = self.plant.replace(**{"supply.p_src": p_src})
        return self._by_supply[p_src]

    def prepare(self) -> sv.SensorValues:
        """The first sample, before arming (the plant does not move)."""
        return self.sample(0)

    def sample(self, k: int) -> sv.SensorValues:
        x, nz = self.state.x, self.noise[k]
        seen = x + self.latency * (self.x_prev - x)
        mocap = mocap_measurement(self.plant, seen, nz[0:2], xp=np)
        p = pressure_measurement(self._plant_at(k), x, nz[2:5], xp=np)
        return sv.SensorValues(
            p_src=float(p[0]),
            p_a=float(p[1]),
            p_b=float(p[2]),
            temperature=self.plant.gas.T,
            alpha=float(mocap[0]),
            beta=float(mocap[1]),
        )

    def apply(self, k: int, duty, mode: sv.Mode) -> None:
        x = self.state.x.copy()
        x[BETA_RATE] += self.kicks[k]
        x[ALPHA_RATE] += self.pushes[k]
        self.x_prev = self.state.x
        kicked = PlantState(x, self.state.dp_history, self.state.duty_prev)
        self.state = advance_tick_unrolled(
            self._plant_at(k), kicked, np.asarray(duty), self.step, xp=np
        )

    def truth(self) -> dict[str, float]:
        x = self.state.x
        return {"alpha": x[ALPHA], "beta": x[BETA], "p_a": x[P_A], "p_b": x[P_B]}

    def health(self, k: int) -> LinkHealth:
        return HEALTHY

    def shutdown(self) -> dict:
        """Nothing to do: the simulated plant ends with the run (its last tick's duties
        were already the supervisor's safe ones after a trip)."""
        return {"simulated": True}


RESEND_S = 1.0 / INNER_RATE_HZ
"""Start-up and shutdown: commands are resent once a tick [s]."""
ARM_WAIT_S = 2.0
"""Start-up: how long the host waits for an unlatched frame acknowledging its VENT [s]."""
SHUTDOWN_VENT_S = 3.0
"""Shutdown: longest VENT phase [s] (a bladder at 4 bar empties in well under a second)."""
SHUTDOWN_LOST_S = 0.1
"""Shutdown: no fresh frame for this long [s] ends it (device lost; its watchdog vents)."""
SHUTDOWN_CLOSE_S = 0.1
"""Shutdown: how long the host sends CLOSED waiting for the device to acknowledge it [s]."""
_ZERO = (0.0, 0.0, 0.0, 0.0)


class UdpPlant:
    """A valve/sensor bridge over UDP (``runtime.io.udp.UdpBridge``), with the host's checks
    of docs/protocol.md: the device's ``time_ns`` must increase from frame to frame, its
    ``ack_sequence`` must name a command the host sent, and while the host commands ARM the
    newest ARM command acknowledged by a frame with the ARMED bit must have been sent at
    most ``follow_lag_ticks`` ticks ago (:attr:`LinkHealth.device_lag_ticks` is its age
    in ticks, counted from the start of the current run of ARM commands at most; beyond
    the limit the supervisor trips).

    Args:
        bridge: the UDP bridge. follow_lag_ticks: see :class:`SupervisorConfig`.
        clock: monotonic clock [s] (start-up and shutdown pacing).
    """

    def __init__(self, bridge, *, follow_lag_ticks: int = 8, clock=time.perf_counter):
        self.bridge = bridge
        self.follow_lag = follow_lag_ticks
        self.clock = clock
        self.invalid = 0
        self.latched = False
        self.status = 0
        self.checks = {"time_ns_not_increasing": 0, "ack_never_sent": 0}
        self.statuses_seen = 0  # OR of every status word received
        self.events: list[tuple[str, str, dict]] = []
        self._invalid_detail = ""
        self._fault = ""
        self._sent: dict[int, tuple[int, int]] = {}  # sequence -> (tick, flags)
        self._arm_from: int | None = None
        self._last_follow: int | None = None
        self._last_time_ns: int | None = None
        self._rejects_seen: set = set()
        self._tick = -1

    # -- commands and frames --------------------------------------------------------------

    def _send(self, tick: int, duties, flags) -> int:

        if flags is not CommandFlags.ARM:
            duties = _ZERO  # duties must be zero without ARM (docs/protocol.md)
        seq = self.bridge.send_command(duties, flags)
        self._sent[seq] = (tick, int(flags))
        if len(self._sent) > 256:
            del self._sent[next(iter(self._sent))]
        return seq

    def _poll(self, tick: int):
        """Poll the bridge, apply the host's frame checks; the newest acceptable frame."""

        poll = self.bridge.poll()
        self.invalid = poll.invalid
        if poll.invalid:
            self._invalid_detail = ", ".join(r.value for r in poll.rejected if r in CONTENT_REJECTS)
        for reason in poll.rejected:
            if reason not in self._rejects_seen:
                self._rejects_seen.add(reason)
                self.events.append(
                    ("rejection", f"first {reason.value} rejection", {"reason": reason.value})
                )
        frame = poll.frame
        if frame is None:
            return None
        if self._last_time_ns is not None and frame.time_ns <= self._last_time_ns:
            self.checks["time_ns_not_increasing"] += 1
            self._fault = (
                f"device time_ns {frame.time_ns} not after the previous frame's "
                f"{self._last_time_ns} (frame dropped)"
            )
            return None
        self._last_time_ns = frame.time_ns
        ack = frame.ack_sequence
        if ack > self.bridge.last_sequence:
            self.checks["ack_never_sent"] += 1
            self._fault = f"device acknowledged command {ack}, which the host never sent"
        status = int(frame.status)
        if status != self.status:
            self.events.append(
                ("device_status", f"status {status:#x}", {"status": status, "bits": _bits(status)})
            )
        self.status = status
        self.statuses_seen |= status
        self.latched = bool(status & DeviceStatus.LATCHED)
        sent = self._sent.get(ack)
        if status & DeviceStatus.ARMED and sent is not None and sent[1] == CommandFlags.ARM:
            # the newest ARM command the device is known to have acted on: when it was sent
            self._last_follow = (
                sent[0] if self._last_follow is None else max(self._last_follow, sent[0])
            )
        return frame

    # -- the loop's interface --------------------------------------------------------------

    def prepare(self, *, timeout: float = ARM_WAIT_S):
        """Start-up: command VENT every 5 ms until a fresh frame acknowledges one of these
        VENTs without the device's LATCHED bit (the device refuses ARM after power-up or a
        watchdog stage until it has seen a safe command); returns that frame, or None when
        none came within ``timeout`` (the run is then refused)."""

        deadline = self.clock() + timeout
        first = None
        while self.clock() < deadline:
            seq = self._send(-1, _ZERO, CommandFlags.VENT)
            first = first or seq
            time.sleep(RESEND_S)
            frame = self._poll(-1)
            if frame is not None and not self.latched and frame.ack_sequence >= first:
                return frame
        return None

    def sample(self, k: int):
        self._tick = k
        return self._poll(k)

    def health(self, k: int) -> LinkHealth:
        lag = 0
        if self._arm_from is not None:
            since = self._arm_from if self._last_follow is None else self._last_follow
            lag = k - max(since, self._arm_from)  # ticks since that command was sent
        return LinkHealth(
            sensor_invalid=self.invalid > 0,
            invalid_detail=self._invalid_detail if self.invalid else "",
            device_latched=self.latched,
            device_lag_ticks=lag,
            device_fault=self._fault,
        )

    def apply(self, k: int, duty, mode: sv.Mode) -> None:

        flags = sv.command_flags(mode)
        if flags is CommandFlags.ARM:
            if self._arm_from is None:
                self._arm_from = k
        else:
            self._arm_from = None
        self._send(k, tuple(float(d) for d in duty), flags)

    def truth(self) -> dict[str, float]:
        return {}

    def shutdown(self) -> dict:
        """The host's clean shutdown (docs/protocol.md, *Shutdown*): VENT every 5 ms until a
        fresh frame acknowledges a VENT with neither VENT_ACTIVE nor ARMED (the bladders are
        at ambient), then CLOSED until a frame acknowledges it. Stops early when no fresh
        frame comes for :data:`SHUTDOWN_LOST_S` (the device is gone; its watchdog vents),
        and sends no CLOSED unless the vent completed (the device keeps venting)."""

        t0 = self.clock()
        result = {"vented": False, "closed_acknowledged": False, "device_lost": False}
        busy = DeviceStatus.VENT_ACTIVE | DeviceStatus.ARMED
        last_fresh, first = t0, None
        while True:
            seq = self._send(self._tick, _ZERO, CommandFlags.VENT)
            first = first or seq
            time.sleep(RESEND_S)
            now = self.clock()
            frame = self._poll(self._tick)
            if frame is not None:
                last_fresh = now
                if frame.ack_sequence >= first and not frame.status & busy:
                    result["vented"] = True
                    break
            elif now - last_fresh > SHUTDOWN_LOST_S:
                result["device_lost"] = True
                break
            if now - t0 > SHUTDOWN_VENT_S:
                break
        if result["vented"]:
            t1, first = self.clock(), None
            while self.clock() - t1 < SHUTDOWN_CLOSE_S:
                seq = self._send(self._tick, _ZERO, CommandFlags.CLOSED)
                first = first or seq
                time.sleep(RESEND_S)
                frame = self._poll(self._tick)
                if frame is not None and frame.ack_sequence >= first:
                    result["closed_acknowledged"] = True
                    break
        result["duration_ms"] = (self.clock() - t0) * 1e3
        result["final_command"] = "closed" if result["vented"] else "vent"
        return result

    def link_summary(self) -> dict:
        """Every counter of the link: the bridge's (sent, received, rejections by reason,
        every reason listed) and the host's frame checks; the device's status bits seen."""
        import dataclasses

        counters = dataclasses.asdict(self.bridge.counters)
        return {
            **counters,
            "host_checks": dict(self.checks),
            "local": self.bridge.local_address,
            "peer": self.bridge.peer_address,
            "device_emulated": bool(self.statuses_seen & DeviceStatus.EMULATED),
            "device_fault_injected": bool(self.statuses_seen & DeviceStatus.FAULT_INJECTED),
            "device_status_bits_seen": _bits(self.statuses_seen),
        }


def _bits(status: int) -> list[str]:

    return [b.name for b in DeviceStatus if status & b]


@contextlib.contextmanager
def realtime_priority():
    """Raise this process's scheduling priority for a real-time run, where permitted.

    Tries SCHED_FIFO (priority 10) first: a FIFO task is woken without delay even with every
    core busy, so the loop sleeps to ``SPIN_FIFO_S`` before each deadline and spins only that
    last stretch (10% of a tick, far below the kernel's RT throttling, which makes long spins
    under FIFO stall; measured in README.md, "Runtime: deploy"). Without that privilege it tries
    nice -15 and spins the last ``SPIN_S``. Yields the spin window [s] to pass to :func:`run`;
    the previous policy is restored afterwards.
    """
    policy, nice = os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        spin = SPIN_FIFO_S
    except (OSError, AttributeError):
        try:
            os.setpriority(os.PRIO_PROCESS, 0, -15)
        except OSError:
            pass
        spin = SPIN_S
    try:
        yield spin
    finally:
        try:
            os.sched_setscheduler(0, policy, os.sched_param(0))
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except OSError:
            pass


def _wait_until(deadline: float, spin: float) -> float:
    """Sleep until ``spin`` before ``deadline``, spin the rest; return the lateness [s]."""
    now = time.perf_counter()
    if deadline - now > spin:
        time.sleep(deadline - now - spin)
    while time.perf_counter() < deadline:
        pass
    return time.perf_counter() - deadline


def supervisor_config(controller: Controller, plant_p0: float) -> sv.SupervisorConfig:
    """Supervisor limits from the artifact (pressure trip, working range, recovery angle)."""
    lim = controller.limits
    return sv.SupervisorConfig(
        p0=plant_p0, p_max=lim["p_trip"], alpha_max=lim["alpha_max"], beta_max=lim["beta_max"]
    )


END_COMPLETED = "completed"
END_REFUSED = "refused_to_arm"
END_INTERRUPTED = "interrupted"


def run(
    controller: Controller,
    plant,
    *,
    n_ticks: int,
    realtime: bool,
    p0: float,
    telemetry=None,
    on_tick=None,
    spin: float = SPIN_S,
    end_on_trip: bool = True,
    reference: np.ndarray | None = None,
) -> tuple[dict[str, np.ndarray], dict]:
    """Run ``controller`` against ``plant`` (SimPlant or UdpPlant) for ``n_ticks`` ticks.

    The run ends early at a supervisor trip (``end_on_trip``; otherwise it goes on in the
    latched safe state, as synthesis's replay wants), and is refused when the plant gives
    no sample to arm on or the first sample violates a limit. Every way out, an exception
    included, ends with ``plant.shutdown()`` (UDP: VENT until vented, then CLOSED).

    Returns per-tick columns of the ticks run (measured and, for the simulated plant, true
    angles and pressures; ``fresh``: a sample arrived that tick; duties; set points;
    timing; mode) and a summary whose ``end_reason`` is ``"completed"``, a trip reason
    (:class:`runtime.supervisor.Trip` value) or ``"refused_to_arm"``, with ``end_detail``.
    ``telemetry`` is an optional ``runtime.telemetry.TelemetryWriter`` (ticks, and events:
    mode changes, the trip, link rejections, the end); ``on_tick(k, record)`` a callback;
    ``spin`` the busy-wait window before each deadline (see :func:`realtime_priority`).
    ``reference``: None (regulate to alpha = 0) or (n_ticks,) arm reference alpha_ref [rad]
    per tick, read at each outer tick (an LQG or linear-MPC artifact; the NMPC has none).

    Raises:
        ConfigError: a reference for an NMPC artifact or of the wrong shape, before arming.
    """
    if reference is not None:
        reference = np.asarray(reference, dtype=float)
        if reference.shape != (n_ticks,) or not np.all(np.isfinite(reference)):
            raise ConfigError(
                "reference", f"expected {n_ticks} finite angles [rad], got shape {reference.shape}"
            )
        if controller.nmpc is not None:
            raise ConfigError(
                "reference", "the NMPC artifact does not track an arm reference (no reference "
                "in its cost); run an LQG or linear-MPC artifact",
            )  # fmt: skip
    cfg = supervisor_config(controller, p0)
    end = {"reason": END_INTERRUPTED, "detail": "the run was interrupted", "tick": None}
    shutdown: dict = {}
    state = {"ticks": 0}
    try:
        cols, summary = _run_ticks(
            controller, plant, cfg, n_ticks, realtime, telemetry, on_tick, spin, end_on_trip, end,
            state, reference,
        )  # fmt: skip
    finally:
        shutdown = plant.shutdown() if hasattr(plant, "shutdown") else {}
        _drain_events(plant, telemetry, state["ticks"])
        if telemetry is not None:
            link = plant.link_summary() if hasattr(plant, "link_summary") else None
            telemetry.log_event(
                "end", end["detail"], tick=end["tick"], reason=end["reason"],
                detail=end["detail"], shutdown=shutdown, link=link,
            )  # fmt: skip
    summary["shutdown"] = shutdown
    if hasattr(plant, "link_summary"):
        summary["link"] = plant.link_summary()
    return cols, summary


def _drain_events(plant, telemetry, tick) -> None:
    events = getattr(plant, "events", None)
    if not events:
        return
    if telemetry is not None:
        for kind, message, data in events:
            telemetry.log_event(kind, message, tick=tick, **data)
    events.clear()


def _run_ticks(
    controller, plant, cfg, n_ticks, realtime, telemetry, on_tick, spin, end_on_trip, end, state,
    reference,
):  # fmt: skip
    law, every, delay = controller.law, controller.outer_every, controller.compute_delay_ticks
    sup = sv.init(cfg)
    first = plant.prepare()
    refusal = None
    if first is None:
        refusal = "no sensor frame from an unlatched device acknowledging VENT within 2 s"
    else:
        sup = sv.update(cfg, sup, sv.SupervisorInput(tick=0, sensors=first))
        try:
            sup = sv.rearm(cfg, sup, tick=0)
        except sv.SafetyError as exc:
            refusal = str(exc)
    if refusal is not None:
        end.update(reason=END_REFUSED, detail=refusal, tick=0)
        _drain_events(plant, telemetry, 0)
        summary = summarize({}, late_ticks=0, n_ticks=n_ticks, ticks_run=0, every=every)
        summary.update(_end_fields(end, [], sup, 1.0 / controller.inner_hz))
        return {}, summary
    if telemetry is not None:
        telemetry.log_event("arm", "armed", tick=0, mode=sup.mode.value)
    law_update, law_params, solver, solve_info = _outer_law(controller, realtime=realtime)
    unit = None if reference is None else reference_unit(law)
    ctrl = schedule_init(
        controller.pressure,
        lqg_init(law, xp=np),
        (first.p_src, first.p_a, first.p_b),
        first.alpha,
        xp=scalarxp,
    )
    mpc_fallbacks = 0
    prev_duty = (0.0, 0.0, 0.0, 0.0)
    names = (
        "t",
        "alpha",
        "beta",
        "p_a",
        "p_b",
        "alpha_true",
        "beta_true",
        "p_a_true",
        "p_b_true",
        "u",
        "late_s",
        "compute_s",
        "p_a_des",
        "p_b_des",
    )
    cols = {k: np.full(n_ticks, np.nan) for k in names}
    fresh = np.zeros(n_ticks, dtype=bool)
    duties = np.zeros((n_ticks, 4))
    modes: list[str] = []
    period = 1.0 / controller.inner_hz
    start = time.perf_counter()
    late = overrun_streak = max_outer_miss_streak = 0
    overrun = safe_entered = False
    trips: list[str] = []
    last_sample = first
    mode_before = sup.mode
    ran = 0
    health = getattr(plant, "health", None)  # optional, as shutdown(): a bare plant has none
    for k in range(n_ticks):
        if realtime:
            lag = _wait_until(start + k * period, spin)
            overrun = lag > LATE_S
            if lag > period:  # overrun: skip the missed deadlines, do not catch up
                start += (lag // period) * period
            cols["late_s"][k] = max(lag, 0.0)
            late += overrun
        sample = plant.sample(k)
        t0 = time.perf_counter()
        link = health(k) if health is not None else HEALTHY
        sup = sv.update(
            cfg,
            sup,
            sv.SupervisorInput(
                tick=k,
                sensors=sample,
                duties=prev_duty,
                overrun=overrun,
                estimator_norm=math.hypot(*ctrl.law.x_hat.tolist()),
                sensor_invalid=link.sensor_invalid,
                device_latched=link.device_latched,
                invalid_detail=link.invalid_detail,
                device_lag_ticks=link.device_lag_ticks,
                device_fault=link.device_fault,
            ),
        )
        if sample is not None:
            last_sample = sample
            fresh[k] = True
        s = last_sample
        phase = k % every
        if phase == 0:
            if realtime and overrun and k > 0:
                overrun_streak += 1
                max_outer_miss_streak = max(max_outer_miss_streak, overrun_streak)
            else:
                overrun_streak = 0
            ref = None if unit is None else reference_point(unit, reference[k])
            ctrl, ok = outer_tick(law_update, law_params, ctrl, s.alpha, s.beta, xp=np, ref=ref)
            ctrl = ctrl._replace(u_next=float(ctrl.u_next))  # the pressure loop runs on floats
            if not ok:
                mpc_fallbacks += 1
                if telemetry is not None:
                    telemetry.log_event(
                        "mpc_fallback", str(solve_info.get("status")), tick=k, **solve_info
                    )
        ctrl, out = inner_tick(
            controller.pressure, ctrl, (s.p_src, s.p_a, s.p_b), s.alpha, phase, delay, xp=scalarxp
        )
        duty = sv.select_duties(sup, controller=out.duty, previous=prev_duty)
        cols["compute_s"][k] = time.perf_counter() - t0  # supervisor + controllers, not the plant
        plant.apply(k, duty, sup.mode)
        prev_duty = duty
        ran = state["ticks"] = k + 1
        if sup.mode in sv.SAFE_MODES and not safe_entered and sup.mode is not sv.Mode.CLOSED:
            safe_entered = True
        tripped_now = sup.mode is sv.Mode.TRIPPED and (not trips or trips[-1] != sup.reason.value)
        if tripped_now:
            trips.append(sup.reason.value)
            end.update(reason=sup.reason.value, detail=sup.detail, tick=k)
        cols["t"][k] = (k + 1) * period
        cols["alpha"][k], cols["beta"][k], cols["p_a"][k], cols["p_b"][k] = (
            s.alpha,
            s.beta,
            s.p_a,
            s.p_b,
        )
        for name, value in plant.truth().items():
            cols[f"{name}_true"][k] = value
        cols["u"][k] = float(out.u_total)
        cols["p_a_des"][k], cols["p_b_des"][k] = out.p_des
        duties[k] = duty
        modes.append(sup.mode.value)
        if telemetry is not None:
            if sup.mode is not mode_before:
                telemetry.log_event(
                    "mode", f"{mode_before.value} -> {sup.mode.value}", tick=k,
                    mode=sup.mode.value, previous=mode_before.value,
                )  # fmt: skip
            if tripped_now:
                telemetry.log_event(
                    "trip", sup.detail, tick=k, reason=sup.reason.value, detail=sup.detail,
                    t_s=float(cols["t"][k]),
                )  # fmt: skip
            _drain_events(plant, telemetry, k)
            telemetry.log_tick(
                tick=k,
                t=cols["t"][k],
                fresh=sample is not None,
                p_src=s.p_src,
                p_a=s.p_a,
                p_b=s.p_b,
                temperature=s.temperature,
                alpha=s.alpha,
                beta=s.beta,
                p_a_des=out.p_des[0],
                p_b_des=out.p_des[1],
                u=cols["u"][k],
                x_hat=np.asarray(ctrl.law.x_hat),
                duties=np.asarray(duty),
                mode=sup.mode.value,
                reason=sup.reason.value if sup.reason else None,
                lateness_us=cols["late_s"][k] * 1e6 if realtime else 0.0,
                compute_us=cols["compute_s"][k] * 1e6,
                overrun=bool(overrun),
            )
        elif getattr(plant, "events", None):
            plant.events.clear()
        mode_before = sup.mode
        if on_tick is not None:
            on_tick(
                k,
                {
                    "t": cols["t"][k],
                    "alpha": s.alpha,
                    "beta": s.beta,
                    "p_a": s.p_a,
                    "p_b": s.p_b,
                    "late_s": cols["late_s"][k],
                    "mode": sup.mode.value,
                    "late_ticks": late,
                },
            )
        if tripped_now and end_on_trip:
            break
    else:
        if not trips:
            end.update(reason=END_COMPLETED, detail=f"ran {n_ticks} ticks", tick=n_ticks - 1)
    cols = {name: col[:ran] for name, col in cols.items()}
    cols["fresh"] = fresh[:ran]
    for j in range(4):
        cols[f"duty_{j + 1}"] = duties[:ran, j]
    summary = summarize(cols, late_ticks=late, n_ticks=n_ticks, ticks_run=ran, every=every)
    summary.update(_end_fields(end, trips, sup, period))
    summary["balanced"] = summary["balanced"] and summary["completed"]
    summary.update(
        {
            "safe_state_entered": safe_entered,
            "max_consecutive_outer_overruns": max_outer_miss_streak,
        }
    )
    if solver is not None:
        summary["mpc_solves"] = (ran + every - 1) // every
        summary["mpc_fallbacks"] = mpc_fallbacks
    return cols, summary


def _end_fields(end: dict, trips: list[str], sup, period: float) -> dict:
    completed = end["reason"] == END_COMPLETED
    trip = None
    if sup.mode is sv.Mode.TRIPPED and end["reason"] != END_REFUSED:
        trip = {
            "reason": sup.reason.value,
            "detail": sup.detail,
            "tick": sup.trip_tick,
            "t_s": None if sup.trip_tick is None else (sup.trip_tick + 1) * period,
        }
    return {
        "completed": completed,
        "end_reason": end["reason"],
        "end_detail": end["detail"],
        "trip": trip,
        "trips": trips,
        "final_mode": sup.mode.value,
    }


LOCKSTEP_SOLVE_LIMIT_S = 10.0
"""Lockstep: the MPC solver's time limit [s], lifted so that a replay does not depend on
how loaded the machine is (in real time the artifact's limit, 2 ms, stands)."""


def _outer_law(controller: Controller, *, realtime: bool):
    """The artifact's outer law for :mod:`runtime.control.schedule`: (update, params,
    solver, info); the MPC solves with the runtime's QP solver (None for an LQG), and
    ``info`` holds the latest solve's status, iterations and time. An NMPC artifact runs
    its generated library (runtime.control.nmpc) in the same ``mpc_law`` fallback. An MPC
    with the flow slew computes its rate bounds each outer tick from the measured bladder
    pressures and arm angle (``runtime.control.slew``, on floats)."""
    if controller.nmpc is not None:  # the generated NMPC, the LQG input on a failed tick
        limit = controller.nmpc.params.time_limit if realtime else LOCKSTEP_SOLVE_LIMIT_S
        solver = controller.nmpc.solver(time_limit=limit)
    elif controller.mpc is None:
        return lqg_law, controller.law, None, {}
    else:
        settings = controller.osqp or DaqpSettings()
        if not realtime:
            settings = replace(settings, time_limit=LOCKSTEP_SOLVE_LIMIT_S)
        solver = MpcSolver(controller.mpc, settings=settings)
    info: dict = {}

    def solve(x_hat, u_prev, *ref, **slew):
        u, ok, latest = solver.solve(x_hat, float(u_prev), *(float(r) for r in ref), **slew)
        info.update(latest)
        return u, ok

    mpc, law = controller.mpc, controller.law
    model = None if mpc is None else flow_slew_model(mpc, controller.pressure, law.dt)
    if model is None:
        return mpc_law, (controller.law, solve), solver, info

    def slew(y):
        return flow_slew(model, float(y[3]), float(y[4]), float(y[0]), xp=scalarxp)

    return mpc_law, (controller.law, solve, slew), solver, info


def summarize(
    cols: dict[str, np.ndarray], *, late_ticks: int, n_ticks: int, ticks_run: int, every: int
) -> dict:
    """Balance and limit-cycle figures of a run over the ticks it ran (the second half of
    them taken as steady state). ``balanced`` here means |beta| < 90 deg throughout; the
    run's summary also requires that it completed.

    Angles are the true ones for the simulated plant; otherwise the measured ones, and only
    on ticks where a sample arrived (``fresh``): a tick without one repeats the previous
    sample for the controllers, never for the figures.
    """
    n = ticks_run
    empty = np.zeros(0)
    beta_t = cols.get("beta_true", empty)
    truth = bool(n) and bool(np.all(np.isfinite(beta_t)))
    if truth:
        beta, alpha, index = beta_t, cols["alpha_true"], np.arange(n)
    elif n:
        mask = cols["fresh"]
        beta, alpha, index = cols["beta"][mask], cols["alpha"][mask], np.flatnonzero(mask)
    else:
        beta = alpha = index = empty
    finite = bool(beta.size) and bool(np.all(np.isfinite(beta)))
    balanced = finite and bool(np.max(np.abs(beta)) < np.pi / 2)
    second = index >= n // 2
    steady = finite and bool(np.any(second))
    compute = cols.get("compute_s", empty)
    outer = compute[::every]
    inner = np.delete(compute, np.arange(0, n, every))
    late = cols.get("late_s", empty)
    late = late[np.isfinite(late)]

    def pct(a, q):
        return float(np.percentile(a, q) * 1e6) if a.size else None

    return {
        "balanced": balanced,
        "alpha_p2p_deg": float(np.degrees(np.ptp(alpha[second]))) if steady else None,
        "beta_rms_deg": float(np.degrees(np.sqrt(np.mean(beta[second] ** 2)))) if steady else None,
        "ticks": int(n),
        "ticks_planned": int(n_ticks),
        "fresh_samples": int(n if truth else beta.size),
        "late_ticks": int(late_ticks),
        "lateness_p50_us": pct(late, 50),
        "lateness_p99_us": pct(late, 99),
        "lateness_max_us": float(np.max(late) * 1e6) if late.size else None,
        "compute_p50_us_outer_ticks": pct(outer, 50),
        "compute_p99_us_outer_ticks": pct(outer, 99),
        "compute_p99_us_inner_ticks": pct(inner, 99),
    }


def run_simulated(
    controller: Controller,
    plant: PlantParams,
    step: StepConfig,
    noise: np.ndarray,
    *,
    options: RunOptions,
    kicks: np.ndarray | None = None,
    pushes: np.ndarray | None = None,
    supply: np.ndarray | None = None,
    reference: np.ndarray | None = None,
    telemetry=None,
    on_tick=None,
) -> tuple[dict[str, np.ndarray], dict]:
    """Run against the in-process numpy plant (see :class:`SimPlant`, also for the
    scenario's ``kicks``, ``pushes`` and ``supply``) for the whole noise sequence: a trip
    does not end it (synthesis compares every tick with its own engine). ``reference``:
    the arm set point per tick (:func:`run`)."""
    sim = SimPlant(
        plant, step, noise, beta0=options.beta0, kicks=kicks, pushes=pushes, supply=supply
    )
    return run(
        controller,
        sim,
        n_ticks=noise.shape[0],
        realtime=options.realtime,
        p0=plant.gas.p0,
        telemetry=telemetry,
        on_tick=on_tick,
        end_on_trip=False,
        reference=reference,
    )
