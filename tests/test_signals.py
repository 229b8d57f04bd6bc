"""Interrupts (issue "Nothing lost", item 8): SIGINT and SIGTERM end a command with exit
130 or 143 and one line on stderr, the previous ``--out`` intact and the stage removed."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from runtime.outdir import MANIFEST
from runtime.telemetry import TelemetryWriter

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _children_interruptible():
    """Children start with SIGINT and SIGTERM at their defaults. A test run that ignores
    SIGINT (a background job of a non-interactive shell) would pass SIG_IGN on, and the
    commands, like Python itself, keep a signal their parent ignored. A handled signal
    is reset to its default across exec (no preexec_fn: forking jax is unsafe)."""
    previous = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    yield
    signal.signal(signal.SIGINT, previous[0])
    signal.signal(signal.SIGTERM, previous[1])


def _communicate(proc: subprocess.Popen, timeout: float) -> str:
    """stderr of ``proc`` once it ends; killed (and reaped) if it outlives ``timeout``."""
    try:
        return proc.communicate(timeout=timeout)[1]
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise


def _start(args: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, *args],
        cwd=ROOT,
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def _wait_for(predicate, timeout: float) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, "the command never reached the point to interrupt"
        time.sleep(0.05)


def _previous_output(out: Path) -> dict[str, bytes]:
    log = out.parent / "seed.mcap"
    with TelemetryWriter(log) as writer:
        writer.log_tick(tick=0, t=0.0)
    subprocess.run(
        [sys.executable, "-m", "runtime.cli", "inspect", str(log), "--out", str(out)],
        cwd=ROOT,
        check=True,
        capture_output=True,
    )
    return {p.name: p.read_bytes() for p in out.iterdir()}


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupted_study_keeps_the_previous_output(sig, code, tmp_path):
    out = tmp_path / "O"
    before = _previous_output(out)
    proc = _start(
        ["-m", "synthesis.cli", "run", "studies/paper.toml", "--quick", "--out", str(out)]
    )
    _wait_for(lambda: any(tmp_path.glob(".O.stage-*")) or proc.poll() is not None, 120)
    time.sleep(1.0)  # inside the evaluation (compiling or running)
    proc.send_signal(sig)
    err = _communicate(proc, 120)
    assert proc.returncode == code, err
    assert err.strip().splitlines() == [
        f"interrupted ({sig.name}): stopped; previous outputs left as they were"
    ]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert MANIFEST in before
    # no stage left; the tasks finished before the signal are kept beside --out for
    # `--resume` (README, "Studies on a cluster"), whole files only
    beside = sorted(p.name for p in tmp_path.iterdir())
    assert beside in (["O", "seed.mcap"], [".O.tasks", "O", "seed.mcap"]), beside
    if ".O.tasks" in beside:
        kept = [p.name for p in (tmp_path / ".O.tasks").iterdir()]
        assert "study.json" in kept and all(n == "study.json" or n.endswith(".npz") for n in kept)


@pytest.mark.slow
def test_ctrl_c_on_deploy_is_one_line_and_exit_130(tmp_path):
    art = tmp_path / "art"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "synthesis.cli",
            "emit",
            "--controller",
            "lqg-aware",
            "--out",
            str(art),
            "--duration",
            "1",
        ],
        cwd=ROOT,
        check=True,
        capture_output=True,
    )
    log = tmp_path / "run.mcap"
    proc = _start(["-m", "runtime.cli", str(art), "--duration", "60", "--log", str(log)])
    _wait_for(lambda: log.exists() and log.stat().st_size > 2000 or proc.poll() is not None, 60)
    proc.send_signal(signal.SIGINT)
    err = _communicate(proc, 30)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith(
        "interrupted (SIGINT)"
    )


UNRAISABLE = """
import os, signal, time
from runtime import interrupts

class Finalizer:
    def __del__(self):  # the signal arrives while Python runs a finalizer
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)

with interrupts.handled():
    try:
        f = Finalizer()
        del f
        interrupts.raise_if_pending()
    except KeyboardInterrupt:
        print("raised once, where it can be handled")
"""


def test_an_interrupt_inside_a_finalizer_is_raised_later_without_a_traceback():
    """jax's GC callback swallowed a KeyboardInterrupt and printed 'Exception ignored in'
    with a traceback before the command's one line (seen in 1 of 14 interrupted runs)."""
    out = subprocess.run(
        [sys.executable, "-c", UNRAISABLE],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.stdout.strip() == "raised once, where it can be handled"
    assert out.stderr == ""
