"""Bridge protocol (runtime.io.protocol) and the host-side UDP bridge (runtime.io.udp)."""

import hashlib
import hmac
import logging
import math
import pickle
import random
import socket
import struct
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.errors import ConfigError
from runtime.io.protocol import (
    COMMAND_LENGTH,
    CONTENT_REJECTS,
    MAGIC,
    SENSOR_LENGTH,
    TAG_BYTES,
    VERSION,
    AuthKey,
    Codec,
    CommandFlags,
    CommandFrame,
    DeviceStatus,
    FrameError,
    FrameType,
    Receiver,
    Reject,
    ReplayGuard,
    SensorFrame,
    load_key,
    write_key_file,
)
from runtime.io.udp import UdpBridge

ROOT = Path(__file__).resolve().parents[1]
SECRET = bytes(range(1, 33))
KEY = AuthKey(SECRET, source="test")
CODEC = Codec(KEY)
SENSOR_VALUES = dict(
    p_src=401325.0, p_a=150000.0, p_b=120000.5, temperature=293.2, alpha=0.1, beta=-0.02
)


def command(seq, duties=(0.5, 0.0, 0.25, 1.0), flags=CommandFlags.ARM, codec=CODEC):
    return codec.encode_command(sequence=seq, time_ns=123, duties=duties, flags=flags)


def sensor(seq, codec=CODEC, status=DeviceStatus.LINK_OK | DeviceStatus.ARMED, **values):
    fields = {**SENSOR_VALUES, **values}
    return codec.encode_sensor(sequence=seq, time_ns=456, ack_sequence=7, status=status, **fields)


def resign(body: bytes, codec=CODEC) -> bytes:
    """Replace the tag of a frame with a valid one (what a key holder could send)."""
    return body[:-TAG_BYTES] + codec._tag(body[:-TAG_BYTES])


# --- layout and round trip -------------------------------------------------------------


def test_frame_lengths_match_the_documented_layout():
    assert (COMMAND_LENGTH, SENSOR_LENGTH) == (80, 104)
    frame = command(1)
    assert frame[:4] == MAGIC == b"SAPB"
    assert frame[4] == VERSION and frame[5] == FrameType.COMMAND
    assert struct.unpack_from("<Q", frame, 8)[0] == 1
    assert struct.unpack_from("<4d", frame, 24) == (0.5, 0.0, 0.25, 1.0)
    assert struct.unpack_from("<I", frame, 56)[0] == CommandFlags.ARM


def test_known_answer_vector_of_the_spec():
    """docs/protocol.md's vector, with the tag checked by hashlib's HMAC as the oracle."""
    frame = CODEC.encode_command(
        sequence=1, time_ns=1_000_000_000, duties=(0.5, 0.0, 0.25, 0.0), flags=CommandFlags.ARM
    )
    spec = (ROOT / "docs" / "protocol.md").read_text()
    block = spec.split("Known-answer vector")[1].split("```")[1]
    assert frame.hex() == "".join(block.split())
    oracle = hmac.new(bytes(range(1, 33)), frame[:64], hashlib.sha256).digest()[:16]
    assert frame[64:] == oracle


def test_round_trip_command_and_sensor():
    assert CODEC.decode_command(command(42)) == CommandFrame(
        42, 123, (0.5, 0.0, 0.25, 1.0), CommandFlags.ARM
    )
    decoded = CODEC.decode_sensor(sensor(9))
    assert isinstance(decoded, SensorFrame)
    assert decoded.p_b == 120000.5 and decoded.ack_sequence == 7 and decoded.sequence == 9
    assert decoded.status == DeviceStatus.LINK_OK | DeviceStatus.ARMED


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(duties=(0.5, 0.0, 0.0)),
        dict(duties=(1.5, 0.0, 0.0, 0.0)),
        dict(duties=(math.nan, 0.0, 0.0, 0.0)),
        dict(duties=(-0.1, 0.0, 0.0, 0.0)),
        dict(flags=CommandFlags.ARM | CommandFlags.VENT),
        dict(flags=CommandFlags(0)),
        dict(sequence=0),
        dict(sequence=2**64),
    ],
)
def test_encoder_refuses_what_the_protocol_cannot_carry(kwargs):
    args = dict(sequence=1, time_ns=0, duties=(0.0,) * 4, flags=CommandFlags.CLOSED) | kwargs
    with pytest.raises(FrameError):
        CODEC.encode_command(**args)


# --- rejection reasons -----------------------------------------------------------------


def _patch(frame: bytes, offset: int, fmt: str, value) -> bytes:
    data = bytearray(frame)
    struct.pack_into(fmt, data, offset, value)
    return resign(bytes(data))


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda f: f[:-1], Reject.LENGTH),
        (lambda f: f + b"\0", Reject.LENGTH),
        (lambda f: b"XXXX" + f[4:], Reject.MAGIC),
        (lambda f: _patch(f, 4, "<B", 2), Reject.VERSION),
        (lambda f: _patch(f, 5, "<B", FrameType.SENSOR), Reject.TYPE),
        (lambda f: f[:-1] + bytes([f[-1] ^ 1]), Reject.TAG),
        (lambda f: _patch(f, 6, "<H", 1), Reject.RESERVED),
        (lambda f: _patch(f, 8, "<Q", 0), Reject.RESERVED),
        (lambda f: _patch(f, 60, "<I", 1), Reject.RESERVED),
        (lambda f: _patch(f, 56, "<I", 3), Reject.FLAGS),
        (lambda f: _patch(f, 56, "<I", 8), Reject.FLAGS),
        (lambda f: _patch(f, 56, "<I", 0), Reject.FLAGS),
        (lambda f: _patch(f, 24, "<d", math.nan), Reject.NON_FINITE),
        (lambda f: _patch(f, 48, "<d", math.inf), Reject.NON_FINITE),
        (lambda f: _patch(f, 32, "<d", 1.0000001), Reject.DUTY_RANGE),
        (lambda f: _patch(f, 40, "<d", -1e-300), Reject.DUTY_RANGE),
    ],
)
def test_command_rejection_reasons(mutate, reason):
    assert CODEC.decode_command(mutate(command(5))) is reason


@pytest.mark.parametrize("offset", [24, 32, 40, 48, 56, 64])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_sensor_frames_with_non_finite_values_are_rejected(offset, value):
    assert CODEC.decode_sensor(_patch(sensor(3), offset, "<d", value)) is Reject.NON_FINITE


def test_sensor_frame_with_undefined_status_bits_is_rejected():
    assert CODEC.decode_sensor(_patch(sensor(3), 80, "<I", 1 << 12)) is Reject.FLAGS
    with pytest.raises(FrameError):
        sensor(3, status=DeviceStatus(1 << 12))


def test_a_frame_of_the_other_direction_is_rejected():
    assert CODEC.decode_command(sensor(1)) is Reject.LENGTH
    assert CODEC.decode_sensor(command(1)) is Reject.LENGTH


# --- authentication and replay -----------------------------------------------------------


def test_forged_frames_none_of_10000_accepted():
    rng = random.Random(1)
    receiver = Receiver(CODEC, frame_type=FrameType.COMMAND)
    wrong = Codec(AuthKey(bytes(rng.getrandbits(8) for _ in range(32)), source="attacker"))
    for seq in range(1, 5001):  # well-formed frames signed with another key
        assert receiver.receive(command(seq, codec=wrong)) is Reject.TAG
    genuine = command(10**6)
    for _ in range(5000):  # genuine frame with one bit flipped anywhere
        bit = rng.randrange(8 * len(genuine))
        forged = bytearray(genuine)
        forged[bit // 8] ^= 1 << (bit % 8)
        assert isinstance(receiver.receive(bytes(forged)), Reject)
    assert receiver.accepted == 0
    assert sum(receiver.rejected.values()) == 10000
    assert receiver.rejected[Reject.TAG] >= 9000  # header flips give magic/version/type
    assert receiver.guard.last == 0  # no forged number moved the replay window


def test_replayed_frames_none_of_10000_accepted():
    receiver = Receiver(CODEC, frame_type=FrameType.SENSOR)
    frames = [sensor(seq) for seq in range(1000, 11000)]
    assert all(isinstance(receiver.receive(f), SensorFrame) for f in frames)
    rng = random.Random(2)
    replays = [rng.choice(frames) for _ in range(10000)]
    assert all(receiver.receive(f) is Reject.STALE_SEQUENCE for f in replays)
    assert receiver.accepted == 10000
    assert receiver.rejected[Reject.STALE_SEQUENCE] == 10000 == receiver.guard.dropped


def test_replay_guard_accepts_only_strictly_increasing_numbers():
    guard = ReplayGuard()
    assert [guard.accept(s) for s in (5, 5, 4, 6, 100, 99, 101)] == [
        True, False, False, True, True, False, True,
    ]  # fmt: skip
    assert guard.last == 101 and guard.dropped == 3


@settings(derandomize=True, max_examples=400, deadline=None)
@given(st.binary(max_size=256))
def test_fuzzed_datagrams_are_all_rejected_with_a_reason(data):
    for frame_type in FrameType:
        receiver = Receiver(CODEC, frame_type=frame_type)
        result = receiver.receive(data)
        assert isinstance(result, Reject)
        assert sum(receiver.rejected.values()) == 1


@settings(derandomize=True, max_examples=400, deadline=None)
@given(
    body=st.binary(
        min_size=COMMAND_LENGTH - 24 - TAG_BYTES, max_size=COMMAND_LENGTH - 24 - TAG_BYTES
    )
)
def test_authenticated_random_command_content_is_checked(body):
    head = struct.pack("<4sBBHQQ", MAGIC, VERSION, FrameType.COMMAND, 0, 1, 0)
    result = CODEC.decode_command(resign(head + body + bytes(TAG_BYTES)))
    if isinstance(result, Reject):
        assert result in CONTENT_REJECTS
    else:
        assert all(0.0 <= d <= 1.0 for d in result.duties)
        assert result.flags in (CommandFlags.ARM, CommandFlags.VENT, CommandFlags.CLOSED)


@settings(derandomize=True, max_examples=300, deadline=None)
@given(
    seq=st.integers(1, 2**64 - 1),
    duties=st.lists(st.floats(0.0, 1.0), min_size=4, max_size=4),
    flags=st.sampled_from([CommandFlags.ARM, CommandFlags.VENT, CommandFlags.CLOSED]),
)
def test_every_encodable_command_round_trips(seq, duties, flags):
    frame = CODEC.decode_command(command(seq, duties=duties, flags=flags))
    assert frame == CommandFrame(seq, 123, tuple(duties), flags)


# --- key handling ------------------------------------------------------------------------


def test_key_file_round_trip_and_permissions(tmp_path):
    path = write_key_file(tmp_path / "k")
    assert (path.stat().st_mode & 0o777) == 0o600
    key = load_key(key_file=path)
    other = Codec(key)
    assert CODEC.decode_command(command(1, codec=other)) is Reject.TAG  # a fresh random key
    assert other.decode_command(command(1, codec=other)).sequence == 1
    with pytest.raises(ConfigError, match="already exists"):
        write_key_file(path)
    path.chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        load_key(key_file=path)


def test_key_errors_name_the_source_not_the_key(tmp_path, monkeypatch):
    secret_hex = "ab" * 8 + "zz"
    bad = tmp_path / "bad"
    bad.write_text(secret_hex)
    bad.chmod(0o600)
    short = tmp_path / "short"
    short.write_text("abcd" * 3)
    short.chmod(0o600)
    monkeypatch.setenv("SAPB_TEST_KEY", secret_hex)
    cases = [
        dict(key_file=bad),
        dict(key_file=short),
        dict(key_file=tmp_path / "missing"),
        dict(key_env="SAPB_TEST_KEY"),
        dict(key_env="SAPB_TEST_UNSET"),
        dict(),
        dict(key_file=bad, key_env="SAPB_TEST_KEY"),
    ]
    for kwargs in cases:
        with pytest.raises(ConfigError) as info:
            load_key(**kwargs)
        assert "abab" not in str(info.value) and "abcd" not in str(info.value)
    monkeypatch.setenv("SAPB_TEST_KEY", SECRET.hex())
    assert (
        CODEC.decode_command(command(3, codec=Codec(load_key(key_env="SAPB_TEST_KEY")))).sequence
        == 3
    )


def test_key_never_appears_in_repr_str_pickle_or_logs(caplog):
    secret_hex = SECRET.hex()
    bridge = UdpBridge(key=KEY, peer_port=9)
    receiver = Receiver(CODEC, frame_type=FrameType.SENSOR)
    receiver.receive(b"garbage")
    with caplog.at_level(logging.DEBUG):
        logging.getLogger("test").info("objects: %r %s %r %r %r", KEY, KEY, CODEC, receiver, bridge)
    texts = [repr(KEY), str(KEY), repr(CODEC), repr(receiver), repr(bridge), caplog.text]
    with pytest.raises(TypeError) as info:
        pickle.dumps(KEY)
    texts.append(str(info.value))
    bridge.close()
    for text in texts:
        assert secret_hex not in text and repr(SECRET) not in text and "redacted" in texts[0]
    with pytest.raises(ConfigError) as too_short:
        AuthKey(b"0123456789", source="test")
    assert "0123456789" not in str(too_short.value)


# --- the UDP bridge ------------------------------------------------------------------------


def _device(port=0):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(1.0)
    return sock


def _wait_poll(bridge, timeout=1.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        poll = bridge.poll()
        if poll.frame is not None or poll.invalid:
            return poll
        time.sleep(0.001)
    return poll


def test_bridge_sends_commands_and_returns_the_newest_sensor_frame():
    device = _device()
    with UdpBridge(key=KEY, peer_port=device.getsockname()[1]) as bridge:
        assert bridge._sock.getsockname()[0] == "127.0.0.1"  # loopback unless told otherwise
        seq = bridge.send_command((0.1, 0.0, 0.2, 0.0), CommandFlags.ARM)
        data, addr = device.recvfrom(2048)
        frame = CODEC.decode_command(data)
        assert frame.sequence == seq and frame.duties == (0.1, 0.0, 0.2, 0.0)
        assert addr == ("127.0.0.1", bridge.local_port)
        assert bridge.send_command((0.0,) * 4, CommandFlags.VENT) == seq + 1
        assert bridge.poll_sensors() is None
        for s in (10, 11, 12):
            device.sendto(sensor(s, p_a=1e5 + s), addr)
        time.sleep(0.05)
        poll = bridge.poll()
        assert poll.frame.sequence == 12 and poll.frame.p_a == 1e5 + 12 and poll.invalid == 0
        device.sendto(sensor(11), addr)  # stale
        device.sendto(resign(sensor(20)[:24] + struct.pack("<d", math.nan) + sensor(20)[32:]), addr)
        poll = _wait_poll(bridge)
        time.sleep(0.02)
        poll2 = bridge.poll()
        assert poll.frame is None and poll.invalid + poll2.invalid == 1
        counters = bridge.counters
        assert counters.sent == 2 and counters.accepted == 3
        assert {k: v for k, v in counters.rejected.items() if v} == {
            "stale_sequence": 1,
            "non_finite": 1,
        }
        assert set(counters.rejected) == {r.value for r in Reject}  # every counter, zeros too
    device.close()


def test_bridge_drops_datagrams_from_other_peers_even_when_signed():
    device, intruder = _device(), _device()
    with UdpBridge(key=KEY, peer_port=device.getsockname()[1]) as bridge:
        addr = ("127.0.0.1", bridge.local_port)
        for s in range(1, 6):
            intruder.sendto(sensor(s), addr)
        time.sleep(0.05)
        assert bridge.poll_sensors() is None
        device.sendto(sensor(100), addr)
        assert _wait_poll(bridge).frame.sequence == 100
        assert {k: v for k, v in bridge.counters.rejected.items() if v} == {"foreign_peer": 5}
    device.close()
    intruder.close()


def test_port_in_use_is_a_config_error_naming_the_port():
    taken = _device()
    port = taken.getsockname()[1]
    with pytest.raises(ConfigError) as info:
        UdpBridge(key=KEY, peer_port=9, port=port)
    assert str(port) in str(info.value) and "in use" in str(info.value)
    taken.close()
    with pytest.raises(ConfigError):
        UdpBridge(key=KEY, peer_port=70000)
    with pytest.raises(ConfigError, match="port"):
        UdpBridge(key=KEY, peer_port=9, port=-1)


def test_bridge_never_raises_when_the_device_is_absent():
    with UdpBridge(key=KEY, peer_port=9) as bridge:
        for _ in range(5):
            bridge.send_command((0.0,) * 4, CommandFlags.CLOSED)
            assert bridge.poll_sensors() is None
        counters = bridge.counters
        assert counters.sent + counters.send_errors == 5


def test_poll_cost_is_small():
    device = _device()
    with UdpBridge(key=KEY, peer_port=device.getsockname()[1]) as bridge:
        addr = ("127.0.0.1", bridge.local_port)
        costs = []
        for s in range(1, 301):
            device.sendto(sensor(s), addr)
            time.sleep(0.0002)
            t = time.perf_counter()
            bridge.poll()
            bridge.send_command((0.1, 0.0, 0.1, 0.0), CommandFlags.ARM)
            costs.append(time.perf_counter() - t)
        costs.sort()
        print(f"poll+send: median {costs[150] * 1e6:.0f} us, p99 {costs[297] * 1e6:.0f} us")
        assert costs[150] < 1e-3
    device.close()


def test_bridge_reports_content_rejections_by_reason_and_its_addresses():
    """Authenticated frames with an undefined status bit or a non-zero reserved field are
    content rejections (a device fault: the host trips sensor_invalid), named per poll."""
    device = _device()
    with UdpBridge(key=KEY, peer_port=device.getsockname()[1]) as bridge:
        addr = ("127.0.0.1", bridge.local_port)
        assert bridge.local_address == f"127.0.0.1:{bridge.local_port}"
        bad_status = CODEC.seal(_raw(sensor(30), 80, "<I", int(DeviceStatus.LINK_OK) | 1 << 9))
        bad_reserved = CODEC.seal(_raw(sensor(31), 84, "<I", 1))
        for frame in (bad_status, bad_reserved, sensor(31)[:-1], sensor(32)[:-1] + b"x"):
            device.sendto(frame, addr)
        time.sleep(0.05)
        poll = bridge.poll()
        assert poll.frame is None and poll.invalid == 2
        assert poll.rejected == (Reject.FLAGS, Reject.RESERVED, Reject.LENGTH, Reject.TAG)
        seq = bridge.send_command((0.0,) * 4, CommandFlags.VENT)
        assert bridge.last_sequence == seq
    device.close()


def _raw(frame: bytes, offset: int, fmt: str, value) -> bytes:
    data = bytearray(frame[:-TAG_BYTES])
    struct.pack_into(fmt, data, offset, value)
    return bytes(data)


@pytest.mark.parametrize(
    ("text", "ok"),
    [
        (SECRET.hex(), True),
        (SECRET.hex() + "\n", True),
        (SECRET.hex().upper() + "\r\n", True),
        (" " + SECRET.hex(), False),  # the documented format: hex digits and one newline
        (SECRET.hex() + "\n\n", False),
        (SECRET.hex()[:2] + " " + SECRET.hex()[2:], False),
        (SECRET.hex() + "0", False),
        ("", False),
    ],
)
def test_key_file_format_is_exactly_hex_and_one_optional_newline(tmp_path, text, ok):
    path = tmp_path / "k"
    path.write_bytes(text.encode())
    path.chmod(0o600)
    if ok:
        assert Codec(load_key(key_file=path)).decode_command(command(1)).sequence == 1
    else:
        with pytest.raises(ConfigError, match="hexadecimal"):
            load_key(key_file=path)
