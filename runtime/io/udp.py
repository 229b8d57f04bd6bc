"""Host side of the UDP bridge: send commands, poll sensor frames, never block.

The socket is non-blocking and bound to 127.0.0.1 unless told otherwise; the peer address is
fixed at construction and datagrams from any other address are dropped (and counted) before
they are authenticated. Frames follow :mod:`runtime.io.protocol` (``docs/protocol.md``).
"""

from __future__ import annotations

import errno
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from runtime.errors import ConfigError
from runtime.io.protocol import (
    CONTENT_REJECTS,
    AuthKey,
    Codec,
    CommandFlags,
    FrameType,
    Receiver,
    Reject,
    SensorFrame,
    initial_sequence,
)

MAX_DATAGRAM = 2048
"""Receive buffer per datagram [bytes]; anything longer than a frame is rejected by length."""


def bind_udp(host: str, port: int) -> socket.socket:
    """A non-blocking UDP socket bound to ``(host, port)``; port 0 picks a free one.

    Raises:
        ConfigError: naming the port when it is out of range, in use, or the address
            cannot be bound.
    """
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ConfigError("port", f"must be an integer in 0..65535, got {port!r}")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise ConfigError("port", f"UDP port {port} on {host} is already in use") from None
        raise ConfigError("port", f"cannot bind UDP {host}:{port} ({exc.strerror})") from None
    sock.setblocking(False)
    return sock


def resolve_peer(host: str, port: int) -> tuple[str, int]:
    """The ``(ipv4, port)`` pair that received datagrams' source addresses are compared with.

    Raises:
        ConfigError: the port is out of range or the host name does not resolve.
    """
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ConfigError("peer_port", f"must be an integer in 1..65535, got {port!r}")
    try:
        return socket.gethostbyname(host), port
    except OSError as exc:
        raise ConfigError("peer_host", f"cannot resolve {host!r} ({exc})") from None


@dataclass(frozen=True)
class SensorPoll:
    """Result of one poll: the newest valid frame (None if none arrived), how many
    authenticated frames were dropped for their content (reserved fields, undefined status
    bits, non-finite values: a device fault, see docs/protocol.md) and the reasons of every
    datagram dropped in this poll, in arrival order (content reasons included)."""

    frame: SensorFrame | None
    invalid: int
    rejected: tuple[Reject, ...] = ()


@dataclass(frozen=True)
class BridgeCounters:
    """Snapshot of a bridge's counters since it was opened."""

    sent: int
    send_errors: int
    received: int
    receive_errors: int
    accepted: int
    rejected: dict[str, int]  # every reason of runtime.io.protocol.Reject, zeros included


class UdpBridge:
    """Host endpoint of the bridge.

    Args:
        key: shared HMAC key.
        peer_port: the device's UDP port; peer_host: its address.
        port: local port (0: any free one, see :attr:`local_port`); host: local address.
        max_per_poll: datagrams drained per poll at most (bounds the time a flood can take).
        clock: monotonic clock [ns] stamped into commands.

    Raises:
        ConfigError: the local port is in use or the peer port is out of range.
    """

    def __init__(
        self,
        *,
        key: AuthKey,
        peer_port: int,
        port: int = 0,
        host: str = "127.0.0.1",
        peer_host: str = "127.0.0.1",
        max_per_poll: int = 64,
        clock: Callable[[], int] = time.monotonic_ns,
    ):
        self._codec = Codec(key)
        self._receiver = Receiver(self._codec, frame_type=FrameType.SENSOR)
        self._peer = resolve_peer(peer_host, peer_port)
        self._sock = bind_udp(host, port)
        self._max_per_poll = max_per_poll
        self._clock = clock
        self._sequence = initial_sequence()
        self._sent = 0
        self._send_errors = 0
        self._received = 0
        self._receive_errors = 0

    def __repr__(self) -> str:
        return f"UdpBridge(local_port={self.local_port}, peer={self._peer[0]}:{self._peer[1]})"

    @property
    def local_port(self) -> int:
        return self._sock.getsockname()[1]

    @property
    def local_address(self) -> str:
        """``host:port`` this end is bound to (where the device must send)."""
        host, port = self._sock.getsockname()[:2]
        return f"{host}:{port}"

    @property
    def peer_address(self) -> str:
        return f"{self._peer[0]}:{self._peer[1]}"

    @property
    def last_sequence(self) -> int:
        """Sequence number of the last command sent (the initial value before the first)."""
        return self._sequence

    def send_command(self, duties: Sequence[float], flags: CommandFlags) -> int:
        """Send one command frame; returns its sequence number.

        A failed send (e.g. no route) is counted in ``send_errors`` and not raised: the
        device's watchdog handles a link that stops carrying commands.

        Raises:
            FrameError: duties not four finite values in [0, 1] or flags not one mode bit
                (a bug in the caller: the supervisor's duties always qualify).
        """
        self._sequence += 1
        frame = self._codec.encode_command(
            sequence=self._sequence, time_ns=self._clock(), duties=duties, flags=flags
        )
        try:
            self._sock.sendto(frame, self._peer)
        except OSError:
            self._send_errors += 1
        else:
            self._sent += 1
        return self._sequence

    def poll(self) -> SensorPoll:
        """Drain pending datagrams; the newest valid sensor frame, or None if none arrived."""
        newest, invalid, rejected = None, 0, []
        for _ in range(self._max_per_poll):
            try:
                data, addr = self._sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._receive_errors += 1
                continue
            self._received += 1
            if addr != self._peer:
                self._receiver.count(Reject.FOREIGN_PEER)
                rejected.append(Reject.FOREIGN_PEER)
                continue
            result = self._receiver.receive(data)
            if isinstance(result, Reject):
                invalid += result in CONTENT_REJECTS
                rejected.append(result)
            else:
                newest = result
        return SensorPoll(newest, invalid, tuple(rejected))

    def poll_sensors(self) -> SensorFrame | None:
        """The newest valid sensor frame since the last poll, or None."""
        return self.poll().frame

    @property
    def counters(self) -> BridgeCounters:
        return BridgeCounters(
            sent=self._sent,
            send_errors=self._send_errors,
            received=self._received,
            receive_errors=self._receive_errors,
            accepted=self._receiver.accepted,
            rejected=self._receiver.all_counts(),
        )

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> UdpBridge:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
