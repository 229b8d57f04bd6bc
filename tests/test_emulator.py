"""Plant emulator (runtime.io.emulator): device logic on a synthetic clock, the coarse plant
step, and the real thing: emulator subprocess + UDP on loopback + the host supervisor."""

import dataclasses
import inspect
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from runtime.io import emulator
from runtime.io.device import (
    INLET_TIMEOUT_NS,
    PERIOD_NS,
    TICK_MARGIN_NS,
    VENT_TIMEOUT_NS,
    DeviceLogic,
    watchdog_stage,
)
from runtime.io.faults import parse_fault
from runtime.io.protocol import (
    CommandFlags,
    CommandFrame,
    DeviceStatus,
    load_key,
    write_key_file,
)
from runtime.io.udp import UdpBridge
from runtime.physics.params import reference_params
from runtime.physics.plant import P_A, P_B, StepConfig, advance_tick_unrolled, initial_state
from runtime.supervisor import (
    BLADDER_RATING,
    Mode,
    SupervisorConfig,
    SupervisorInput,
    Trip,
    command_flags,
    init,
    rearm,
    select_duties,
    update,
)

ROOT = Path(__file__).resolve().parents[1]
P0 = 101325.0
MS = 1_000_000


# --- device logic on a synthetic clock --------------------------------------------------------


def _cmd(seq, flags=CommandFlags.ARM, duties=(0.4, 0.3, 0.0, 0.2)):
    return CommandFrame(
        seq, seq * PERIOD_NS, duties if flags is CommandFlags.ARM else (0.0,) * 4, flags
    )


def _armed_device():
    device = DeviceLogic(start_ns=0, p0=P0)
    device.on_command(_cmd(1, CommandFlags.VENT), 1 * MS)
    device.step(2 * MS, P0, P0)
    device.on_command(_cmd(2), 3 * MS)
    duties, status = device.step(5 * MS, 2e5, 2e5)
    assert duties == (0.4, 0.3, 0.0, 0.2) and status & DeviceStatus.ARMED
    return device


def test_watchdog_stages_hold_by_40_and_100_ms():
    assert [watchdog_stage(a * MS) for a in (0, 33, 34, 93, 94, 1000)] == [0, 0, 1, 1, 2, 2]
    device = _armed_device()
    last = 3 * MS
    timeline = {}
    for tick in range(2, 40):
        now = tick * PERIOD_NS
        duties, status = device.step(now, 2e5, 2e5)
        timeline[now - last] = (duties, status)
    for age, (duties, status) in timeline.items():
        if age + PERIOD_NS >= INLET_TIMEOUT_NS:  # this tick would reach 40 ms: inlets closed
            assert duties[0] == duties[2] == 0.0 and status & DeviceStatus.LATCHED
        if age + PERIOD_NS >= VENT_TIMEOUT_NS:  # vent: both exhausts held fully open
            assert duties == (0.0, 1.0, 0.0, 1.0) and status & DeviceStatus.WD_VENT
        if age + PERIOD_NS + MS < INLET_TIMEOUT_NS:
            assert duties == (0.4, 0.3, 0.0, 0.2)
    names = [(e["event"], e["age_ms"]) for e in device.events if e["event"].startswith("watch")]
    assert names[0][0] == "watchdog_inlets_closed" and 34 <= names[0][1] < 39
    assert names[1][0] == "watchdog_vent" and 94 <= names[1][1] < 99


def test_stage_one_keeps_exhausts_only_while_air_can_flow():
    device = _armed_device()
    duties, status = device.step(3 * MS + 35 * MS, 2e5, P0 + 100.0)
    assert status & DeviceStatus.WD_INLETS_CLOSED
    assert duties == (0.0, 0.3, 0.0, 0.0)  # B is at ambient: its exhaust is not pulsed


def test_latch_refuses_arm_until_a_safe_command():
    device = DeviceLogic(start_ns=0, p0=P0)
    device.on_command(_cmd(1), 1 * MS)  # power-up is latched: ARM refused
    duties, status = device.step(2 * MS, 2e5, 2e5)
    assert duties == (0.0,) * 4 and status & DeviceStatus.LATCHED and device.arm_refused == 1
    device.on_command(_cmd(2, CommandFlags.CLOSED), 3 * MS)
    device.on_command(_cmd(3), 4 * MS)
    duties, status = device.step(5 * MS, 2e5, 2e5)
    assert duties == (0.4, 0.3, 0.0, 0.2) and not status & DeviceStatus.LATCHED
    device.step(5 * MS + 120 * MS, 2e5, 2e5)  # host silent: watchdog vent, latched again
    device.on_command(_cmd(4), 126 * MS)
    duties, status = device.step(127 * MS, 2e5, 2e5)
    assert duties == (0.0, 1.0, 0.0, 1.0) and status & DeviceStatus.LATCHED
    assert status & DeviceStatus.LINK_OK and device.arm_refused == 2


def test_vent_holds_exhausts_open_to_ambient_then_closes_without_chatter():
    device = DeviceLogic(start_ns=0, p0=P0)
    device.on_command(_cmd(1, CommandFlags.VENT), 1 * MS)
    rng = np.random.default_rng(3)
    p = np.array([3.0e5, P0 + 1e3])
    history = []
    for tick in range(1, 200):
        now = tick * PERIOD_NS
        device.on_command(_cmd(tick + 1, CommandFlags.VENT), now - MS)
        measured = p + 200.0 * rng.standard_normal(2)
        duties, status = device.step(now, *measured)
        history.append(duties)
        open_ = np.array([duties[1], duties[3]])
        p = P0 + (p - P0) * np.exp(-open_ * 0.005 / 0.03)
    duties = np.array(history)
    assert np.all(duties[:, [0, 2]] == 0.0) and set(np.unique(duties)) <= {0.0, 1.0}
    assert np.count_nonzero(np.diff(duties[:, 1])) == 1  # A: open, then closed once
    assert np.all(duties[:, 3] == 0.0)  # B starts below the open margin: never opened
    assert [e["event"] for e in device.events].count("vent_complete") == 1
    duties, _ = device.step(300 * PERIOD_NS, math.nan, P0)  # a failed sensor: vent A blind
    assert duties == (0.0, 1.0, 0.0, 0.0)


def test_clean_shutdown_vent_then_closed_leaves_the_device_unlatched():
    """docs/protocol.md, Shutdown: after the host's VENT and CLOSED, its silence runs the
    watchdog (stage 2 vents whatever is left) without latching, so the next ARM applies."""
    device = _armed_device()
    device.on_command(_cmd(3, CommandFlags.VENT), 6 * MS)
    duties, status = device.step(10 * MS, 2e5, 2e5)
    assert duties == (0.0, 1.0, 0.0, 1.0) and status & DeviceStatus.VENT_ACTIVE
    device.on_command(_cmd(4, CommandFlags.CLOSED), 11 * MS)
    duties, status = device.step(15 * MS, P0, P0)
    assert duties == (0.0,) * 4 and not status & (DeviceStatus.ARMED | DeviceStatus.LATCHED)
    for now in range(20, 400, 5):  # the host is gone
        duties, status = device.step(now * MS, P0, P0)
        assert not status & DeviceStatus.LATCHED and duties == (0.0,) * 4
    assert status & DeviceStatus.WD_VENT and not status & DeviceStatus.LINK_OK
    stages = [e for e in device.events if e["event"].startswith("watchdog")]
    assert [e["latched"] for e in stages] == [False, False]
    device.on_command(_cmd(5), 401 * MS)
    duties, status = device.step(405 * MS, 2e5, 2e5)
    assert duties == (0.4, 0.3, 0.0, 0.2) and status & DeviceStatus.ARMED
    assert device.ack == 5


def test_refused_arms_do_not_hold_a_latched_device_in_stage_one():
    """While latched, ARMs keep LINK_OK and are acknowledged, but the watchdog stays timed
    from the last command acted on: stage 2 vents 100 ms after it."""
    device = _armed_device()  # last command acted on: ARM at 3 ms
    device.step(3 * MS + 35 * MS, 2e5, 2e5)  # stage 1, latched
    seq = 3
    for now in range(40, 130, 5):
        device.on_command(_cmd(seq), (now - 1) * MS)
        duties, status = device.step(now * MS, 2e5, 2e5)
        assert status & DeviceStatus.LATCHED and status & DeviceStatus.LINK_OK
        assert not status & DeviceStatus.ARMED and duties[0] == duties[2] == 0.0
        assert device.ack == seq
        seq += 1
    assert status & DeviceStatus.WD_VENT and duties == (0.0, 1.0, 0.0, 1.0)
    assert device.arm_refused == seq - 3


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("stuck-open:1@0.5", ("stuck-open", 1, 0.5)),
        ("source:6e5@1", ("source", 6e5, 1.0)),
        ("nan:p_a@0.2", ("nan", "p_a", 0.2)),
        ("stuck:beta", ("stuck", "beta", 0.0)),
        ("blackout:inf@1.0", ("blackout", math.inf, 1.0)),
        ("unarmed@1.5", ("unarmed", 0, 1.5)),
        ("ack-frozen@1", ("ack-frozen", 0, 1.0)),
        ("clock-back:0.5@1", ("clock-back", 0.5, 1.0)),
        ("bad-status:12@1", ("bad-status", 12, 1.0)),
        ("bad-reserved@0.1", ("bad-reserved", 0, 0.1)),
    ],
)
def test_fault_specs(spec, expected):
    fault = parse_fault(spec)
    assert (fault.kind, fault.arg, fault.start) == expected


@pytest.mark.parametrize(
    "spec",
    [
        "stuck-open:5@1",
        "source:-1@1",
        "nan:p_x@1",
        "boom:1@1",
        "blackout:0@1",
        "nan:p_a@x",
        "unarmed:1@1",
        "bad-status:3@1",
        "clock-back:-1@1",
    ],
)
def test_bad_fault_specs_exit_2(spec, tmp_path, capsys):
    key = write_key_file(tmp_path / "key")
    argv = ["--port", "1", "--peer-port", "2", "--key-file", str(key), "--fault", spec]
    assert emulator.main(argv) == 2
    assert "--fault" in capsys.readouterr().err


def test_negative_seed_exits_2_naming_it(tmp_path, capsys):
    key = write_key_file(tmp_path / "key")
    with pytest.raises(SystemExit) as info:
        emulator.main(["--port", "0", "--peer-port", "9", "--key-file", str(key), "--seed", "-1"])
    assert info.value.code == 2 and "--seed" in capsys.readouterr().err


def test_port_in_use_and_missing_key_exit_2(tmp_path, capsys):
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    port = taken.getsockname()[1]
    key = write_key_file(tmp_path / "key")
    assert emulator.main(["--port", str(port), "--peer-port", "9", "--key-file", str(key)]) == 2
    assert f"UDP port {port}" in capsys.readouterr().err
    taken.close()
    args = ["--port", "0", "--peer-port", "9", "--key-env", "SAPB_UNSET_FOR_TEST"]
    assert emulator.main(args) == 2
    assert "SAPB_UNSET_FOR_TEST" in capsys.readouterr().err


# --- the coarse plant step ------------------------------------------------------------------


def test_emulator_step_stays_finite_and_close_to_the_fine_step():
    params = reference_params()
    coarse, fine = StepConfig(substeps=2), StepConfig(substeps=20)
    rng = np.random.default_rng(0)
    duties = rng.uniform(0.0, 1.0, (300, 4))
    duties[:30] = (1.0, 0.0, 0.0, 0.0)  # fill A from ambient at full flow
    duties[30:40] = (0.0, 1.0, 1.0, 0.0)  # then swap
    states = {}
    for name, config, n in (("coarse", coarse, 300), ("fine", fine, 40)):
        s = initial_state(params, config, xp=np)
        xs = []
        for k in range(n):
            s = advance_tick_unrolled(params, s, duties[k], config, xp=np)
            xs.append(s.x.copy())
        states[name] = np.array(xs)
    c, f = states["coarse"], states["fine"]
    assert np.all(np.isfinite(c))
    assert np.all((c[:, [P_A, P_B]] > 0.5 * P0) & (c[:, [P_A, P_B]] < params.supply.p_src + 1.0))
    err_p = np.abs(c[:40, [P_A, P_B]] - f[:, [P_A, P_B]]).max()
    err_alpha = np.abs(c[:40, 2] - f[:, 2]).max()
    print(f"2 vs 20 sub-steps over 40 ticks: {err_p:.0f} Pa, {err_alpha * 1e3:.2f} mrad")
    assert err_p < 1e3 and err_alpha < 5e-3


# --- emulator subprocess over real UDP -------------------------------------------------------
#
# These run in real time on a machine whose two cores are shared. Each run first checks that
# the link kept 200 Hz up to the injected fault (no watchdog stage, no host trip before it)
# and that the emulator ticked on schedule at the watchdog transitions measured; a run that
# did not is repeated, up to three times, and then fails with the timing numbers.

# No balancing controller here, so the pendulum falls: beta is not supervised. Sensor frames
# may come late on a loaded machine: the sensor-timeout ladder (unit tested in
# test_supervisor.py) is stretched to 200 ms so these tests see their own faults.
TEST_CONFIG = SupervisorConfig(beta_max=1e6, close_after=20, vent_after=40)
ATTEMPTS = 3
FAST = ("--substeps", "1")  # halves the emulator's CPU load; physics accuracy is tested above


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT))


def _start_emulator(key_path, port, peer_port, duration, *extra):
    args = [sys.executable, "-m", "runtime.io.emulator", "--port", str(port)]
    args += ["--peer-port", str(peer_port), "--key-file", str(key_path), "--json"]
    args += ["--duration", str(duration), "--seed", "1", *extra]
    return subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env()
    )


def _finish(proc):
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    return json.loads(out), out + err


def regulator(frame, t):
    """Co-contraction around 1.6 bar with a 2 Hz wobble: valves move air, alpha stays ~0."""
    p_des = 1.6e5 + 0.1e5 * math.sin(2 * math.pi * 2 * t)
    duties = []
    for p in (frame.p_a, frame.p_b):
        e = (p_des - p) / 0.3e5
        duties += [min(1.0, e) if e > 0.12 else 0.0, min(1.0, -e) if -e > 0.12 else 0.0]
    return tuple(duties)


def host_loop(bridge, duration, config=TEST_CONFIG):
    """The 200 Hz host: poll, supervise, send, for ``duration`` s after the first sensor
    frame (about the emulator's t = 0). Arms once, 0.1 s after sensors flow."""
    end = time.monotonic() + 5.0
    while bridge.poll_sensors() is None:
        assert time.monotonic() < end, "emulator never sent a sensor frame"
        bridge.send_command((0.0,) * 4, CommandFlags.VENT)
        time.sleep(0.005)
    state, previous, last = init(config), (0.0,) * 4, None
    trace, start = [], time.monotonic()
    armed_once = False
    for k in range(int(duration * 200)):
        poll = bridge.poll()
        frame = poll.frame
        latched = frame is not None and bool(frame.status & DeviceStatus.LATCHED)
        inp = SupervisorInput(
            tick=k, sensors=frame, duties=previous, sensor_invalid=poll.invalid > 0,
            device_latched=latched,
        )  # fmt: skip
        state = update(config, state, inp)
        last = frame or last
        if not armed_once and frame is not None and k > 20:  # disarmed, or timed out at start
            state, armed_once = rearm(config, state, tick=k), True
        ctrl = regulator(last, time.monotonic() - start) if last else (0.0,) * 4
        duties = select_duties(state, controller=ctrl, previous=previous)
        flags = command_flags(state.mode)
        bridge.send_command(duties if flags is CommandFlags.ARM else (0.0,) * 4, flags)
        trace.append((k, time.monotonic_ns(), state.mode, state.reason, poll.invalid))
        previous = duties
        time.sleep(max(0.0, start + (k + 1) / 200 - time.monotonic()))
    return state, trace


def _events(summary, name, after_s=0.0):
    return [e for e in summary["watchdog"]["events"] if e["event"] == name and e["t_s"] >= after_s]


def _kept_real_time(summary, until_ns, trace=()):
    """No watchdog stage between the host taking over and ``until_ns``, and no host trip."""
    events = summary["watchdog"]["events"]
    took_over = next((e["device_ns"] for e in events if e["event"] == "latch_cleared"), None)
    if took_over is None:
        return False
    stages = [e for e in events if e["event"].startswith("watchdog")]
    host_trip = [t for t in trace if t[2] is Mode.TRIPPED and t[1] < until_ns]
    return not host_trip and not [e for e in stages if took_over < e["device_ns"] < until_ns]


def _on_schedule(events):
    """The emulator ticked when it expected to at these watchdog transitions (the 40/100 ms
    bound assumes a tick at most TICK_MARGIN_NS later than expected)."""
    return all(e["overshoot_ms"] <= TICK_MARGIN_NS / MS for e in events)


def _fault_ns(summary):
    return next(
        e["device_ns"] for e in summary["watchdog"]["events"] if e["event"].startswith("fault_")
    )


def _retry(attempt):
    """Run ``attempt()`` -> (kept_real_time, result) until the machine kept real time."""
    diagnostics = []
    for _ in range(ATTEMPTS):
        ok, result, summary = attempt()
        if ok:
            return result
        diagnostics.append(
            {k: summary[k] for k in ("tick_cost_ms", "lateness_ms")}
            | {"max_command_gap_ms": summary["commands"]["max_gap_ms"]}
        )
        print(f"not real time, repeating: {diagnostics[-1]}")
    pytest.fail(f"the link did not keep 200 Hz in {ATTEMPTS} attempts: {diagnostics}")


def _vented(summary, name):
    """Nothing left above ambient (a sealed bladder may sit below it once the arm moves)."""
    return summary["final"][name] < P0 + 5e3


def _latency_ms(event):
    """From the arrival of the last command the device acted on to the device tick that
    acted: what the watchdog is timed from (docs/protocol.md, *Watchdog*). The frame's own
    delivery (host send to arrival, :func:`_transit_ms`) is the network's, not the device's:
    on a loaded machine loopback delivery alone took over 1 ms."""
    return event["age_ms"]


def _transit_ms(event):
    """Host send time of the last command acted on to its arrival (both CLOCK_MONOTONIC)."""
    arrival_ns = event["device_ns"] - event["age_ms"] * 1e6
    return (arrival_ns - event["last_command_host_ns"]) / 1e6


def _run_with_host(tmp_path, duration, faults, config=TEST_CONFIG, emulator_s=None):
    key_path = write_key_file(tmp_path / f"key{time.monotonic_ns()}")
    key = load_key(key_file=key_path)
    port = _free_port()
    extra = [arg for f in faults for arg in ("--fault", f)] + list(FAST)
    with UdpBridge(key=key, peer_port=port) as bridge:
        proc = _start_emulator(
            key_path, port, bridge.local_port, emulator_s or duration + 0.2, *extra
        )
        state, trace = host_loop(bridge, duration, config)
    summary, text = _finish(proc)
    assert key_path.read_text().strip() not in text  # the key is never printed
    return state, trace, summary


def test_lost_commands_vent_within_100_ms(tmp_path):
    def attempt():
        # the emulator runs 1.2 s past the blackout: the vent's completion (a few hundred
        # ms of emptying) still falls inside it when the loaded machine stretches its ticks
        state, trace, summary = _run_with_host(
            tmp_path, 1.5, ["blackout:0.025@0.8", "blackout:inf@1.2"], emulator_s=2.4
        )
        ok = _kept_real_time(summary, _fault_ns(summary), trace)  # up to the short blackout
        stages = [e for e in summary["watchdog"]["events"] if e["event"].startswith("watch")]
        ok = ok and _on_schedule([e for e in stages if e["t_s"] >= 1.2][:2])
        return ok, (state, trace, summary), summary

    state, trace, summary = _retry(attempt)
    short = [e for e in summary["watchdog"]["events"] if 0.8 <= e["t_s"] < 1.2]
    # 5 lost commands (25 ms): no vent; stage 1 only where waiting one more tick would have
    # passed 40 ms (host jitter stretching the gap; the host then trips on LATCHED)
    assert not [e for e in short if e["event"] == "watchdog_vent"]
    stage1 = [e for e in short if e["event"] == "watchdog_inlets_closed"]
    assert all(e["age_ms"] + e["next_ms"] + 1.0 >= 40.0 for e in stage1)
    inlets = _events(summary, "watchdog_inlets_closed", 1.2)
    vent = _events(summary, "watchdog_vent", 1.2)
    assert inlets and vent
    latency_in, latency_vent = _latency_ms(inlets[0]), _latency_ms(vent[0])
    print(
        f"blackout: inlets closed {latency_in:.1f} ms, vent {latency_vent:.1f} ms after the "
        f"last command arrived ({_transit_ms(vent[0]):.2f} ms after it was sent); short "
        f"blackout: {[e['event'] for e in short]}; emulator tick cost "
        f"{summary['tick_cost_ms']}, lateness {summary['lateness_ms']}"
    )
    assert latency_in <= 40.0 and latency_vent <= 100.0
    assert summary["commands"]["dropped_injected"] >= 5
    assert _events(summary, "vent_complete", 1.2)
    assert _vented(summary, "p_a") and _vented(summary, "p_b")
    assert state.mode is Mode.TRIPPED  # the host saw the device latch, or lost the sensors
    assert len([t for t in trace if t[2] is Mode.ARMED]) > 100


HOST_SCRIPT = f"""
import math, sys, time
from runtime.io.protocol import CommandFlags, load_key
from runtime.io.udp import UdpBridge
{inspect.getsource(regulator)}
bridge = UdpBridge(key=load_key(key_file=sys.argv[1]), port=int(sys.argv[2]),
                   peer_port=int(sys.argv[3]))
start, last, k, seen = time.monotonic(), None, 0, 0
while True:
    last = bridge.poll_sensors() or last
    seen += last is not None
    if seen < 20:  # VENT clears the device's power-up latch
        bridge.send_command((0.0,) * 4, CommandFlags.VENT)
    else:
        bridge.send_command(regulator(last, time.monotonic() - start), CommandFlags.ARM)
        if seen == 80:
            print("armed", flush=True)
    k += 1
    time.sleep(max(0.0, start + k / 200 - time.monotonic()))
"""


@pytest.mark.slow
def test_host_killed_with_sigkill_device_vents_within_100_ms(tmp_path):
    """The emulator at its default settings; the host a separate process, killed -9."""

    def attempt():
        key_path = write_key_file(tmp_path / f"key{time.monotonic_ns()}")
        port, host_port = _free_port(), _free_port()
        proc = _start_emulator(key_path, port, host_port, 2.4)
        host = subprocess.Popen(
            [sys.executable, "-c", HOST_SCRIPT, str(key_path), str(host_port), str(port)],
            stdout=subprocess.PIPE, text=True, env=_env(),
        )  # fmt: skip
        try:
            assert host.stdout.readline().strip() == "armed"
            time.sleep(0.3)
        finally:
            host.send_signal(signal.SIGKILL)
            host.wait()
            host.stdout.close()
        killed_ns = time.monotonic_ns()
        summary, _ = _finish(proc)
        stages = [e for e in summary["watchdog"]["events"] if e["event"].startswith("watch")]
        ok = _kept_real_time(summary, killed_ns - 20 * MS)
        ok = ok and _on_schedule([e for e in stages if e["device_ns"] > killed_ns - 200 * MS])
        return ok, (summary, killed_ns), summary

    summary, killed_ns = _retry(attempt)
    vent = [e for e in _events(summary, "watchdog_vent") if e["device_ns"] > killed_ns - 200 * MS]
    assert vent, summary["watchdog"]["events"]
    latency = _latency_ms(vent[0])
    print(
        f"host SIGKILL: device vent {latency:.1f} ms after the last command it received "
        f"({_transit_ms(vent[0]):.2f} ms after it was sent)"
    )
    assert latency <= 100.0
    assert summary["peak_pa"]["p_a"] > 1.4e5  # the host had pressurised the bladders
    assert [e for e in _events(summary, "vent_complete") if e["device_ns"] > vent[0]["device_ns"]]
    assert _vented(summary, "p_a") and _vented(summary, "p_b")


@pytest.mark.parametrize(
    ("fault", "reasons", "final_p_a"),
    [
        ("source:6e5@0.9", {Trip.SOURCE_OVERPRESSURE}, (P0 - 5e3, P0 + 5e3)),
        ("stuck-open:1@0.9", {Trip.OVERPRESSURE, Trip.ALPHA_RANGE}, (2.8e5, 3.3e5)),
    ],
)
def test_over_pressure_is_vented_with_the_peak_below_the_limit(tmp_path, fault, reasons, final_p_a):
    def attempt():
        state, trace, summary = _run_with_host(tmp_path, 1.6, [fault])
        return _kept_real_time(summary, _fault_ns(summary), trace), (state, summary), summary

    state, summary = _retry(attempt)
    peak = max(summary["peak_pa"].values())
    print(f"{fault}: host trip {state.reason}, peak {peak / 1e5:.3f} bar abs, final p_a "
          f"{summary['final']['p_a'] / 1e5:.3f} bar abs")  # fmt: skip
    assert state.mode is Mode.TRIPPED and state.reason in reasons
    assert peak < TEST_CONFIG.p_max < BLADDER_RATING
    # a failed regulator: inlets closed, both vented; an inlet stuck open at 4 bar: the
    # exhaust stays open against it and holds A near the 3.0 bar flow equilibrium
    assert final_p_a[0] < summary["final"]["p_a"] < final_p_a[1]
    assert _vented(summary, "p_b")


@pytest.mark.parametrize(
    ("fault", "reason", "max_ticks"),
    [
        ("nan:p_a@0.9", Trip.SENSOR_INVALID, 2),
        ("bad-status:12@0.9", Trip.SENSOR_INVALID, 2),
        ("stuck:p_b@0.9", Trip.STUCK_SENSOR, 40),
    ],
)
def test_sensor_faults_trip_the_host_and_vent(tmp_path, fault, reason, max_ticks):
    # a frozen p_b reading makes the test regulator run B away, which the alpha limit
    # would catch too; leave alpha unsupervised here so the stuck-sensor check must act
    config = dataclasses.replace(TEST_CONFIG, alpha_max=2.0)

    def attempt():
        state, trace, summary = _run_with_host(tmp_path, 1.6, [fault], config)
        return _kept_real_time(summary, _fault_ns(summary), trace), (state, trace, summary), summary

    state, trace, summary = _retry(attempt)
    assert state.mode is Mode.TRIPPED and state.reason is reason
    trip = next(t for t in trace if t[2] is Mode.TRIPPED)
    ticks = (trip[1] - _fault_ns(summary)) / (5 * MS)
    print(f"{fault}: host tripped {reason.value} {ticks:.1f} ticks after the fault")
    assert 0 < ticks <= max_ticks
    if reason is Trip.SENSOR_INVALID:  # the first invalid frame trips the same tick
        first_invalid = next(t for t in trace if t[4] > 0)
        assert first_invalid[0] == trip[0]
    assert _vented(summary, "p_a") and _vented(summary, "p_b")
