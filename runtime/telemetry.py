"""Telemetry log: MCAP with JSON messages and JSON schemas (readable by Foxglove).

Channels: ``/tick`` (one flat message per 200 Hz tick; fields declared up front, see
:data:`DEFAULT_TICK_FIELDS`) and ``/event`` (mode changes, trips, operator actions).

The loop never waits for the disk: :meth:`TelemetryWriter.log_tick` appends the record to
a bounded queue (a full queue drops the record and counts it) and a writer thread, waking
every 10 ms, encodes and writes. Crash safety: the file is unchunked and every message is
flushed to the operating system as it is written (no fsync: a killed process loses only
what was still queued, about 10 ms; a power cut may lose more). Unchunked, because with
MCAP's default 1 MiB chunks a SIGKILL loses the unfinished chunk, the whole of a short log.
:func:`read_log` reads a file cut anywhere, up to its last complete message, without
repair.

Non-finite floats are written as JSON ``null`` and read back as NaN.
"""

from __future__ import annotations

import enum
import importlib.util
import json
import math
import re
import struct
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import CompressionType, Writer

from runtime.errors import ConfigError
from runtime.fileio import parse_json
from runtime.units import BAR, DEG_PER_RAD

MCAP_MAGIC = b"\x89MCAP0\r\n"  # the first 8 bytes of every MCAP file (MCAP spec)

TICK_TOPIC = "/tick"
EVENT_TOPIC = "/event"
PROFILE = "softarm.telemetry.v1"

DEFAULT_TICK_FIELDS: dict[str, str] = {
    "tick": "integer",  # loop tick counter
    "t": "number",  # loop time since start [s]
    "fresh": "boolean",  # a sensor sample arrived this tick
    "p_src": "number",  # [Pa]
    "p_a": "number",  # [Pa]
    "p_b": "number",  # [Pa]
    "temperature": "number",  # [K]
    "alpha": "number",  # [rad]
    "beta": "number",  # [rad]
    "p_a_des": "number",  # pressure set points [Pa]
    "p_b_des": "number",
    "u": "number",  # outer-loop input (normalised)
    "x_hat": "number[4]",  # estimator state (normalised)
    "duties": "number[4]",  # applied duties of valves 1..4
    "mode": "string",  # supervisor mode
    "reason": "string",  # trip reason, null when none
    "lateness_us": "number",  # tick start minus deadline [us]
    "compute_us": "number",  # tick compute time [us]
    "overrun": "boolean",
}
"""Field name -> kind: ``number``, ``integer``, ``boolean``, ``string`` or ``number[N]``."""

_ARRAY = re.compile(r"number\[([1-9][0-9]*)\]")
_SCALARS = {"number": "number", "integer": "integer", "boolean": "boolean", "string": "string"}


def _property_schema(kind: str) -> dict[str, Any]:
    if kind in _SCALARS:
        return {"type": [_SCALARS[kind], "null"]}
    n = int(_ARRAY.fullmatch(kind).group(1))
    return {"type": "array", "items": {"type": ["number", "null"]}, "minItems": n, "maxItems": n}


def _kind_from_schema(prop: Any) -> str:
    """The field kind a property of our tick schema declares; ValueError if it is not one
    :func:`_property_schema` writes."""
    kinds = prop.get("type") if isinstance(prop, dict) else None
    if kinds == "array" and isinstance(prop.get("maxItems"), int) and prop["maxItems"] >= 0:
        return f"number[{prop['maxItems']}]"
    if isinstance(kinds, list) and len(kinds) == 2 and kinds[0] in _SCALARS and kinds[1] == "null":
        return _SCALARS[kinds[0]]
    raise ValueError(f"unknown property schema {prop!r}")


def tick_schema(fields: Mapping[str, str]) -> dict[str, Any]:
    """JSON schema of the /tick messages for the declared fields.

    Raises:
        ConfigError: a field kind is not one of the allowed kinds.
    """
    for name, kind in fields.items():
        if kind not in _SCALARS and not _ARRAY.fullmatch(kind):
            raise ConfigError(
                f"telemetry.tick_fields.{name}",
                f"kind {kind!r} is not number, integer, boolean, string or number[N]",
            )
    return {
        "title": "softarm.Tick",
        "type": "object",
        "properties": {name: _property_schema(kind) for name, kind in fields.items()},
    }


EVENT_SCHEMA = {
    "title": "softarm.Event",
    "type": "object",
    "properties": {
        "tick": {"type": ["integer", "null"]},
        "kind": {"type": "string"},
        "message": {"type": "string"},
        "data": {"type": "object"},
    },
}


def _plain(value: Any) -> Any:
    """A JSON-ready copy: numpy to Python, enums to their value, non-finite floats to None."""
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, np.ndarray | list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, enum.Enum):
        return _plain(value.value)
    return value


@dataclass(frozen=True)
class TelemetryStats:
    """Counters of a writer: messages queued, written, dropped (queue full), write errors."""

    queued: int
    written: int
    dropped: int
    errors: int
    last_error: str | None


class TelemetryWriter:
    """MCAP log written by its own thread through a bounded queue.

    The queue is a deque that the thread empties every ``flush_interval``: appending never
    wakes the thread, so :meth:`log_tick` costs a few microseconds and never waits on a lock
    held by the writer. Each message is flushed to the operating system as it is written
    (the flush is a system call, so the thread also releases the GIL after every message).
    A SIGKILL loses what was queued but not yet written: at most about ``flush_interval``.

    Args:
        path: the MCAP file to create (its directory must exist).
        tick_fields: the /tick fields and kinds (default :data:`DEFAULT_TICK_FIELDS`).
        queue_size: records that may wait for the writer thread; beyond, records are dropped.
        flush_interval: how often the thread empties the queue [s].
        metadata: string pairs stored in the file (artifact id, plant digest, ...).

    Raises:
        ConfigError: the file cannot be created, a field kind is unknown, or the queue
            size or interval is not positive.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        tick_fields: Mapping[str, str] = DEFAULT_TICK_FIELDS,
        queue_size: int = 4096,
        flush_interval: float = 0.01,
        metadata: Mapping[str, str] | None = None,
    ):
        if queue_size < 1:
            raise ConfigError("telemetry.queue_size", f"must be >= 1, got {queue_size!r}")
        if not 0.0 < flush_interval <= 0.1:
            raise ConfigError(
                "telemetry.flush_interval", f"must be in (0, 0.1] s, got {flush_interval!r}"
            )
        self.path = Path(path)
        self._fields = dict(tick_fields)
        schema = tick_schema(self._fields)
        _check_replaceable(self.path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._stream = open(self.path, "wb")  # noqa: SIM115 (closed by the thread)
        except OSError as exc:
            raise ConfigError(
                str(self.path), f"cannot create telemetry log ({exc.strerror})"
            ) from None
        self._pending: deque = deque()
        self._capacity = queue_size
        self._interval = flush_interval
        self._queued = self._dropped = self._written = self._errors = 0
        self._last_error: str | None = None
        self._closed = False
        self._closing = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(schema, dict(metadata or {})), name="telemetry", daemon=True
        )
        self._thread.start()

    def __repr__(self) -> str:
        return f"TelemetryWriter({str(self.path)!r})"

    def _put(self, item) -> bool:
        if self._closed or len(self._pending) >= self._capacity:
            self._dropped += 1
            return False
        self._pending.append(item)
        self._queued += 1
        return True

    def log_tick(self, **fields: Any) -> bool:
        """Queue one /tick record; False if it was dropped (queue full or writer closed).

        Fields not given are written as null. numpy arrays are copied (the caller may reuse
        its buffers); other values must not be mutated afterwards.

        Raises:
            ConfigError: a field that was not declared in ``tick_fields``.
        """
        unknown = fields.keys() - self._fields.keys()
        if unknown:
            raise ConfigError(
                f"telemetry.tick.{sorted(unknown)[0]}",
                f"undeclared field; declared: {list(self._fields)}",
            )
        for name, value in fields.items():
            if isinstance(value, np.ndarray):
                fields[name] = value.copy()
        return self._put((TICK_TOPIC, time.time_ns(), fields))

    def log_event(
        self, kind: str, message: str = "", *, tick: int | None = None, **data: Any
    ) -> bool:
        """Queue one /event record (``data``: JSON-able details); False if dropped."""
        record = {"tick": tick, "kind": kind, "message": message, "data": data}
        return self._put((EVENT_TOPIC, time.time_ns(), record))

    @property
    def stats(self) -> TelemetryStats:
        return TelemetryStats(
            self._queued, self._written, self._dropped, self._errors, self._last_error
        )

    def close(self, *, timeout: float = 5.0) -> TelemetryStats:
        """Write what is queued, finish the file (summary, footer) and stop the thread."""
        if not self._closed:
            self._closed = True
            self._closing.set()
            self._thread.join(timeout)
            if self._thread.is_alive():
                self._fail(TimeoutError(f"writer thread still busy after {timeout} s"))
        return self.stats

    def __enter__(self) -> TelemetryWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self, schema: dict, metadata: dict[str, str]) -> None:
        stream = self._stream
        try:
            writer = Writer(
                stream,
                use_chunking=False,
                compression=CompressionType.NONE,
                enable_data_crcs=True,  # read_log detects a corrupted complete log
            )
            writer.start(profile=PROFILE, library="softarm-workbench")
            if metadata:
                writer.add_metadata("softarm", {str(k): str(v) for k, v in metadata.items()})
            channels = {}
            for topic, sch in ((TICK_TOPIC, schema), (EVENT_TOPIC, EVENT_SCHEMA)):
                sid = writer.register_schema(sch["title"], "jsonschema", json.dumps(sch).encode())
                channels[topic] = writer.register_channel(topic, "json", sid)
            stream.flush()
        except Exception as exc:  # noqa: BLE001 (never let the thread die silently)
            self._fail(exc)
            stream.close()
            return
        sequence, closing = 0, False
        while not closing:
            closing = self._closing.wait(self._interval)
            while self._pending:
                topic, log_time, record = self._pending.popleft()
                try:
                    data = json.dumps(_plain(record), allow_nan=False, separators=(",", ":"))
                    sequence += 1
                    writer.add_message(channels[topic], log_time, data.encode(), log_time, sequence)
                    stream.flush()
                    self._written += 1
                except Exception as exc:  # noqa: BLE001
                    self._fail(exc)
        try:
            writer.finish()
        except Exception as exc:  # noqa: BLE001
            self._fail(exc)
        finally:
            stream.close()

    def _fail(self, exc: BaseException) -> None:
        self._errors += 1
        self._last_error = f"{type(exc).__name__}: {exc}"


@dataclass
class TelemetryLog:
    """A log read back: tick columns, events, the declared fields, and its state.

    ``complete``: the footer was read (and with it the data CRC checked). ``damage``: None
    for a complete log; "truncated"
    when the file ends mid-record (a crash; everything before the cut is here);
    "corrupted after byte N: ..." when a record cannot be decoded with data after it (the
    records before it are here, nothing after it); or "corrupted: data CRC mismatch" when
    every record decoded but the data section's CRC (written at the end) disagrees.
    """

    ticks: dict[str, np.ndarray]
    events: list[dict]
    fields: dict[str, str]
    complete: bool
    metadata: dict[str, str] = field(default_factory=dict)
    damage: str | None = None


def _check_replaceable(path: Path) -> None:
    """Refuse to overwrite a file that is not a telemetry log this workbench wrote."""
    if not (path.exists() or path.is_symlink()):
        return
    try:
        if path.is_file() and not path.is_symlink():
            read_log(path)
            return
    except ConfigError:
        pass
    raise ConfigError(
        str(path), "exists and is not a telemetry log written by deploy: give a new file name"
    )


def _column(kind: str, values: list) -> np.ndarray:
    if kind == "number":
        return np.array([np.nan if v is None else v for v in values], dtype=float)
    if kind == "integer":
        if any(v is None for v in values):
            return np.array([np.nan if v is None else v for v in values], dtype=float)
        return np.array(values, dtype=np.int64)
    if kind == "boolean":
        return np.array([bool(v) for v in values], dtype=bool)
    if kind == "string":
        return np.array(["" if v is None else v for v in values], dtype=object)
    n = int(_ARRAY.fullmatch(kind).group(1))
    rows = [[np.nan] * n if v is None else [np.nan if e is None else e for e in v] for v in values]
    return np.array(rows, dtype=float).reshape(len(values), n)


def read_log(path: str | Path) -> TelemetryLog:
    """Read a telemetry MCAP file sequentially, up to its end, a truncated tail or the
    first corrupted record (see :attr:`TelemetryLog.damage`).

    Raises:
        ConfigError: the file is missing or is not an MCAP telemetry log.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(str(path), "telemetry log not found")
    schemas, topics, rows, events, metadata = {}, {}, [], [], {}
    times: list[int] = []
    complete, damage, good = False, None, 0
    size = path.stat().st_size
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=64 * 2**20)
        try:
            for record in reader.records:
                if isinstance(record, Schema):
                    schemas[record.id] = parse_json(record.data.decode(), "schema")
                elif isinstance(record, Channel):
                    topics[record.id] = (record.topic, record.schema_id)
                elif isinstance(record, Message):
                    msg = parse_json(record.data.decode(), "message")
                    topic = topics[record.channel_id][0]
                    if topic == TICK_TOPIC:
                        rows.append(msg)
                        times.append(record.log_time)
                    elif topic == EVENT_TOPIC:
                        events.append({**msg, "log_time_ns": record.log_time})
                elif isinstance(record, Footer):
                    complete = True
                elif isinstance(record, Metadata):
                    metadata.update(record.metadata)
                good = f.tell()
        except (McapError, struct.error, ValueError, KeyError, TypeError) as exc:
            if not schemas:
                raise ConfigError(str(path), "not a telemetry MCAP log") from None
            if isinstance(exc, EndOfFile | struct.error) and f.tell() >= size:
                damage = "truncated"
            elif isinstance(exc, CRCValidationError):
                damage = "corrupted: data CRC mismatch (a record read holds the damage)"
            else:
                damage = f"corrupted after byte {good}: {type(exc).__name__}"
        if complete:  # footer read, data CRC checked: only the closing magic may be cut
            damage = None
        elif damage is None:
            damage = "truncated"
    tick_schema_ = next(
        (s for s in schemas.values() if isinstance(s, dict) and s.get("title") == "softarm.Tick"),
        None,
    )
    if tick_schema_ is None:
        raise ConfigError(str(path), "no /tick channel in this log")
    try:
        fields = {k: _kind_from_schema(p) for k, p in tick_schema_["properties"].items()}
        ticks = {name: _column(kind, [r.get(name) for r in rows]) for name, kind in fields.items()}
        ticks["log_time_ns"] = np.array(times, dtype=np.int64)
    except (AttributeError, KeyError, TypeError, ValueError, OverflowError) as exc:
        raise ConfigError(str(path), f"damaged /tick schema or messages: {exc}") from None
    return TelemetryLog(ticks, events, fields, complete, metadata, damage)


def read_ticks(path: str | Path) -> dict[str, np.ndarray]:
    """The /tick messages as numpy columns (``number[N]`` fields are (n, N) arrays; null is
    NaN, or "" for strings) plus ``log_time_ns``."""
    return read_log(path).ticks


_PLOTS = (
    ("pressure [bar]", ("p_src", "p_a", "p_b", "p_a_des", "p_b_des"), 1.0 / BAR),
    ("angle [deg]", ("alpha", "beta"), DEG_PER_RAD),
    ("duty", ("duties",), 1.0),
    ("timing [us]", ("lateness_us", "compute_us"), 1.0),
)


def _flat_columns(ticks: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """(n, N) columns split into ``name_0 .. name_{N-1}`` (for Parquet)."""
    flat = {}
    for name, col in ticks.items():
        if col.ndim == 2:
            flat.update({f"{name}_{i}": col[:, i] for i in range(col.shape[1])})
        else:
            flat[name] = col
    return flat


def summarize(log: TelemetryLog) -> dict[str, Any]:
    """Numbers describing a log: tick count and gaps, duration, events, field ranges."""
    ticks = log.ticks
    n = len(ticks["log_time_ns"])
    summary: dict[str, Any] = {
        "ticks": n,
        "complete": log.complete,
        "damage": log.damage,
        "events": len(log.events),
    }
    if n:
        summary["duration_s"] = float(ticks["log_time_ns"][-1] - ticks["log_time_ns"][0]) / 1e9
    if "tick" in ticks and n:
        index = np.asarray(ticks["tick"], dtype=float)
        summary["first_tick"], summary["last_tick"] = int(index[0]), int(index[-1])
        summary["missing_ticks"] = int(index[-1] - index[0] + 1 - n)
    if "mode" in ticks and n:
        modes, counts = np.unique(ticks["mode"].astype(str), return_counts=True)
        summary["modes"] = {str(m): int(c) for m, c in zip(modes, counts, strict=True)}
    kinds: dict[str, int] = {}
    for event in log.events:
        kinds[event["kind"]] = kinds.get(event["kind"], 0) + 1
    summary["event_kinds"] = kinds
    ranges = {}
    for name, kind in log.fields.items():
        col = ticks[name]
        if kind.startswith("number") and n and np.isfinite(col).any():
            ranges[name] = [float(np.nanmin(col)), float(np.nanmax(col))]
    summary["ranges"] = ranges
    return summary


def _plot(log: TelemetryLog, path: Path) -> None:
    """The main channels over time, one panel per quantity, into a PNG (Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ticks = log.ticks
    stamps = ticks["log_time_ns"]
    if "t" in ticks and np.isfinite(ticks["t"]).all():
        t = ticks["t"]
    else:
        t = (stamps - (stamps[0] if len(stamps) else 0)) / 1e9
    panels = []
    for label, names, scale in _PLOTS:
        lines = [(n, ticks[n]) for n in names if n in ticks and np.isfinite(ticks[n]).any()]
        panels += [(label, lines, scale)] if lines else []
    fig, axes = plt.subplots(
        max(len(panels), 1), 1, sharex=True, figsize=(9, 2.4 * len(panels) + 1)
    )
    for ax, (label, lines, scale) in zip(np.atleast_1d(axes), panels, strict=False):
        for name, col in lines:
            ax.plot(
                t,
                col * scale,
                lw=0.8,
                label=[f"{name}_{i}" for i in range(col.shape[1])] if col.ndim == 2 else name,
            )
        ax.set_ylabel(label)
        ax.legend(loc="upper right", fontsize=7, ncol=4)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    fig.suptitle(path.stem)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def inspect(path: str | Path, out_dir: str | Path) -> dict[str, Any]:
    """Export ``ticks.parquet``, ``events.parquet`` and ``telemetry.png`` (pressures,
    angles, duties, timing; only where matplotlib is installed) of a log into ``out_dir``.

    Returns:
        The summary (see :func:`summarize`) with the written file names (relative to
        ``out_dir``) under ``files``.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    log = read_log(path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {"ticks": "ticks.parquet", "events": "events.parquet", "plot": "telemetry.png"}
    files = {k: out / v for k, v in files.items()}
    columns = {
        k: (v.astype(str) if v.dtype == object else v) for k, v in _flat_columns(log.ticks).items()
    }
    pq.write_table(pa.table(columns), files["ticks"])
    event_schema = pa.schema(
        [
            ("log_time_ns", pa.int64()),
            ("tick", pa.int64()),
            ("kind", pa.string()),
            ("message", pa.string()),
            ("data", pa.string()),
        ]
    )
    events = {
        "log_time_ns": [e["log_time_ns"] for e in log.events],
        "tick": [e.get("tick") for e in log.events],
        "kind": [e["kind"] for e in log.events],
        "message": [e.get("message", "") for e in log.events],
        "data": [json.dumps(e.get("data", {})) for e in log.events],
    }
    pq.write_table(pa.table(events, schema=event_schema), files["events"])
    summary = summarize(log)
    if importlib.util.find_spec("matplotlib") is None:  # the runtime install has no plots
        del files["plot"]
        summary["plot_skipped"] = "matplotlib is not installed (pip install '.[plots]')"
    else:
        _plot(log, files["plot"])
    summary["files"] = {k: v.name for k, v in files.items()}
    return summary


def summary_text(path: str | Path, summary: Mapping[str, Any]) -> str:
    """The human-readable form of an :func:`inspect` summary."""
    state = summary["damage"] or "complete"
    if state == "truncated":
        state = "truncated (read up to the last complete message)"
    lines = [f"{path}: {summary['ticks']} ticks, {summary['events']} events, {state}"]
    if "missing_ticks" in summary:
        first, last = summary["first_tick"], summary["last_tick"]
        lines.append(f"  ticks {first}..{last}, missing {summary['missing_ticks']}")
    lines += [
        f"  {name:12s} {lo:14.6g} .. {hi:14.6g}" for name, (lo, hi) in summary["ranges"].items()
    ]
    lines += [f"  event {kind}: {count}" for kind, count in summary["event_kinds"].items()]
    return "\n".join(lines)
