"""Plant emulator: the simulated numpy plant behind the UDP protocol, in its own process.

Run ``python -m runtime.io.emulator --port P --peer-port Q --key-file K --duration 10``
(``deploy emulate``). Each 5 ms tick (200 Hz, paced on the monotonic clock) it samples the
sensors and sends a sensor frame to the peer, chooses the valve duties with the emulated
device (:mod:`runtime.io.device`: commands, watchdog, vent), and advances the plant by one
PWM period. Injected faults (``--fault KIND:ARG@T``) are those of :mod:`runtime.io.faults`;
``--drop-commands P`` / ``--drop-sensors P`` drop datagrams at random (seeded).

Integration: ``StepConfig(substeps=2, pwm="averaged")``, dt = 2.5 ms: the finest setting
that leaves headroom in the 5 ms tick, and close to the 20 sub-steps of synthesis (the
cost and accuracy per setting are measured in the README, "Runtime: ``deploy``"). The
LuGre friction is rate-limited by dt, so the coarse step stays stable.
"""

from __future__ import annotations

import argparse
import math
import select
import signal
import sys
import time
from collections import deque

import numpy as np

from runtime.cliutil import add_json_flag, print_json, run_main, seed
from runtime.errors import ConfigError
from runtime.io.device import INLET_TIMEOUT_NS, PERIOD_NS, VENT_TIMEOUT_NS, DeviceLogic
from runtime.io.faults import CHANNELS, Fault, FaultInjector, parse_fault
from runtime.io.protocol import (
    AuthKey,
    Codec,
    DeviceStatus,
    FrameType,
    Receiver,
    Reject,
    initial_sequence,
    load_key,
)
from runtime.io.udp import MAX_DATAGRAM, bind_udp, resolve_peer
from runtime.paper import INNER_RATE_HZ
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

MAX_LAG_NS = 50_000_000
"""Behind schedule by more than this, the emulator resynchronises instead of catching up."""

TEMPERATURE_SIGMA = 0.05  # K, assumed temperature sensor noise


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
        self.config = StepConfig(tick_rate=INNER_RATE_HZ, substeps=substeps, pwm="averaged")
        self.faults = FaultInjector(faults)
        self.drop_commands, self.drop_sensors = drop_commands, drop_sensors
        self.peer = resolve_peer(peer_host, peer_port)
        self.codec = Codec(key)
        self.receiver = Receiver(self.codec, frame_type=FrameType.COMMAND)
        self.rng = np.random.default_rng(seed)
        self.plant = initial_state(self.params, self.config, xp=np)
        delay = round(self.params.sensors.mocap_latency * INNER_RATE_HZ)  # ticks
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
        self.peak = {"p_a": float(self.plant.x[P_A]), "p_b": float(self.plant.x[P_B])}
        self.stop = False

    def _command_dropped(self, t: float) -> bool:
        if self.faults.blackout(t):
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

    def _measure(self, t: float, params: PlantParams) -> dict[str, float]:
        """One sensor sample [Pa, K, rad] with noise, mocap latency and sensor faults."""
        x = self.plant.x
        noise = self.rng.standard_normal(6)
        p = pressure_measurement(params, x, noise[:3], xp=np)
        mocap = mocap_measurement(params, self.mocap[0], noise[3:5], xp=np)
        values = dict(
            zip(CHANNELS, (*p, params.gas.T + TEMPERATURE_SIGMA * noise[5], *mocap), strict=True)
        )
        return self.faults.sensors({k: float(v) for k, v in values.items()}, t)

    def _send(
        self, now_ns: int, values: dict[str, float], ack: int, status: DeviceStatus, t: float
    ) -> None:
        if self.drop_sensors > 0.0 and self.rng.random() < self.drop_sensors:
            self.stats["sensors_dropped"] += 1
            return
        self.sequence += 1
        now_ns = self.faults.sensor_time(now_ns, t)
        frame = self.codec.encode_sensor(
            sequence=self.sequence, time_ns=now_ns, ack_sequence=ack, status=status, **values
        )
        frame = self.faults.tamper(frame, status, t, self.codec.seal)
        try:
            self.sock.sendto(frame, self.peer)
        except OSError:
            self.stats["send_errors"] += 1
        else:
            self.stats["sensors_sent"] += 1

    def _tick(self, device: DeviceLogic, now: int, t: float, next_ns: int) -> tuple:
        """One PWM period: sample, decide, report, integrate. Returns the device's duties."""
        for f in self.faults.newly_active(t):
            device.events.append(
                {"event": f"fault_{f.kind}", "arg": f.arg, "t_s": t, "device_ns": now}
            )
        params = self.faults.plant_params(self.params, t)
        values = self._measure(t, params)
        duties, status = device.step(now, values["p_a"], values["p_b"], next_ns=next_ns)
        duties, status = self.faults.device_output(duties, status, t)
        status |= DeviceStatus.EMULATED
        if self.faults.started:
            status |= DeviceStatus.FAULT_INJECTED
        self._send(now, values, self.faults.ack(device.ack, t), status, t)
        applied = self.faults.valves(duties, t)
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
            "tick_rate_hz": INNER_RATE_HZ,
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
            "faults": [
                {"kind": f.kind, "arg": f.arg, "start_s": f.start} for f in self.faults.faults
            ],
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
