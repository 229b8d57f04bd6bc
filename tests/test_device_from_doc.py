"""A device written from docs/protocol.md alone (its tables: byte layouts, HMAC, sequence
and receive rules, watchdog, vent sequence), without importing the runtime's protocol
module: the known-answer vector, then one armed run against ``deploy --plant udp``.

The device runs in its own process (this file run as a script), so that it keeps its 5 ms
period beside the host's real-time loop; it imports nothing from ``runtime``. Its plant
is a toy: each bladder fills through its inlet and empties through its exhaust in
proportion to the duties, with 200 Pa of noise on the readings; the angles are noise
around upright (the pendulum is held). What is tested is the link, not balancing.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
import random
import select
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "protocol.md"

# --- the document's tables ---------------------------------------------------------------------

HEADER = struct.Struct("<4sBBHQQ")  # magic, version, type, reserved u16, sequence, time_ns
COMMAND_BODY = struct.Struct("<4dII")  # duty[0..3], flags, reserved
SENSOR_BODY = struct.Struct("<6dQII")  # p_src p_a p_b temperature alpha beta, ack, status, res
TAG = 16
COMMAND_LEN, SENSOR_LEN = 80, 104
MAGIC, VERSION, COMMAND, SENSOR = b"SAPB", 1, 1, 2
ARM, VENT, CLOSED = 1, 2, 4
LINK_OK, WD_INLETS, WD_VENT, VENT_ACTIVE, ARMED, LATCHED, EMULATED = (1 << i for i in range(7))
PERIOD_NS, INLET_NS, VENT_NS, MARGIN_NS = 5_000_000, 40_000_000, 100_000_000, 1_000_000
P0 = 101325.0  # ambient: the configured constant of the reference plant
OPEN_MARGIN, CLOSE_MARGIN = 2e3, 5e2


def tag(key: bytes, body: bytes) -> bytes:
    return hmac.new(key, body, hashlib.sha256).digest()[:TAG]


def read_key(path: str) -> bytes:
    """Key file: hex digits, at most one line ending, mode without group/other access."""
    assert os.stat(path).st_mode & 0o077 == 0
    text = Path(path).read_text(encoding="ascii")
    text = text[:-1] if text.endswith("\n") else text
    text = text[:-1] if text.endswith("\r") else text
    return bytes.fromhex(text)


def encode_command(key, sequence, time_ns, duties, flags) -> bytes:
    body = HEADER.pack(MAGIC, VERSION, COMMAND, 0, sequence, time_ns)
    body += COMMAND_BODY.pack(*duties, flags, 0)
    return body + tag(key, body)


def decode_command(key, data: bytes, last_sequence: int):
    """(frame dict, None) or (None, reason), checks in the document's order."""
    if len(data) != COMMAND_LEN:
        return None, "length"
    magic, version, ftype, reserved, sequence, time_ns = HEADER.unpack_from(data)
    if magic != MAGIC:
        return None, "magic"
    if version != VERSION:
        return None, "version"
    if ftype != COMMAND:
        return None, "type"
    if not hmac.compare_digest(tag(key, data[:-TAG]), data[-TAG:]):
        return None, "tag"
    *duties, flags, reserved2 = COMMAND_BODY.unpack_from(data, HEADER.size)
    if reserved or reserved2 or sequence == 0:
        return None, "reserved"
    if flags not in (ARM, VENT, CLOSED):
        return None, "flags"
    if not all(math.isfinite(d) for d in duties):
        return None, "non_finite"
    if not all(0.0 <= d <= 1.0 for d in duties):
        return None, "duty_range"
    if sequence <= last_sequence:
        return None, "stale_sequence"
    return {"sequence": sequence, "time_ns": time_ns, "duties": duties, "flags": flags}, None


def encode_sensor(key, sequence, time_ns, values, ack, status) -> bytes:
    body = HEADER.pack(MAGIC, VERSION, SENSOR, 0, sequence, time_ns)
    body += SENSOR_BODY.pack(*values, ack, status, 0)
    return body + tag(key, body)


# --- the device ------------------------------------------------------------------------------


class Device:
    """Commands, latch and watchdog as the document's *Device behaviour* says."""

    def __init__(self, start_ns: int):
        self.latched = True  # power-up: latched and closed
        self.in_force = None  # the last command acted on
        self.acted_ns = start_ns  # the watchdog times from it
        self.link_ns = None
        self.ack = 0
        self.last_seq = 0
        self.stage = 0
        self.exhaust_duty = (0.0, 0.0)  # of the last ARM applied
        self.exhaust_open = [False, False]
        self.rejected: dict[str, int] = {}
        self.bad_idle_duties = 0
        self.refused = 0

    def command(self, frame, now_ns):
        self.last_seq = frame["sequence"]
        self.ack, self.link_ns = frame["sequence"], now_ns
        if frame["flags"] != ARM and any(frame["duties"]):
            self.bad_idle_duties += 1
        if frame["flags"] == ARM and self.latched:
            self.refused += 1
            return
        self.in_force, self.acted_ns, self.stage = frame, now_ns, 0
        if frame["flags"] != ARM:
            self.latched = False
            self.exhaust_duty = (0.0, 0.0)

    def vent(self, p):
        duties = [0.0, 0.0, 0.0, 0.0]
        for i in (0, 1):
            margin = CLOSE_MARGIN if self.exhaust_open[i] else OPEN_MARGIN
            self.exhaust_open[i] = not math.isfinite(p[i]) or p[i] > P0 + margin
            duties[2 * i + 1] = float(self.exhaust_open[i])
        return duties

    def period(self, now_ns, p):
        """Duties and status for the period starting now."""
        age = now_ns - self.acted_ns
        lead = PERIOD_NS + MARGIN_NS
        stage = 2 if age + lead >= VENT_NS else 1 if age + lead >= INLET_NS else 0
        flags = None if self.in_force is None else self.in_force["flags"]
        if stage > self.stage:
            self.stage = stage
            self.latched = self.latched or flags == ARM  # only a stage interrupting ARM
        status = LINK_OK if self.link_ns and now_ns - self.link_ns < INLET_NS else 0
        status |= LATCHED if self.latched else 0
        status |= (0, WD_INLETS, WD_VENT)[self.stage]
        if self.stage == 2 or flags == VENT:
            duties = self.vent(p)
        else:
            self.exhaust_open = [False, False]
            duties = [0.0, 0.0, 0.0, 0.0]
            if flags == ARM and self.stage == 1:
                for i in (0, 1):
                    if p[i] > P0 + OPEN_MARGIN:
                        duties[2 * i + 1] = self.exhaust_duty[i]
            elif flags == ARM and not self.latched:
                duties = list(self.in_force["duties"])
                self.exhaust_duty = (duties[1], duties[3])
                status |= ARMED
        if any(self.exhaust_open):
            status |= VENT_ACTIVE
        return duties, status


def device_main(key_file, port, host_port, seconds, junk_at):
    key = read_key(key_file)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    peer = ("127.0.0.1", host_port)
    rng = random.Random(5)
    boot = 7  # a persisted boot counter: this device has no real-time clock
    sequence = boot << 40
    start = time.monotonic_ns()
    device = Device(start)
    p = [P0, P0]
    sent_frames, armed_periods, armed_duty_periods, acks = [], 0, 0, set()
    junk_sent = False
    deadline = start
    while deadline - start < seconds * 1e9:
        deadline += PERIOD_NS
        while True:  # commands until the next period boundary
            wait = (deadline - time.monotonic_ns()) / 1e9
            if not select.select([sock], [], [], max(wait, 0.0))[0]:
                if wait <= 0:
                    break
                continue
            data, addr = sock.recvfrom(2048)
            if addr != peer:
                device.rejected["foreign_peer"] = device.rejected.get("foreign_peer", 0) + 1
                continue
            frame, reason = decode_command(key, data, device.last_seq)
            if reason:
                device.rejected[reason] = device.rejected.get(reason, 0) + 1
            else:
                device.command(frame, time.monotonic_ns())
        now = time.monotonic_ns()
        readings = [x + 200.0 * rng.gauss(0, 1) for x in p]
        duties, status = device.period(now, readings)
        if status & ARMED:
            armed_periods += 1
            armed_duty_periods += any(duties)
            acks.add(device.ack)
        values = (4.01e5 + 200 * rng.gauss(0, 1), *readings, 293.15,
                  2e-4 * rng.gauss(0, 1), 2e-4 * rng.gauss(0, 1))  # fmt: skip
        sequence += 1
        frame = encode_sensor(key, sequence, now, values, device.ack, status)
        sock.sendto(frame, peer)
        sent_frames.append(frame)
        if not junk_sent and now - start > junk_at * 1e9:  # what the host must count
            junk_sent = True
            forged = bytearray(frame)
            forged[-1] ^= 1
            sock.sendto(bytes(forged), peer)  # tag
            sock.sendto(sent_frames[-10], peer)  # replay: stale_sequence
            sock.sendto(frame[:-3], peer)  # length
        dt = PERIOD_NS / 1e9  # the toy plant: first-order fill and empty per bladder
        for i in (0, 1):
            fill, empty = duties[2 * i], duties[2 * i + 1]
            p[i] += dt * (8.0 * fill * (4.01e5 - p[i]) - 8.0 * empty * (p[i] - P0))
    sock.close()
    print(json.dumps({
        "runtime_imported": any(m == "runtime" or m.startswith("runtime.") for m in sys.modules),
        "armed_periods": armed_periods, "armed_duty_periods": armed_duty_periods,
        "acknowledged_arms": len(acks), "rejected": device.rejected,
        "bad_idle_duties": device.bad_idle_duties, "refused_arms": device.refused,
        "latched": device.latched, "stage": device.stage, "p_final": p,
        "last_command": None if device.in_force is None else device.in_force["flags"],
        "first_sequence": (boot << 40) + 1,
    }))  # fmt: skip


if __name__ == "__main__":
    device_main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), 1.0)
    sys.exit(0)


# --- the tests -------------------------------------------------------------------------------


def test_known_answer_vector_from_the_document():
    text = DOC.read_text(encoding="utf-8")
    block = text.split("Known-answer vector")[1].split("```")[1]
    expected = bytes.fromhex("".join(block.split()))
    key = bytes(range(1, 33))
    frame = encode_command(key, 1, 1_000_000_000, (0.5, 0.0, 0.25, 0.0), ARM)
    assert frame == expected
    decoded, reason = decode_command(key, frame, 0)
    assert reason is None and decoded["duties"] == [0.5, 0.0, 0.25, 0.0]
    assert decode_command(key, frame, 1) == (None, "stale_sequence")
    assert decode_command(bytes(32), frame, 0) == (None, "tag")


@pytest.fixture(scope="module")
def controller_dir(tmp_path_factory):
    from runtime.control.pressure import default_pressure_params
    from runtime.loop import RunOptions
    from runtime.physics.params import reference_params
    from runtime.physics.plant import StepConfig
    from synthesis.emit import emit
    from synthesis.lqg import design

    plant = reference_params()
    out = tmp_path_factory.mktemp("doc") / "controller"
    emit(
        out, name="lqg-aware", law=design("lqg-aware", u_max=3.0, delay=0.016).law,
        pressure=default_pressure_params(plant, jitter_amp=4000.0), plant=plant,
        step=StepConfig(substeps=5, history=14), compute_delay_ticks=1, seed=0,
        options=RunOptions(duration=0.5), metrics={},
    )  # fmt: skip
    return out


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_a_device_from_the_document_arms_follows_and_is_shut_down_cleanly(
    controller_dir, tmp_path, capsys
):
    from runtime.cli import main as deploy_main

    key_file = tmp_path / "bridge.key"
    fd = os.open(key_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    os.write(fd, os.urandom(32).hex().encode() + b"\n")  # the documented format
    os.close(fd)
    for _ in range(3):  # a loaded machine may delay five frames in a row: repeat
        device_port, host_port = _free_port(), _free_port()
        device = subprocess.Popen(
            [sys.executable, __file__, str(key_file), str(device_port), str(host_port), "5.0"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONPATH": ""}, cwd=str(tmp_path),
        )  # fmt: skip
        try:
            time.sleep(0.3)
            argv = [str(controller_dir), "--plant", "udp", "--port", str(host_port),
                    "--peer-port", str(device_port), "--key-file", str(key_file),
                    "--duration", "2", "--json", "--log", str(tmp_path / "run.mcap")]  # fmt: skip
            code = deploy_main(argv)
        finally:
            out, err = device.communicate(timeout=30)
        assert device.returncode == 0, err
        dev = json.loads(out)
        host = json.loads(capsys.readouterr().out)
        if host["end_reason"] != "sensor_timeout":
            break
        print(f"frames late, repeating: {host['end_detail']}", file=sys.__stderr__)
    assert code == 0 and host["end_reason"] == "completed", host["end_detail"]
    assert not dev["runtime_imported"]
    # it armed and applied acknowledged duties for (almost) the whole run
    assert dev["armed_periods"] >= 0.9 * 400 and dev["armed_duty_periods"] > 100
    assert dev["acknowledged_arms"] >= 0.9 * 400
    assert host["fresh_samples"] >= 0.9 * 400 and host["balanced"]
    # every host command was valid by the document, with zero duties unless ARM
    assert dev["rejected"] == {} and dev["bad_idle_duties"] == 0 and dev["refused_arms"] == 0
    # the host counted the device's three bad datagrams, by reason, and nothing else
    rejected = {k: v for k, v in host["link"]["rejected"].items() if v}
    assert rejected == {"tag": 1, "stale_sequence": 1, "length": 1}
    from runtime.telemetry import read_log

    events = read_log(tmp_path / "run.mcap").events
    firsts = {e["data"]["reason"] for e in events if e["kind"] == "rejection"}
    assert firsts == {"tag", "stale_sequence", "length"}  # the log names each, when first seen
    assert events[-1]["kind"] == "end" and events[-1]["data"]["link"]["rejected"]["tag"] == 1
    # clean shutdown: vented, CLOSED in force; the watchdog ran (stage 2) but never latched
    assert host["shutdown"]["vented"] and host["shutdown"]["closed_acknowledged"]
    assert dev["last_command"] == CLOSED and dev["stage"] == 2 and not dev["latched"]
    assert max(dev["p_final"]) < P0 + OPEN_MARGIN
