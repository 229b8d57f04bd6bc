"""Binary protocol between the runtime (host) and a valve/sensor bridge (device), version 1.

The normative specification is ``docs/protocol.md``; this module implements it. Every frame
is one UDP datagram, little-endian, fixed length per type, authenticated with a truncated
HMAC-SHA256 tag over all preceding bytes.

Common header (24 bytes)::

    off  size  type   field
    0    4     4s     magic  b"SAPB"
    4    1     u8     version  (1)
    5    1     u8     type  (1 = command, 2 = sensor)
    6    2     u16    reserved, 0
    8    8     u64    sequence  (strictly increasing per sender, >= 1)
    16   8     u64    time_ns  (sender's monotonic clock [ns])

Command frame (host -> device, 80 bytes)::

    24   32    4xf64  duty of valves 1..4 (1 src->A, 2 A->amb, 3 src->B, 4 B->amb), [0, 1]
    56   4     u32    flags: exactly one of ARM (bit 0), VENT (bit 1), CLOSED (bit 2)
    60   4     u32    reserved, 0
    64   16    bytes  tag = HMAC-SHA256(key, bytes 0..63)[:16]

Sensor frame (device -> host, 104 bytes)::

    24   8     f64    p_src  [Pa, absolute]
    32   8     f64    p_a  [Pa, absolute]
    40   8     f64    p_b  [Pa, absolute]
    48   8     f64    temperature  [K]
    56   8     f64    alpha  arm angle [rad]
    64   8     f64    beta  pendulum angle from upright [rad]
    72   8     u64    ack_sequence: sequence of the last command the device accepted, 0 = none
    80   4     u32    status bits (:class:`DeviceStatus`)
    84   4     u32    reserved, 0
    88   16    bytes  tag = HMAC-SHA256(key, bytes 0..87)[:16]

Decoding never raises on any input bytes: it returns the frame or a :class:`Reject` reason.
Checks run in the order length, magic, version, type, tag (constant-time), reserved fields,
flags/status, finiteness, duty range; content is only looked at once the tag is verified,
so a content rejection (e.g. ``NON_FINITE``) always comes from a holder of the key.
"""

from __future__ import annotations

import enum
import hmac
import math
import os
import re
import secrets
import stat
import struct
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from runtime.errors import ConfigError, WorkbenchError

MAGIC = b"SAPB"
VERSION = 1
TAG_BYTES = 16
MIN_KEY_BYTES = 16
KEY_BYTES = 32
U64_MAX = 2**64 - 1

_HEADER = struct.Struct("<4sBBHQQ")
_COMMAND_BODY = struct.Struct("<4dII")
_SENSOR_BODY = struct.Struct("<6dQII")
COMMAND_LENGTH = _HEADER.size + _COMMAND_BODY.size + TAG_BYTES
SENSOR_LENGTH = _HEADER.size + _SENSOR_BODY.size + TAG_BYTES


class FrameType(enum.IntEnum):
    """Value of the header's type byte."""

    COMMAND = 1
    SENSOR = 2


class CommandFlags(enum.IntFlag):
    """Mode requested by the host; a valid command sets exactly one bit.

    ARM: apply the duties. VENT: the device runs its vent sequence (exhausts held open while
    the bladder is above ambient, then all closed). CLOSED: all valves closed. VENT and CLOSED
    also clear the device's watchdog latch (see :class:`DeviceStatus`).
    """

    ARM = 1
    VENT = 2
    CLOSED = 4


class DeviceStatus(enum.IntFlag):
    """Status bits of a sensor frame.

    LINK_OK: a valid command arrived within the inlet timeout (40 ms).
    WD_INLETS_CLOSED: watchdog stage 1, inlet valves 1 and 3 forced closed.
    WD_VENT: watchdog stage 2, vent sequence.
    VENT_ACTIVE: an exhaust valve is held open by a vent sequence (watchdog or VENT command).
    ARMED: the device applies the host's duties.
    LATCHED: the watchdog tripped since the last VENT/CLOSED command; ARM is refused.
    EMULATED: the frame comes from the plant emulator, not hardware.
    FAULT_INJECTED: the emulator has an injected fault active.
    """

    LINK_OK = 1 << 0
    WD_INLETS_CLOSED = 1 << 1
    WD_VENT = 1 << 2
    VENT_ACTIVE = 1 << 3
    ARMED = 1 << 4
    LATCHED = 1 << 5
    EMULATED = 1 << 6
    FAULT_INJECTED = 1 << 7


_MODE_FLAGS = (CommandFlags.ARM, CommandFlags.VENT, CommandFlags.CLOSED)
_STATUS_MASK = int(
    DeviceStatus.LINK_OK
    | DeviceStatus.WD_INLETS_CLOSED
    | DeviceStatus.WD_VENT
    | DeviceStatus.VENT_ACTIVE
    | DeviceStatus.ARMED
    | DeviceStatus.LATCHED
    | DeviceStatus.EMULATED
    | DeviceStatus.FAULT_INJECTED
)


class Reject(enum.Enum):
    """Why a datagram was dropped (the value is the counter name)."""

    LENGTH = "length"
    MAGIC = "magic"
    VERSION = "version"
    TYPE = "type"
    TAG = "tag"
    RESERVED = "reserved"
    FLAGS = "flags"
    NON_FINITE = "non_finite"
    DUTY_RANGE = "duty_range"
    STALE_SEQUENCE = "stale_sequence"
    FOREIGN_PEER = "foreign_peer"


CONTENT_REJECTS = frozenset({Reject.RESERVED, Reject.FLAGS, Reject.NON_FINITE, Reject.DUTY_RANGE})
"""Reasons found after the tag verified: the sender holds the key, the content is bad."""


class FrameError(WorkbenchError, ValueError):
    """A frame could not be encoded: the caller passed values the protocol cannot carry."""


@dataclass(frozen=True, slots=True)
class CommandFrame:
    """A decoded command. duties: valves 1..4 in [0, 1]; time_ns: host monotonic clock."""

    sequence: int
    time_ns: int
    duties: tuple[float, float, float, float]
    flags: CommandFlags


@dataclass(frozen=True, slots=True)
class SensorFrame:
    """A decoded sensor frame: absolute pressures [Pa], temperature [K], angles [rad]."""

    sequence: int
    time_ns: int
    p_src: float
    p_a: float
    p_b: float
    temperature: float
    alpha: float
    beta: float
    ack_sequence: int
    status: DeviceStatus


class AuthKey:
    """The shared HMAC key. Its bytes never appear in repr, str, pickles or error messages.

    Args:
        secret: at least 16 bytes (32 recommended, as written by :func:`write_key_file`).
        source: where it came from, e.g. ``"file /etc/sapb.key"`` (shown in repr).
    """

    __slots__ = ("_secret", "_source")

    def __init__(self, secret: bytes, *, source: str):
        if not isinstance(secret, bytes) or len(secret) < MIN_KEY_BYTES:
            raise ConfigError(source, f"key must be at least {MIN_KEY_BYTES} bytes")
        self._secret = secret
        self._source = source

    @property
    def source(self) -> str:
        return self._source

    def hmac(self) -> hmac.HMAC:
        """A fresh HMAC-SHA256 object keyed with the secret (copy it per message)."""
        return hmac.new(self._secret, digestmod="sha256")

    def __repr__(self) -> str:
        return f"AuthKey(source={self._source!r}, secret=<redacted>)"

    __str__ = __repr__

    def __reduce__(self):
        raise TypeError("AuthKey cannot be pickled (it would copy the secret)")


_HEX_KEY = re.compile(r"(?:[0-9a-fA-F]{2})+")


def _key_from_hex(text: str, source: str) -> AuthKey:
    """The key of a key file or variable: hexadecimal digits only (two per byte, either case),
    optionally followed by one line ending (``\n`` or ``\r\n``); nothing else."""
    body = text.removesuffix("\n").removesuffix("\r") if text.endswith("\n") else text
    if not _HEX_KEY.fullmatch(body):
        raise ConfigError(
            source,
            "key is not hexadecimal text (an even number of digits 0-9a-f, one optional "
            "trailing newline, nothing else)",
        )
    return AuthKey(bytes.fromhex(body), source=source)


def load_key(*, key_file: str | Path | None = None, key_env: str | None = None) -> AuthKey:
    """Read the key (hexadecimal text) from a file or an environment variable; exactly one.

    The file must be a regular file not readable or writable by group or others (mode 0600),
    like an ssh private key.

    Raises:
        ConfigError: naming the file or variable (never the key) when missing, too loose in
            permissions, not hexadecimal or shorter than 16 bytes.
    """
    if (key_file is None) == (key_env is None):
        raise ConfigError("key", "give exactly one of a key file or a key environment variable")
    if key_env is not None:
        source = f"environment variable {key_env}"
        text = os.environ.get(key_env)
        if text is None:
            raise ConfigError(source, "is not set")
        return _key_from_hex(text, source)
    path = Path(key_file)
    source = f"key file {path}"
    try:
        info = path.stat()
    except OSError as exc:
        raise ConfigError(source, f"cannot be read ({exc.strerror})") from None
    if not stat.S_ISREG(info.st_mode):
        raise ConfigError(source, "is not a regular file")
    if info.st_mode & 0o077:
        mode = stat.S_IMODE(info.st_mode)
        raise ConfigError(source, f"mode {mode:04o} lets group/others access it; chmod 600 it")
    return _key_from_hex(path.read_text(encoding="ascii", errors="replace"), source)


def write_key_file(path: str | Path) -> Path:
    """Create ``path`` (mode 0600, must not exist) holding a fresh random 32-byte key as hex."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise ConfigError(f"key file {path}", "already exists; refusing to overwrite") from None
    with os.fdopen(fd, "w", encoding="ascii") as out:
        out.write(secrets.token_bytes(KEY_BYTES).hex() + "\n")
    return path


def initial_sequence() -> int:
    """First sequence number of a sender: the wall clock in ns.

    A restarted sender thus continues above the numbers of its previous run, which a
    receiver's :class:`ReplayGuard` still remembers (unless the wall clock stepped back).
    """
    return time.time_ns()


def _check_u64(name: str, value: int, *, lo: int = 0) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= U64_MAX:
        raise FrameError(f"{name} must be an integer in [{lo}, 2**64 - 1], got {value!r}")


class Codec:
    """Encodes and decodes frames with one key. Holds no per-stream state (see Receiver)."""

    __slots__ = ("_mac",)

    def __init__(self, key: AuthKey):
        self._mac = key.hmac()

    def __repr__(self) -> str:
        return "Codec(<keyed>)"

    def _tag(self, body: bytes) -> bytes:
        mac = self._mac.copy()
        mac.update(body)
        return mac.digest()[:TAG_BYTES]

    def seal(self, body: bytes) -> bytes:
        """``body`` followed by its tag: a frame signed as is, without any content check
        (fault injection and tests: a key holder sending what the encoders refuse)."""
        return bytes(body) + self._tag(bytes(body))

    def encode_command(self, *, sequence: int, time_ns: int, duties, flags: CommandFlags) -> bytes:
        """An 80-byte command frame.

        Raises:
            FrameError: duties not four finite values in [0, 1], flags not exactly one mode
                bit, or sequence/time outside u64 (sequence >= 1).
        """
        _check_u64("sequence", sequence, lo=1)
        _check_u64("time_ns", time_ns)
        values = tuple(float(d) for d in duties)
        if len(values) != 4 or not all(0.0 <= d <= 1.0 for d in values):
            raise FrameError(f"duties must be four finite values in [0, 1], got {values!r}")
        if flags not in _MODE_FLAGS:
            raise FrameError(f"flags must be exactly one of ARM, VENT, CLOSED, got {flags!r}")
        head = _HEADER.pack(MAGIC, VERSION, FrameType.COMMAND, 0, sequence, time_ns)
        body = head + _COMMAND_BODY.pack(*values, int(flags), 0)
        return body + self._tag(body)

    def encode_sensor(
        self,
        *,
        sequence: int,
        time_ns: int,
        p_src: float,
        p_a: float,
        p_b: float,
        temperature: float,
        alpha: float,
        beta: float,
        ack_sequence: int,
        status: DeviceStatus,
    ) -> bytes:
        """A 104-byte sensor frame. Values are not checked (a device reports what it
        measures; the receiver rejects non-finite ones).

        Raises:
            FrameError: sequence/time/ack outside u64 or unknown status bits.
        """
        _check_u64("sequence", sequence, lo=1)
        _check_u64("time_ns", time_ns)
        _check_u64("ack_sequence", ack_sequence)
        if int(status) & ~_STATUS_MASK:
            raise FrameError(f"status has undefined bits: {int(status):#x}")
        head = _HEADER.pack(MAGIC, VERSION, FrameType.SENSOR, 0, sequence, time_ns)
        values = (p_src, p_a, p_b, temperature, alpha, beta)
        body = head + _SENSOR_BODY.pack(*values, ack_sequence, int(status), 0)
        return body + self._tag(body)

    def _open(self, data: bytes, frame_type: FrameType, length: int) -> tuple | Reject:
        """Header checks and tag verification; returns the header fields or a reason."""
        if len(data) != length:
            return Reject.LENGTH
        magic, version, ftype, reserved, sequence, time_ns = _HEADER.unpack_from(data)
        if magic != MAGIC:
            return Reject.MAGIC
        if version != VERSION:
            return Reject.VERSION
        if ftype != frame_type:
            return Reject.TYPE
        if not hmac.compare_digest(self._tag(data[:-TAG_BYTES]), data[-TAG_BYTES:]):
            return Reject.TAG
        if reserved != 0 or sequence == 0:
            return Reject.RESERVED
        return sequence, time_ns

    def decode_command(self, data: bytes) -> CommandFrame | Reject:
        """Parse an authenticated command frame, or say why not (never raises)."""
        head = self._open(data, FrameType.COMMAND, COMMAND_LENGTH)
        if isinstance(head, Reject):
            return head
        *duties, flags, reserved = _COMMAND_BODY.unpack_from(data, _HEADER.size)
        if reserved != 0:
            return Reject.RESERVED
        if flags not in _MODE_FLAGS:
            return Reject.FLAGS
        if not all(math.isfinite(d) for d in duties):
            return Reject.NON_FINITE
        if not all(0.0 <= d <= 1.0 for d in duties):
            return Reject.DUTY_RANGE
        return CommandFrame(head[0], head[1], tuple(duties), CommandFlags(flags))

    def decode_sensor(self, data: bytes) -> SensorFrame | Reject:
        """Parse an authenticated sensor frame, or say why not (never raises)."""
        head = self._open(data, FrameType.SENSOR, SENSOR_LENGTH)
        if isinstance(head, Reject):
            return head
        *values, ack, status, reserved = _SENSOR_BODY.unpack_from(data, _HEADER.size)
        if reserved != 0:
            return Reject.RESERVED
        if status & ~_STATUS_MASK:
            return Reject.FLAGS
        if not all(math.isfinite(v) for v in values):
            return Reject.NON_FINITE
        return SensorFrame(head[0], head[1], *values, ack, DeviceStatus(status))


class ReplayGuard:
    """Accepts only strictly increasing sequence numbers; replays and stale frames are counted.

    Feed it authenticated frames only (an unauthenticated number must not move the window).
    """

    __slots__ = ("last", "dropped")

    def __init__(self):
        self.last = 0
        self.dropped = 0

    def accept(self, sequence: int) -> bool:
        if sequence <= self.last:
            self.dropped += 1
            return False
        self.last = sequence
        return True


class Receiver:
    """One direction of a link: decode, authenticate, drop replays, count reasons.

    Args:
        codec: the keyed codec.
        frame_type: which frames this receiver accepts (COMMAND on a device, SENSOR on a host).
    """

    def __init__(self, codec: Codec, *, frame_type: FrameType):
        self._decode = (
            codec.decode_command if frame_type is FrameType.COMMAND else codec.decode_sensor
        )
        self.guard = ReplayGuard()
        self.rejected: Counter[Reject] = Counter()
        self.accepted = 0

    def __repr__(self) -> str:
        return f"Receiver(accepted={self.accepted}, rejected={self.counts()})"

    def receive(self, data: bytes) -> CommandFrame | SensorFrame | Reject:
        """The frame, or the reason it was dropped (also counted). Never raises."""
        result = self._decode(data)
        if isinstance(result, Reject):
            self.rejected[result] += 1
            return result
        if not self.guard.accept(result.sequence):
            self.rejected[Reject.STALE_SEQUENCE] += 1
            return Reject.STALE_SEQUENCE
        self.accepted += 1
        return result

    def count(self, reason: Reject) -> None:
        """Count a drop decided outside the codec (e.g. a datagram from a foreign peer)."""
        self.rejected[reason] += 1

    def counts(self) -> dict[str, int]:
        """Rejections by reason name (only the reasons seen)."""
        return {reason.value: n for reason, n in self.rejected.items()}

    def all_counts(self) -> dict[str, int]:
        """Rejections by reason name, every reason of :class:`Reject` (zeros included)."""
        return {reason.value: self.rejected[reason] for reason in Reject}
