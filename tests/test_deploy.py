"""The deploy loop end to end: over UDP against the plant emulator (packet loss, telemetry),
and in real time against the in-process plant with busy cores."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from runtime import artifact
from runtime.cli import main as deploy_main
from runtime.control.pressure import default_pressure_params
from runtime.io.protocol import load_key, write_key_file
from runtime.io.udp import UdpBridge
from runtime.loop import RunOptions, UdpPlant, noise_rows, realtime_priority, run
from runtime.physics.params import reference_params
from runtime.physics.plant import StepConfig
from runtime.supervisor import SensorValues
from runtime.telemetry import read_ticks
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


def test_deploy_over_udp_balances_and_logs(controller_dir, key_path, tmp_path, capsys):
    emu, device, host = start_emulator(key_path, duration=6.0)
    log = tmp_path / "run.mcap"
    try:
        code = deploy_main(
            [
                str(controller_dir),
                "--plant",
                "udp",
                "--peer-port",
                str(device),
                "--port",
                str(host),
                "--key-file",
                str(key_path),
                "--duration",
                "2",
                "--log",
                str(log),
                "--json",
            ]
        )
    finally:
        emu.terminate()
        emu.communicate(timeout=30)
    summary = json.loads(capsys.readouterr().out)
    assert code == 0
    assert summary["balanced"] and summary["ticks"] == 400
    ticks = read_ticks(log)
    assert len(ticks["tick"]) == 400 and summary["log"]["dropped"] == 0
    assert deploy_main(["inspect", str(log), "--out", str(tmp_path / "inspect"), "--json"]) == 0
    assert (tmp_path / "inspect" / "ticks.parquet").is_file()


@pytest.mark.slow
@pytest.mark.parametrize(
    ("loss", "runs", "required"), [(0.01, 5, 1.0), (0.05, 20, 0.95), (0.10, 5, None)]
)
def test_balance_under_random_packet_loss(controller_dir, key_path, loss, runs, required):
    """Commands and sensor frames each dropped with probability ``loss``; at <= 5% loss the
    pendulum stays up (no trip, |beta| < 90 deg) in >= 95% of the runs (counts in README)."""
    results = [episode(controller_dir, key_path, drop=loss, seed=100 + i) for i in range(runs)]
    kept = sum(r["balanced"] and not r["trips"] for r in results)
    trips = [r["trips"] for r in results]
    print(f"loss {loss:.0%}: balance kept in {kept}/{runs} runs; trips: {trips}")
    assert all(r["ticks"] == 400 for r in results)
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
    assert deploy_main(["bench", str(controller_dir), "--duration", "0.5", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["ticks"] == 100
    for key in ("lateness_p99_us", "compute_p99_us_lqg", "compute_p99_us_mpc"):
        assert key in summary
