"""MCAP telemetry (runtime.telemetry): round trip, bounded queue, crash safety, inspect."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

from runtime.errors import ConfigError
from runtime.telemetry import (
    DEFAULT_TICK_FIELDS,
    TelemetryWriter,
    inspect,
    read_log,
    read_ticks,
    summary_text,
)

ROOT = Path(__file__).resolve().parents[1]


def _write(path, n=50, **kwargs):
    with TelemetryWriter(path, metadata={"artifact": "test"}, **kwargs) as writer:
        for k in range(n):
            writer.log_tick(
                tick=k,
                t=k / 200.0,
                fresh=k % 7 != 0,
                p_a=1.0e5 + k,
                p_b=math.nan if k == 3 else 1.2e5,
                alpha=0.01 * k,
                duties=np.array([0.1, 0.0, 0.2 + 0.001 * k, 0.0]),
                mode="armed" if k < 40 else "tripped",
                reason=None if k < 40 else "beta_range",
            )
        writer.log_event("trip", "beta beyond recovery", tick=40, beta=0.5)
    return writer.stats


def test_round_trip_columns_events_and_metadata(tmp_path):
    path = tmp_path / "run.mcap"
    stats = _write(path)
    assert (stats.written, stats.dropped, stats.errors) == (51, 0, 0)
    log = read_log(path)
    assert log.complete and log.metadata == {"artifact": "test"}
    ticks = log.ticks
    np.testing.assert_array_equal(ticks["tick"], np.arange(50))
    assert ticks["tick"].dtype == np.int64 and ticks["fresh"].dtype == bool
    assert np.isnan(ticks["p_b"][3]) and ticks["p_b"][4] == 1.2e5  # NaN written as null
    assert np.all(np.isnan(ticks["u"]))  # fields not given are null
    assert ticks["duties"].shape == (50, 4) and ticks["duties"][10, 2] == pytest.approx(0.21)
    assert ticks["reason"][0] == "" and ticks["reason"][45] == "beta_range"
    assert np.all(np.diff(ticks["log_time_ns"]) >= 0)
    assert log.events[0]["kind"] == "trip" and log.events[0]["data"] == {"beta": 0.5}
    np.testing.assert_array_equal(read_ticks(path)["alpha"], ticks["alpha"])


def test_file_is_standard_mcap_with_json_schemas(tmp_path):
    path = tmp_path / "run.mcap"
    _write(path, n=5)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {"/tick", "/event"}
        for channel in channels.values():
            schema = summary.schemas[channel.schema_id]
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        tick_schema = json.loads(summary.schemas[channels["/tick"].schema_id].data)
        assert set(tick_schema["properties"]) == set(DEFAULT_TICK_FIELDS)
        assert tick_schema["properties"]["duties"]["maxItems"] == 4
        assert summary.statistics.message_count == 6
        messages = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/tick"])]
    assert [m["tick"] for m in messages] == list(range(5))


def test_undeclared_field_and_bad_kind_are_config_errors(tmp_path):
    with TelemetryWriter(tmp_path / "a.mcap") as writer, pytest.raises(ConfigError, match="p_c"):
        writer.log_tick(tick=0, p_c=1.0)
    with pytest.raises(ConfigError, match="tick_fields.x"):
        TelemetryWriter(tmp_path / "b.mcap", tick_fields={"x": "complex"})
    (tmp_path / "a_file").write_text("")
    with pytest.raises(ConfigError, match="cannot create"):  # its parent is a file
        TelemetryWriter(tmp_path / "a_file" / "c.mcap")
    with TelemetryWriter(tmp_path / "new" / "d.mcap"):  # a missing parent is created
        pass
    assert (tmp_path / "new" / "d.mcap").is_file()


def test_full_queue_drops_and_counts_without_blocking(tmp_path):
    path = tmp_path / "run.mcap"
    writer = TelemetryWriter(path, queue_size=10, flush_interval=0.1)
    time.sleep(0.15)  # the thread has started and sleeps for its next interval
    costs, accepted = [], []
    for k in range(200):
        t = time.perf_counter()
        accepted.append(writer.log_tick(tick=k))
        costs.append(time.perf_counter() - t)
    stats = writer.close()
    assert sum(accepted) == stats.written == 200 - stats.dropped
    assert 10 <= stats.written < 200 and stats.dropped > 0
    assert max(costs) < 0.01  # never waits for the writer
    assert not writer.log_tick(tick=999)  # closed: dropped, counted
    ticks = read_ticks(path)["tick"]
    assert len(ticks) == stats.written and np.all(np.diff(ticks) > 0)


def test_log_tick_cost(tmp_path):
    with TelemetryWriter(tmp_path / "run.mcap") as writer:
        duties = np.zeros(4)
        costs = []
        for k in range(400):
            t = time.perf_counter()
            writer.log_tick(tick=k, t=k / 200, p_a=1e5, duties=duties, mode="armed", overrun=False)
            costs.append(time.perf_counter() - t)
            time.sleep(0.0005)
    costs.sort()
    print(f"log_tick: median {costs[200] * 1e6:.1f} us, p99 {costs[396] * 1e6:.1f} us")
    assert costs[200] < 2e-4


def test_truncated_file_reads_up_to_the_cut_at_any_offset(tmp_path):
    path = tmp_path / "run.mcap"
    _write(path, n=20)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    seen = []
    for size in range(0, len(data), 37):
        cut.write_bytes(data[:size])
        try:
            log = read_log(cut)
        except ConfigError:  # cut before the schemas were complete: nothing to read
            assert not seen
            continue
        n = len(log.ticks["tick"])
        np.testing.assert_array_equal(log.ticks["tick"], np.arange(n))
        assert log.complete == (size >= len(data) - 8)  # footer read; only the magic cut
        seen.append(n)
    assert seen == sorted(seen) and seen[0] == 0 and seen[-1] == 20


def test_not_a_log_is_a_config_error(tmp_path):
    bogus = tmp_path / "x.mcap"
    bogus.write_bytes(b"not an mcap file at all")
    with pytest.raises(ConfigError):
        read_log(bogus)
    with pytest.raises(ConfigError, match="not found"):
        read_log(tmp_path / "absent.mcap")


CHILD = """
import sys, time
import numpy as np
from runtime.telemetry import TelemetryWriter
writer = TelemetryWriter(sys.argv[1])
start = time.monotonic()
for k in range(100000):
    writer.log_tick(tick=k, t=k / 200, p_a=1e5 + k, duties=np.full(4, 0.1), mode="armed")
    print(k, flush=True)
    time.sleep(max(0.0, start + (k + 1) / 200 - time.monotonic()))
"""


def test_sigkill_loses_at_most_20_ticks_and_reads_without_repair(tmp_path):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True, env=env
    )
    last = -1
    try:
        while last < 300:  # 1.5 s of logging at 200 Hz
            last = int(child.stdout.readline())
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    remaining = child.stdout.read().split()
    child.stdout.close()
    if remaining:
        last = int(remaining[-1])
    log = read_log(path)  # the file as the kill left it: no footer, no repair
    ticks = log.ticks["tick"]
    lost = last - int(ticks[-1])
    print(f"SIGKILL at tick {last}: file holds ticks 0..{ticks[-1]}, lost {lost} ({lost * 5} ms)")
    assert not log.complete
    np.testing.assert_array_equal(ticks, np.arange(len(ticks)))
    assert 0 <= lost <= 20


def test_inspect_exports_parquet_and_png_and_summarises(tmp_path):
    path = tmp_path / "run.mcap"
    _write(path, n=60)
    out = tmp_path / "out"
    summary = inspect(path, out)
    text = summary_text(path, summary)
    assert "60 ticks" in text and "complete" in text and summary["damage"] is None
    summary["files"] = {k: out / v for k, v in summary["files"].items()}
    assert summary["ticks"] == 60 and summary["missing_ticks"] == 0
    assert summary["modes"] == {"armed": 40, "tripped": 20}
    assert summary["event_kinds"] == {"trip": 1}
    assert summary["ranges"]["p_a"] == [1.0e5, 1.0e5 + 59]
    table = pq.read_table(summary["files"]["ticks"])
    assert table.num_rows == 60 and "duties_2" in table.column_names
    assert table.column("mode").to_pylist()[-1] == "tripped"
    assert pq.read_table(summary["files"]["events"]).num_rows == 1
    png = Path(summary["files"]["plot"]).read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
