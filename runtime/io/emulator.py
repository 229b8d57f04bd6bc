"""Plant emulator: the simulated numpy plant behind the UDP protocol, in its own process.

Run ``python -m runtime.io.emulator --port P --peer-port Q --key-file K --duration 10``.
Each 5 ms tick (200 Hz, paced on the monotonic clock) it samples the sensors and sends a
sensor frame to the peer, chooses the valve duties with the device logic below (commands,
watchdog, vent), and advances the plant by one PWM period.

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

Integration: ``StepConfig(substeps=2, pwm="averaged")``, dt = 2.5 ms. Measured on the 2-core
workbench machine: 20 sub-steps (the synthesis default) cost 28 ms per tick in numpy, 4 cost
5.8 ms, 2 cost 2.9 ms (median; p99 3.0 ms), 1 costs 1.4 ms; a whole emulator tick at 2
sub-steps (plant, sensors, frame) 3.1 ms median, 3.6 ms p99 on an idle machine, 8 ms p99
with both cores busy with other work (``--substeps 1`` halves the load). Against 20
sub-steps over 1 s of full-open fills and random duties, 2 sub-steps stay within 0.3 kPa in
the bladder pressures (the sensor noise is 0.2 kPa) and 2.2 mrad in alpha; 1 sub-step is off
by 4 kPa and 32 mrad. Two is the finest setting that leaves headroom in the 5 ms tick. The
LuGre friction is rate-limited by dt, so the coarse step stays stable.

Faults (``--fault KIND:ARG@T``, T seconds after start): ``stuck-open:V`` valve V (1-4)
stuck open; ``source:PA`` regulator failure, source at PA [Pa absolute]; ``nan:CH`` and
``stuck:CH`` a sensor channel (p_src, p_a, p_b, temperature, alpha, beta) reads NaN or
freezes bit-identically; ``blackout:S`` every command dropped for S seconds (``inf``).
Device faults the host must notice by itself (no LATCHED): ``unarmed@T`` the host's
duties are no longer applied (valves closed, ARMED clear); ``ack-frozen@T`` the
``ack_sequence`` stops moving; ``clock-back:S@T`` the frames' ``time_ns`` steps back by S
seconds; ``bad-status:BIT@T`` / ``bad-reserved@T`` authenticated frames with an undefined
status bit (8-31) or a non-zero reserved field.
``--drop-commands P`` / ``--drop-sensors P`` drop datagrams at random (seeded).
"""

from __future__ import annotations

import argparse
import math
import select
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from runtime.cliutil import add_json_flag, print_json, run_main, seed
from runtime.errors import ConfigError
from runtime.io.protocol import (
    TAG_BYTES,
    AuthKey,
    Codec,
    CommandFlags,
    CommandFrame,
    DeviceStatus,
    FrameType,
    Receiver,
    Reject,
    initial_sequence,
    load_key,
)
from runtime.io.udp import MAX_DATAGRAM, bind_udp, resolve_peer
from runtime.physics.params import PlantParams, load_params
from runtime.physics.plant import (
    ALPHA,
    BETA,
    P_A,
    P_B,
    StepConfig,
    advance_tick_unrolled,
    initial_state,
    mocap_measurement,
    pressure_measurement,
)
from runtime.supervisor import Mode, safe_duties

TICK_RATE = 200.0
PERIOD_NS = 5_000_000
INLET_TIMEOUT_NS = 40_000_000
VENT_TIMEOUT_NS = 100_000_000
TICK_MARGIN_NS = 1_000_000
MAX_LAG_NS = 50_000_000
"""Behind schedule by more than this, the emulator resynchronises instead of catching up."""

CHANNELS = ("p_src", "p_a", "p_b", "temperature", "alpha", "beta")
FAULT_KINDS = (
    "stuck-open",
    "source",
    "nan",
    "stuck",
    "blackout",
    "unarmed",
    "ack-frozen",
    "clock-back",
    "bad-status",
    "bad-reserved",
)
NO_ARG_FAULTS = ("unarmed", "ack-frozen", "bad-reserved")
TEMPERATURE_SIGMA = 0.05  # K, assumed temperature sensor noise


@dataclass(frozen=True)
class Fault:
    """An injected fault: ``kind`` (see FAULT_KINDS), its argument, start time [s]."""

    kind: str
    arg: float | int | str
    start: float

    def active(self, t: float) -> bool:
        return t >= self.start


def parse_fault(text: str) -> Fault:
    """Parse ``KIND:ARG@T`` (see the module docstring).

    Raises:
        ConfigError: naming ``--fault`` and the spec, with what is allowed.
    """
    head, sep, when = text.partition("@")
    kind, colon, arg = head.partition(":")
    try:
        start = float(when) if sep else 0.0
    except ValueError:
        start = -1.0
    has_arg = bool(colon) if kind not in NO_ARG_FAULTS else not colon
    if kind not in FAULT_KINDS or not has_arg or not math.isfinite(start) or start < 0.0:
        raise ConfigError(
            "--fault",
            f"{text!r}: expected KIND:ARG@T (or KIND@T for {', '.join(NO_ARG_FAULTS)}), "
            f"KIND one of {FAULT_KINDS}, T >= 0 s",
        )
    if kind in NO_ARG_FAULTS:
        return Fault(kind, 0, start)
    if kind == "bad-status":
        if not (arg.isdigit() and 8 <= int(arg) <= 31):
            raise ConfigError("--fault", f"{text!r}: status bit must be an undefined one, 8-31")
        return Fault(kind, int(arg), start)
    if kind == "stuck-open":
        if arg not in ("1", "2", "3", "4"):
            raise ConfigError("--fault", f"{text!r}: valve must be 1, 2, 3 or 4")
        return Fault(kind, int(arg), start)
    if kind in ("nan", "stuck"):
        if arg not in CHANNELS:
            raise ConfigError("--fault", f"{text!r}: channel must be one of {CHANNELS}")
        return Fault(kind, arg, start)
    try:
        value = float(arg)
    except ValueError:
        value = math.nan
    if kind == "source" and not (math.isfinite(value) and value > 0.0):
        raise ConfigError("--fault", f"{text!r}: source pressure must be a positive number [Pa]")
    if kind == "blackout" and not value > 0.0:
        raise ConfigError("--fault", f"{text!r}: blackout length must be > 0 s (or inf)")
    if kind == "clock-back" and not (math.isfinite(value) and value > 0.0):
        raise ConfigError("--fault", f"{text!r}: clock step must be a positive number [s]")
    return Fault(kind, value, start)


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


def _percentiles(values_ns: list[int]) -> dict[str, float]:
    if not values_ns:
        return {"median": math.nan, "p99": math.nan, "max": math.nan}
    a = np.asarray(values_ns, dtype=float) / 1e6
    return {
        "median": float(np.median(a)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


class Emulator:
    """The emulator process's state: socket, plant, device logic, faults and statistics.

    Args:
        key, port, peer_port, host, peer_host: link settings (see :class:`UdpBridge`).
        params: plant parameters; substeps: RK4 steps per tick; seed: noise and drops.
        faults: injected faults; drop_commands, drop_sensors: datagram drop probabilities.
    """

    def __init__(
        self,
        *,
        key: AuthKey,
        port: int,
        peer_port: int,
        host: str = "127.0.0.1",
        peer_host: str = "127.0.0.1",
        params: PlantParams | None = None,
        substeps: int = 2,
        seed: int = 0,
        faults: tuple[Fault, ...] = (),
        drop_commands: float = 0.0,
        drop_sensors: float = 0.0,
    ):
        for name, p in (("--drop-commands", drop_commands), ("--drop-sensors", drop_sensors)):
            if not 0.0 <= p <= 1.0:
                raise ConfigError(name, f"probability must be in [0, 1], got {p!r}")
        if substeps < 1:
            raise ConfigError("--substeps", f"must be >= 1, got {substeps!r}")
        self.params = load_params(None) if params is None else params
        self.config = StepConfig(tick_rate=TICK_RATE, substeps=substeps, pwm="averaged")
        self.faults, self.drop_commands, self.drop_sensors = faults, drop_commands, drop_sensors
        self.peer = resolve_peer(peer_host, peer_port)
        self.codec = Codec(key)
        self.receiver = Receiver(self.codec, frame_type=FrameType.COMMAND)
        self.rng = np.random.default_rng(seed)
        self.plant = initial_state(self.params, self.config, xp=np)
        delay = round(self.params.sensors.mocap_latency * TICK_RATE)  # ticks
        self.mocap = deque([self.plant.x.copy()] * (delay + 1), maxlen=delay + 1)
        self.sock = bind_udp(host, port)
        self.sequence = initial_sequence()
        self.stats = {
            "commands_dropped": 0,
            "sensors_sent": 0,
            "sensors_dropped": 0,
            "send_errors": 0,
            "receive_errors": 0,
        }
        self.frozen: dict[str, float] = {}
        self.peak = {"p_a": float(self.plant.x[P_A]), "p_b": float(self.plant.x[P_B])}
        self.active_faults: set[Fault] = set()
        self._frozen_ack: int | None = None
        self.stop = False

    def _active(self, kind: str, t: float):
        return [f for f in self.faults if f.kind == kind and f.active(t)]

    def _command_dropped(self, t: float) -> bool:
        for f in self._active("blackout", t):
            if t < f.start + f.arg:
                return True
        return self.drop_commands > 0.0 and self.rng.random() < self.drop_commands

    def _receive_until(self, deadline_ns: int, device: DeviceLogic, start_ns: int) -> None:
        """Handle commands as they arrive until ``deadline_ns`` (arrival times exact to the
        wake-up, not to the tick)."""
        while True:
            wait = (deadline_ns - time.monotonic_ns()) / 1e9
            readable, _, _ = select.select([self.sock], [], [], max(wait, 0.0))
            if not readable:
                if wait <= 0.0:
                    return
                continue
            while True:
                try:
                    data, addr = self.sock.recvfrom(MAX_DATAGRAM)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    self.stats["receive_errors"] += 1
                    break
                now = time.monotonic_ns()
                if addr != self.peer:
                    self.receiver.count(Reject.FOREIGN_PEER)
                elif self._command_dropped((now - start_ns) / 1e9):
                    self.stats["commands_dropped"] += 1
                else:
                    frame = self.receiver.receive(data)
                    if not isinstance(frame, Reject):
                        device.on_command(frame, now)

    def _plant_params(self, t: float) -> PlantParams:
        """The plant as the active faults make it (a failed regulator changes p_src)."""
        params = self.params
        for f in self._active("source", t):
            params = params.replace(**{"supply.p_src": f.arg})
        return params

    def _measure(self, t: float, params: PlantParams) -> dict[str, float]:
        """One sensor sample [Pa, K, rad] with noise, mocap latency and sensor faults."""
        x = self.plant.x
        noise = self.rng.standard_normal(6)
        p = pressure_measurement(params, x, noise[:3], xp=np)
        mocap = mocap_measurement(params, self.mocap[0], noise[3:5], xp=np)
        values = dict(
            zip(CHANNELS, (*p, params.gas.T + TEMPERATURE_SIGMA * noise[5], *mocap), strict=True)
        )
        values = {k: float(v) for k, v in values.items()}
        for f in self._active("stuck", t):
            values[f.arg] = self.frozen.setdefault(f.arg, values[f.arg])
        for f in self._active("nan", t):
            values[f.arg] = math.nan
        return values

    def _send(
        self, now_ns: int, values: dict[str, float], ack: int, status: DeviceStatus, t: float
    ) -> None:
        if self.drop_sensors > 0.0 and self.rng.random() < self.drop_sensors:
            self.stats["sensors_dropped"] += 1
            return
        self.sequence += 1
        for f in self._active("clock-back", t):
            now_ns -= int(f.arg * 1e9)
        frame = self.codec.encode_sensor(
            sequence=self.sequence, time_ns=now_ns, ack_sequence=ack, status=status, **values
        )
        raw = bytearray(frame[:-TAG_BYTES])
        for f in self._active("bad-status", t):  # authenticated, with an undefined bit
            raw[80:84] = (int(status) | 1 << f.arg).to_bytes(4, "little")
        if self._active("bad-reserved", t):
            raw[84:88] = (1).to_bytes(4, "little")
        if raw != frame[:-TAG_BYTES]:
            frame = self.codec.seal(bytes(raw))
        try:
            self.sock.sendto(frame, self.peer)
        except OSError:
            self.stats["send_errors"] += 1
        else:
            self.stats["sensors_sent"] += 1

    def _tick(self, device: DeviceLogic, now: int, t: float, next_ns: int) -> tuple:
        """One PWM period: sample, decide, report, integrate. Returns the device's duties."""
        for f in self.faults:
            if f.active(t) and f not in self.active_faults:
                self.active_faults.add(f)
                device.events.append(
                    {"event": f"fault_{f.kind}", "arg": f.arg, "t_s": t, "device_ns": now}
                )
        params = self._plant_params(t)
        values = self._measure(t, params)
        duties, status = device.step(now, values["p_a"], values["p_b"], next_ns=next_ns)
        if self._active("unarmed", t) and status & DeviceStatus.ARMED:
            # a firmware fault: the host's duties quietly not applied, no LATCHED
            duties, status = (0.0, 0.0, 0.0, 0.0), status & ~DeviceStatus.ARMED
        status |= DeviceStatus.EMULATED
        if self.active_faults:
            status |= DeviceStatus.FAULT_INJECTED
        ack = device.ack
        if self._active("ack-frozen", t):
            ack = self._frozen_ack = self._frozen_ack or ack
        self._send(now, values, ack, status, t)
        applied = np.array(duties, dtype=float)
        for f in self._active("stuck-open", t):
            applied[f.arg - 1] = 1.0
        self.plant = advance_tick_unrolled(params, self.plant, applied, self.config, xp=np)
        self.mocap.append(self.plant.x.copy())
        for name, i in (("p_a", P_A), ("p_b", P_B)):
            self.peak[name] = max(self.peak[name], float(self.plant.x[i]))
        return duties

    def run(self, duration: float) -> dict:
        """Run for ``duration`` seconds (0: until :attr:`stop` is set); the JSON summary."""
        start = time.monotonic_ns()
        device = DeviceLogic(start_ns=start, p0=self.params.gas.p0)
        deadline, resyncs = start, 0
        costs, lateness = [], []
        duties = (0.0, 0.0, 0.0, 0.0)
        while not self.stop and (duration <= 0.0 or deadline - start < duration * 1e9):
            self._receive_until(deadline, device, start)
            now = time.monotonic_ns()
            lateness.append(now - deadline)
            # the next chance to change a valve: the next deadline, or later when behind
            next_ns = max(deadline + PERIOD_NS - now, max(costs[-8:], default=0))
            duties = self._tick(device, now, (now - start) / 1e9, next_ns)
            costs.append(time.monotonic_ns() - now)
            deadline += PERIOD_NS
            if time.monotonic_ns() - deadline > MAX_LAG_NS:
                deadline, resyncs = time.monotonic_ns(), resyncs + 1
        return self._summary(device, start, costs, lateness, resyncs, duties)

    def _summary(self, device, start, costs, lateness, resyncs, duties) -> dict:
        x = self.plant.x
        return {
            "ticks": len(costs),
            "duration_s": (time.monotonic_ns() - start) / 1e9,
            "tick_rate_hz": TICK_RATE,
            "substeps": self.config.substeps,
            "tick_cost_ms": _percentiles(costs),
            "lateness_ms": _percentiles(lateness),
            "overruns": sum(c > PERIOD_NS for c in costs),
            "resyncs": resyncs,
            "commands": {
                "accepted": self.receiver.accepted,
                "rejected": self.receiver.counts(),
                "dropped_injected": self.stats["commands_dropped"],
                "receive_errors": self.stats["receive_errors"],
                "arm_refused": device.arm_refused,
                "max_gap_ms": device.max_gap_ns / 1e6,
            },
            "sensors": {
                "sent": self.stats["sensors_sent"],
                "dropped_injected": self.stats["sensors_dropped"],
                "send_errors": self.stats["send_errors"],
            },
            "watchdog": {
                "inlet_timeout_ms": INLET_TIMEOUT_NS / 1e6,
                "vent_timeout_ms": VENT_TIMEOUT_NS / 1e6,
                "events": device.events,
            },
            "peak_pa": dict(self.peak),
            "final": {
                "p_a": float(x[P_A]),
                "p_b": float(x[P_B]),
                "alpha": float(x[ALPHA]),
                "beta": float(x[BETA]),
                "duties": list(duties),
                "finite": bool(np.all(np.isfinite(x))),
            },
            "faults": [{"kind": f.kind, "arg": f.arg, "start_s": f.start} for f in self.faults],
            "device": {
                "latched": device.latched,
                "watchdog_stage": device.stage,
                "last_command": None if device.last is None else device.last.flags.name,
                "ack_sequence": device.ack,
            },
        }

    def close(self) -> None:
        self.sock.close()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="deploy emulate",
        description="Simulated plant behind the UDP bridge protocol (docs/protocol.md).",
    )
    parser.add_argument("--port", type=int, required=True, help="local UDP port (the device's)")
    parser.add_argument("--peer-port", type=int, required=True, help="the host's UDP port")
    parser.add_argument("--host", default="127.0.0.1", help="local address (default 127.0.0.1)")
    parser.add_argument("--peer-host", default="127.0.0.1", help="host address (default 127.0.0.1)")
    key = parser.add_mutually_exclusive_group(required=True)
    key.add_argument("--key-file", help="file holding the hex key (mode 0600)")
    key.add_argument("--key-env", help="environment variable holding the hex key")
    parser.add_argument(
        "--duration", type=float, default=10.0, help="seconds to run; 0: until SIGTERM"
    )
    parser.add_argument("--seed", type=seed, default=0, help="noise and drop seed (>= 0)")
    parser.add_argument("--params", help="plant parameter TOML (default: the reference plant)")
    parser.add_argument("--substeps", type=int, default=2, help="RK4 sub-steps per 5 ms tick")
    parser.add_argument(
        "--fault", action="append", default=[], metavar="KIND:ARG@T", help="inject a fault"
    )
    parser.add_argument("--drop-commands", type=float, default=0.0, help="command drop probability")
    parser.add_argument(
        "--drop-sensors", type=float, default=0.0, help="sensor frame drop probability"
    )
    add_json_flag(parser)
    parser.set_defaults(func=_command)
    return parser


def _command(args: argparse.Namespace) -> int:
    key = load_key(key_file=args.key_file, key_env=args.key_env)
    faults = tuple(parse_fault(spec) for spec in args.fault)
    if not math.isfinite(args.duration) or args.duration < 0.0:
        raise ConfigError("--duration", f"must be >= 0 s, got {args.duration!r}")
    emulator = Emulator(
        key=key,
        port=args.port,
        peer_port=args.peer_port,
        host=args.host,
        peer_host=args.peer_host,
        params=load_params(args.params) if args.params else None,
        substeps=args.substeps,
        seed=args.seed,
        faults=faults,
        drop_commands=args.drop_commands,
        drop_sensors=args.drop_sensors,
    )

    def stop(signum, frame):
        emulator.stop = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    print(
        f"emulator: {args.host}:{emulator.sock.getsockname()[1]} -> "
        f"{args.peer_host}:{args.peer_port}, key from {key.source}",
        file=sys.stderr,
        flush=True,
    )
    try:
        summary = emulator.run(args.duration)
    finally:
        emulator.close()
    if args.json:
        print_json(summary)
    else:
        cost = summary["tick_cost_ms"]
        print(
            f"{summary['ticks']} ticks in {summary['duration_s']:.2f} s, tick cost median "
            f"{cost['median']:.2f} ms p99 {cost['p99']:.2f} ms, "
            f"{len(summary['watchdog']['events'])} watchdog events, "
            f"commands accepted {summary['commands']['accepted']}"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
