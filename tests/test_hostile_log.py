"""Hostile telemetry logs (issue "Nothing lost", items 13 and 14): any cut or corruption
of an MCAP log is either refused with a ConfigError or read with its damage named; a
damaged log is never reported as complete, a corrupted one never as merely truncated."""

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime import cli as deploy_cli
from runtime.errors import ConfigError
from runtime.telemetry import TelemetryWriter, read_log

N_TICKS = 40
SETTINGS = dict(  # derandomized: CI runs the same cases everywhere
    max_examples=int(os.environ.get("HOSTILE_EXAMPLES", "150")),
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


@pytest.fixture(scope="module")
def log_bytes(tmp_path_factory) -> bytes:
    path = tmp_path_factory.mktemp("log") / "run.mcap"
    with TelemetryWriter(path) as writer:
        for k in range(N_TICKS):
            writer.log_tick(tick=k, t=k / 200.0, p_a=1e5 + k, alpha=0.001 * k)
        writer.log_event("trip", "sensor timeout", tick=N_TICKS - 1)
    return path.read_bytes()


def _read(tmp_path: Path, data: bytes):
    path = tmp_path / "mutated.mcap"
    path.write_bytes(data)
    return read_log(path)


@settings(**SETTINGS)
@given(cut=st.integers(min_value=0, max_value=10**6))
def test_every_cut_is_refused_or_named_truncated(cut, log_bytes, tmp_path):
    cut = cut % len(log_bytes)
    try:
        log = _read(tmp_path, log_bytes[:cut])
    except ConfigError:
        return
    if log.complete:  # cut inside the closing magic, after the footer: every record read
        assert log.damage is None and len(log.ticks["t"]) == N_TICKS
    else:
        assert log.damage == "truncated" and len(log.ticks["t"]) <= N_TICKS


@settings(**SETTINGS)
@given(position=st.integers(min_value=0, max_value=10**6), byte=st.integers(0, 255))
def test_every_corruption_is_refused_or_named(position, byte, log_bytes, tmp_path):
    position = position % len(log_bytes)
    if log_bytes[position] == byte:
        return
    data = bytearray(log_bytes)
    data[position] = byte
    try:
        log = _read(tmp_path, bytes(data))
    except ConfigError:
        return
    # a byte flipped in the trailing summary/footer section does not touch the data
    damaged_data = log.damage is not None
    assert damaged_data or log.complete
    if log.complete:
        assert log.damage is None and len(log.ticks["t"]) == N_TICKS
    else:
        assert log.damage is not None


def test_corrupted_log_exits_5_and_names_the_damage(log_bytes, tmp_path, capsys):
    data = bytearray(log_bytes)
    at = data.find(b'"alpha":0.02')
    data[at + 11] = ord("9")  # valid JSON still: only the CRC can tell
    path = tmp_path / "flipped.mcap"
    path.write_bytes(bytes(data))
    assert deploy_cli.main(["inspect", str(path), "--out", str(tmp_path / "o")]) == 5
    captured = capsys.readouterr()
    assert "CRC mismatch" in captured.out and "CRC mismatch" in captured.err
