"""The deploy loop end to end: over UDP against the plant emulator (packet loss, telemetry),
and in real time against the in-process plant with busy cores."""

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from runtime import artifact, loop
from runtime.cli import main as deploy_main
from runtime.control.pressure import default_pressure_params
from runtime.io.protocol import (
    CommandFlags,
    DeviceStatus,
    Reject,
    SensorFrame,
    load_key,
    write_key_file,
)
from runtime.io.udp import BridgeCounters, SensorPoll, UdpBridge
from runtime.loop import RunOptions, UdpPlant, noise_rows, realtime_priority, run
from runtime.physics.params import reference_params
from runtime.physics.plant import StepConfig
from runtime.supervisor import SensorValues, SupervisorConfig
from runtime.telemetry import read_log, read_ticks
from synthesis.emit import emit
from synthesis.lqg import design

ROOT = Path(__file__).resolve().parents[1]
PLANT = reference_params()


@pytest.fixture(scope="module")
def controller_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("deploy") / "controller"
    law = design("lqg-aware", u_max=3.0, delay=0.016).law
    emit(
        out,
        name="lqg-aware",
        law=law,
        pressure=default_pressure_params(PLANT, jitter_amp=4000.0),
        plant=PLANT,
        step=StepConfig(substeps=5, history=14),
        compute_delay_ticks=1,
        seed=0,
        options=RunOptions(duration=1.0),
        metrics={},
    )
    return out


@pytest.fixture(scope="module")
def key_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("key") / "bridge.key"
    write_key_file(path)
    return path


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_emulator(key_path, *, duration: float, extra=()):
    """The plant emulator in its own process on free loopback ports: (process, device, host)."""
    device, host = free_port(), free_port()
    args = [sys.executable, "-m", "runtime.io.emulator", "--port", str(device), "--peer-port",
            str(host), "--key-file", str(key_path), "--duration", str(duration), "--json",
            *extra]  # fmt: skip
    proc = subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )  # fmt: skip
    return proc, device, host


def episode(controller_dir, key_path, *, seconds=2.0, drop=0.0, seed=1, telemetry=None):
    """One real-time run of the deploy loop against an emulator subprocess; its summary."""
    extra = ("--seed", str(seed), "--drop-commands", str(drop), "--drop-sensors", str(drop),
             "--substeps", "1")  # fmt: skip
    proc, device, host = start_emulator(key_path, duration=seconds + 3.0, extra=extra)
    try:
        bridge = UdpBridge(key=load_key(key_file=str(key_path)), peer_port=device, port=host)
        controller = artifact.load(controller_dir)
        with bridge, realtime_priority() as spin:
            _, summary = run(
                controller,
                UdpPlant(bridge),
                n_ticks=int(seconds * 200),
                realtime=True,
                p0=PLANT.gas.p0,
                telemetry=telemetry,
                spin=spin,
            )
    finally:
        proc.terminate()
        proc.communicate(timeout=30)
    return summary


ATTEMPTS = 3
FAST = ("--substeps", "1")  # halves the emulator's CPU load (the physics is not tested here)


def udp_args(controller_dir, key_path, device, host, *extra):
    return [str(controller_dir), "--plant", "udp", "--peer-port", str(device), "--port",
            str(host), "--key-file", str(key_path), "--json", *extra]  # fmt: skip


def stop_emulator(emu, after=0.0):
    time.sleep(after)
    emu.terminate()
    out, _ = emu.communicate(timeout=30)
    return json.loads(out)


@pytest.mark.slow
def test_deploy_over_udp_balances_logs_and_shuts_down_cleanly(
    controller_dir, key_path, tmp_path, capsys
):
    log = tmp_path / "run.mcap"
    for _ in range(ATTEMPTS):  # a loaded machine may lose five frames in a row: repeat
        emu, device, host = start_emulator(key_path, duration=8.0, extra=FAST)
        try:
            code = deploy_main(
                udp_args(controller_dir, key_path, device, host, "--duration", "2", "--log",
                         str(log))
            )  # fmt: skip
        finally:  # the host is silent now: give the device's watchdog time to run (200 ms)
            device_summary = stop_emulator(emu, after=0.3)
        out, err = capsys.readouterr()
        summary = json.loads(out)
        if summary["end_reason"] != "sensor_timeout":
            break
        print(f"the link lost frames, repeating: {summary['end_detail']}", file=sys.__stderr__)
    assert code == 0 and summary["end_reason"] == "completed" and summary["completed"]
    assert summary["balanced"] and summary["ticks"] == 400 == summary["ticks_planned"]
    assert f"deploy: bridge 127.0.0.1:{host} -> 127.0.0.1:{device}" in err  # item 18
    # every counter, zeros included (item 16); the device says it is the emulator
    link = summary["link"]
    assert set(link["rejected"]) == {r.value for r in Reject}
    assert set(link["host_checks"]) == {"time_ns_not_increasing", "ack_never_sent"}
    assert link["device_emulated"] and link["accepted"] >= 380
    # clean shutdown (item 19): vented, CLOSED acknowledged, and the device's watchdog,
    # which ran once the host went silent, did not latch
    shutdown = summary["shutdown"]
    assert shutdown["vented"] and shutdown["closed_acknowledged"], shutdown
    assert device_summary["device"]["last_command"] == "CLOSED"
    assert not device_summary["device"]["latched"]
    assert device_summary["device"]["watchdog_stage"] == 2  # stage 2 ran, unlatched
    assert device_summary["commands"]["arm_refused"] == 0
    ticks = read_ticks(log)
    assert len(ticks["tick"]) == 400 and summary["log"]["dropped"] == 0
    events = read_log(log).events
    kinds = [e["kind"] for e in events]
    assert kinds[0] == "arm" and kinds[-1] == "end"
    end = events[-1]["data"]
    assert end["reason"] == "completed" and end["link"]["rejected"] == link["rejected"]
    assert end["shutdown"]["closed_acknowledged"]
    assert deploy_main(["inspect", str(log), "--out", str(tmp_path / "inspect"), "--json"]) == 0
    assert (tmp_path / "inspect" / "ticks.parquet").is_file()


@pytest.mark.slow
def test_losing_the_device_exits_4_with_metrics_of_the_samples_that_arrived(
    controller_dir, key_path, tmp_path, capsys
):
    """Item 4: the device goes silent mid-run (the emulator is killed): a safe stop, exit 4,
    one line on stderr, and figures from the frames that arrived, never from stale ones."""
    log = tmp_path / "lost.mcap"
    for _ in range(ATTEMPTS):  # a loaded machine may lose frames before the kill: repeat
        emu, device, host = start_emulator(key_path, duration=30.0, extra=FAST)
        killer = threading.Timer(4.0, emu.kill)  # the emulator starts in 1-2 s, deploy arms
        killer.start()
        try:
            code = deploy_main(
                udp_args(controller_dir, key_path, device, host, "--duration", "8", "--log",
                         str(log))
            )  # fmt: skip
        finally:
            killer.cancel()
            emu.kill()
            emu.communicate(timeout=30)
        out, err = capsys.readouterr()
        assert out, err
        summary = json.loads(out)
        if summary["shutdown"].get("device_lost") and summary["ticks"] > 100:
            break
        print(
            f"the link lost frames before the kill, repeating: {summary['end_detail']}",
            file=sys.__stderr__,
        )
    assert code == 4
    safe = [line for line in err.splitlines() if line.startswith("deploy: safe stop")]
    assert len(safe) == 1 and "sensor_timeout" in safe[0] and "device lost" in safe[0]
    assert summary["end_reason"] == "sensor_timeout" and not summary["completed"]
    assert summary["balanced"] is False and summary["trips"] == ["sensor_timeout"]
    assert 100 < summary["ticks"] < summary["ticks_planned"] == 1600
    assert summary["fresh_samples"] <= summary["ticks"] - 5  # the five missing periods
    assert summary["alpha_p2p_deg"] > 0.0  # from arrived samples, not stale repeats
    assert summary["shutdown"]["device_lost"] and summary["shutdown"]["duration_ms"] < 200
    ticks = read_ticks(log)
    assert not ticks["fresh"][-5:].any()
    events = read_log(log).events
    trip = [e for e in events if e["kind"] == "trip"]
    assert len(trip) == 1 and trip[0]["data"]["reason"] == "sensor_timeout"
    assert events[-1]["kind"] == "end" and events[-1]["data"]["reason"] == "sensor_timeout"


@pytest.mark.parametrize(
    ("fault", "reason"),
    [
        ("unarmed@1.5", "device_not_following"),  # item 15: duties quietly not applied
        ("ack-frozen@1.5", "device_not_following"),  # item 15: commands not acknowledged
        ("bad-reserved@1.5", "sensor_invalid"),  # item 17: not non_finite
    ],
)
def test_a_device_fault_without_latched_trips_and_exits_4(
    controller_dir, key_path, capsys, monkeypatch, fault, reason
):
    monkeypatch.setattr(loop, "SHUTDOWN_VENT_S", 0.5)  # a frozen ack never confirms a VENT
    for _ in range(ATTEMPTS):  # a loaded machine may lose frames before the fault: repeat
        emu, device, host = start_emulator(key_path, duration=8.0, extra=("--fault", fault, *FAST))
        try:
            code = deploy_main(udp_args(controller_dir, key_path, device, host, "--duration", "5"))
        finally:
            stop_emulator(emu)
        out, err = capsys.readouterr()
        summary = json.loads(out)
        if summary["end_reason"] != "sensor_timeout":
            break
        print(
            f"the link lost frames before the fault, repeating: {summary['end_detail']}",
            file=sys.__stderr__,
        )
    assert code == 4 and summary["end_reason"] == reason, summary["end_detail"]
    assert f"deploy: safe stop: {reason}" in err
    if reason == "device_not_following":  # it did follow until the fault (its bit seen)
        assert summary["link"]["device_fault_injected"], summary["trip"]
    else:  # the faulty frames were all rejected: none reached the host's checks
        assert not summary["link"]["device_fault_injected"]
        assert "reserved" in summary["end_detail"] and summary["link"]["rejected"]["reserved"] >= 1


@pytest.mark.slow
@pytest.mark.parametrize(
    ("loss", "runs", "required"), [(0.01, 3, 1.0), (0.05, 8, 0.75), (0.10, 2, None)]
)
def test_balance_under_random_packet_loss(controller_dir, key_path, loss, runs, required):
    """Commands and sensor frames each dropped with probability ``loss``; at 1% loss the
    pendulum stays up (no trip, |beta| < 90 deg) in every run, at 5% in >= 6 of 8; at 10%
    the runs end as they report (a trip ends a run).

    Measured (README): 19/20 on a quiet machine, 15-19/20 at load average 4-10, where
    real-time frames also arrive late. The bound is a statistical one, not the best
    count: with a true rate of 95%, 6 or more of 8 happen with probability 0.994, so
    the test fails only when the rate has really dropped (8 runs, not 20, to keep the
    suite within its 10 minutes: each run is 2 s of real time; 16 of 20 had 0.997)."""
    results = [episode(controller_dir, key_path, drop=loss, seed=100 + i) for i in range(runs)]
    kept = sum(r["balanced"] and not r["trips"] for r in results)
    trips = [r["trips"] for r in results]
    print(f"loss {loss:.0%}: balance kept in {kept}/{runs} runs; trips: {trips}")
    assert all(r["ticks"] == 400 or r["trips"] for r in results)  # a trip ends a run
    assert all(
        r["end_reason"] == ("completed" if not r["trips"] else r["trips"][0]) for r in results
    )
    if required is not None:
        assert kept / runs >= required


class SensorReplay:
    """A plant stand-in that costs nothing: noisy samples around the upright trim. It
    isolates the runtime loop (supervisor, controllers, pacing) from the numpy plant,
    whose own 2.9 ms per tick is a simulation cost, not part of the runtime's budget."""

    def __init__(self, n):
        self.noise = noise_rows(3, n)

    def prepare(self):
        return self.sample(0)

    def sample(self, k):
        nz = self.noise[k]
        return SensorValues(
            p_src=4.01e5 + 200 * nz[2],
            p_a=1.5e5 + 200 * nz[3],
            p_b=1.5e5 + 200 * nz[4],
            temperature=293.15,
            alpha=5e-4 * nz[0],
            beta=5e-4 * nz[1],
        )

    def apply(self, k, duty, mode):
        pass

    def truth(self):
        return {}


@pytest.mark.slow
def test_real_time_with_one_busy_process_per_core(controller_dir):
    """Real-time pacing while every core runs a busy loop: at most 0.5% of ticks start more
    than 0.5 ms late, and never two outer-loop deadlines are missed in a row."""
    controller = artifact.load(controller_dir)
    n = 1200
    busy = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"])
        for _ in range(os.cpu_count() or 2)
    ]
    try:
        with realtime_priority() as spin:
            _, summary = run(
                controller, SensorReplay(n), n_ticks=n, realtime=True, p0=PLANT.gas.p0, spin=spin
            )
    finally:
        for p in busy:
            p.kill()
            p.wait()
    print(
        json.dumps(
            {
                k: summary[k]
                for k in ("late_ticks", "lateness_p99_us", "max_consecutive_outer_overruns")
            }
        )
    )
    assert summary["late_ticks"] <= 0.005 * n
    assert summary["max_consecutive_outer_overruns"] < 2


def test_deploy_bench_json(controller_dir, capsys):
    """The summary's keys; the exit code says whether every run completed (a real-time run
    on a loaded machine may trip on overruns: then 4, and the run says where it stopped)."""
    code = deploy_main(["bench", str(controller_dir), "--duration", "0.5", "--json"])
    summary = json.loads(capsys.readouterr().out)
    (run,) = summary["runs"]
    assert run["ticks_planned"] == 100 and run["kind"] == "lqg"
    assert summary["ticks"] == run["ticks"] <= 100
    assert summary["completed"] == (run["end_reason"] == "completed") == (run["ticks"] == 100)
    assert code == (0 if summary["completed"] else 4)
    for key in ("lateness_p99_us", "compute_p99_us_lqg", "compute_p99_us_mpc"):
        assert key in summary


def test_deploy_bench_run_ending_in_a_safe_state_exits_4(controller_dir, capsys, monkeypatch):
    """A benchmark run that the supervisor stopped is not a finished benchmark: exit 4, the
    artifact and where it stopped named on stderr (a real run whose end is then reported
    as an overrun trip, which a quiet machine does not reliably produce)."""
    import runtime.bench

    real = runtime.bench._bench_one

    def tripping(path, *, duration, seed):
        summary = real(path, duration=duration, seed=seed)
        return {**summary, "end_reason": "overruns", "end_detail": "3 of the last 20 ticks"}

    monkeypatch.setattr(runtime.bench, "_bench_one", tripping)
    assert deploy_main(["bench", str(controller_dir), "--duration", "0.1", "--json"]) == 4
    captured = capsys.readouterr()
    assert json.loads(captured.out)["completed"] is False
    assert f"{controller_dir} ended in a safe state" in captured.err
    assert "overruns: 3 of the last 20 ticks" in captured.err


# --- the host's checks of the device, on an in-process device (deterministic) -----------------


class FakeDevice:
    """Stands in for ``UdpBridge``: each poll returns one frame describing the commands sent
    before it (a device that follows at once). From the ``at``-th ARM command on, ``fault``
    breaks it: ``unarmed`` (duties quietly not applied), ``ack-frozen``, ``clock-back``,
    ``ack-ahead`` (acknowledges a command never sent)."""

    def __init__(self, fault=None, at=100):
        self.fault, self.at = fault, at
        self.sequence, self.frame_seq, self.time_ns = 5_000, 70, 10**9
        self.flags = None
        self.arms = 0
        self.frozen = None
        self.rng = np.random.default_rng(4)
        self.sent = 0

    def send_command(self, duties, flags):
        assert flags is CommandFlags.ARM or tuple(duties) == (0.0,) * 4  # zeros without ARM
        self.sequence += 1
        self.sent += 1
        self.flags = flags
        self.arms += flags is CommandFlags.ARM
        return self.sequence

    @property
    def last_sequence(self):
        return self.sequence

    def poll(self):
        broken = self.fault is not None and self.arms >= self.at
        self.frame_seq += 1
        self.time_ns += 5_000_000
        ack = self.sequence
        status = DeviceStatus.LINK_OK
        if self.flags is CommandFlags.ARM and not (broken and self.fault == "unarmed"):
            status |= DeviceStatus.ARMED
        if broken and self.fault == "ack-frozen":
            ack = self.frozen = self.frozen or ack
        if broken and self.fault == "ack-ahead":
            ack = self.sequence + 10
        time_ns = self.time_ns - (2 * 10**9 if broken and self.fault == "clock-back" else 0)
        nz = 200.0 * self.rng.standard_normal(3)
        frame = SensorFrame(
            self.frame_seq, time_ns, 4.01e5 + nz[0], 1.5e5 + nz[1], 1.5e5 + nz[2], 293.15,
            1e-4 * nz[0] / 200, 1e-4 * nz[1] / 200, ack, status,
        )  # fmt: skip
        return SensorPoll(frame, 0)

    @property
    def counters(self):
        return BridgeCounters(self.sent, 0, self.frame_seq, 0, self.frame_seq, {})

    local_address, peer_address = "127.0.0.1:1", "127.0.0.1:2"

    def close(self):
        pass


def fake_run(controller_dir, fault=None, n=300):
    controller = artifact.load(controller_dir)
    plant = UdpPlant(FakeDevice(fault))
    return run(controller, plant, n_ticks=n, realtime=False, p0=PLANT.gas.p0)[1]


def test_a_following_device_runs_to_the_end_and_is_shut_down_cleanly(controller_dir):
    summary = fake_run(controller_dir)
    assert summary["end_reason"] == "completed" and summary["ticks"] == 300
    assert summary["shutdown"]["vented"] and summary["shutdown"]["closed_acknowledged"]
    assert summary["link"]["host_checks"] == {"time_ns_not_increasing": 0, "ack_never_sent": 0}


@pytest.mark.parametrize("fault", ["unarmed", "ack-frozen"])
def test_a_device_that_stops_following_trips_within_the_documented_lag(
    controller_dir, fault, monkeypatch
):
    """Item 15: no ARMED bit, or no acknowledgement of recent ARM commands, for more than
    follow_lag_ticks (8 ticks, 40 ms): device_not_following, at most 9 ticks after the
    first faulty frame (tick 100), never before it."""
    monkeypatch.setattr(loop, "SHUTDOWN_VENT_S", 0.2)  # a frozen ack never confirms a VENT
    summary = fake_run(controller_dir, fault)
    assert summary["end_reason"] == "device_not_following"
    assert 100 < summary["trip"]["tick"] <= 100 + SupervisorConfig().follow_lag_ticks + 1
    # the shutdown believes only acknowledged frames: no CLOSED after an unconfirmed vent
    assert summary["shutdown"]["vented"] is (fault == "unarmed")
    assert summary["shutdown"]["closed_acknowledged"] is (fault == "unarmed")


@pytest.mark.parametrize(
    ("fault", "check"), [("clock-back", "time_ns_not_increasing"), ("ack-ahead", "ack_never_sent")]
)
def test_device_clock_and_acknowledgement_rules_trip_device_fault(controller_dir, fault, check):
    summary = fake_run(controller_dir, fault)
    assert summary["end_reason"] == "device_fault" and summary["trip"]["tick"] == 100
    assert summary["link"]["host_checks"][check] >= 1


# --- the command line --------------------------------------------------------------------------


def test_a_trip_on_the_simulated_plant_exits_4(controller_dir, capsys):
    argv = [str(controller_dir), "--lockstep", "--duration", "1", "--substeps", "2"]
    assert deploy_main([*argv, "--beta0", "25"]) == 4
    out, err = capsys.readouterr()
    assert "end=" in out and "balanced=False" in out
    assert len(err.strip().splitlines()) == 1 and err.startswith("deploy: safe stop: ")


def test_refusing_to_arm_exits_4_with_the_reason(controller_dir, capsys):
    argv = [str(controller_dir), "--lockstep", "--duration", "1", "--substeps", "2"]
    assert deploy_main([*argv, "--beta0", "40", "--json"]) == 4
    out, err = capsys.readouterr()
    summary = json.loads(out)
    assert summary["end_reason"] == "refused_to_arm" and summary["ticks"] == 0
    assert "beta_range" in summary["end_detail"] and "refused_to_arm" in err


@pytest.mark.parametrize(
    ("extra", "key"),
    [
        (["--lockstep", "--substeps", "0"], "--substeps"),
        (["--lockstep", "--substeps", "-3"], "--substeps"),
        (["--lockstep", "--beta0", "nan"], "--beta0"),
        (["--lockstep", "--duration", "0.001"], "--duration"),  # shorter than one tick
        (["--plant", "udp", "--peer-port", "9", "--key-file", "k"], "--port"),
        (["--plant", "udp", "--port", "70000", "--peer-port", "9", "--key-file", "k"], "--port"),
    ],
)
def test_bad_deploy_flags_exit_2_naming_the_flag(controller_dir, capsys, extra, key):
    assert deploy_main([str(controller_dir), "--duration", "0.1", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and key in err


@pytest.mark.parametrize(
    "argv",
    [["CTRL", "--seed", "-1"], ["bench", "CTRL", "--seed", "-1"]],
)
def test_a_negative_seed_exits_2_naming_seed(controller_dir, capsys, argv):
    argv = [str(controller_dir) if a == "CTRL" else a for a in argv]
    with pytest.raises(SystemExit) as info:
        deploy_main(argv)
    assert info.value.code == 2 and "--seed" in capsys.readouterr().err


def test_deploy_bench_zero_duration_exits_2(controller_dir, capsys):
    assert deploy_main(["bench", str(controller_dir), "--duration", "0"]) == 2
    assert "--duration" in capsys.readouterr().err
