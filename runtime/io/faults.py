"""Injected faults of the plant emulator: their specifications, the parsing of ``--fault``
values, and their effects on what the emulator senses, reports and applies.

Faults (``--fault KIND:ARG@T``, T seconds after start): ``stuck-open:V`` valve V (1-4)
stuck open; ``source:PA`` regulator failure, source at PA [Pa absolute]; ``nan:CH`` and
``stuck:CH`` a sensor channel (p_src, p_a, p_b, temperature, alpha, beta) reads NaN or
freezes bit-identically; ``blackout:S`` every command dropped for S seconds (``inf``).
Device faults the host must notice by itself (no LATCHED): ``unarmed@T`` the host's
duties are no longer applied (valves closed, ARMED clear); ``ack-frozen@T`` the
``ack_sequence`` stops moving; ``clock-back:S@T`` the frames' ``time_ns`` steps back by S
seconds; ``bad-status:BIT@T`` / ``bad-reserved@T`` authenticated frames with an undefined
status bit (8-31) or a non-zero reserved field.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from runtime.errors import ConfigError
from runtime.io.protocol import TAG_BYTES, DeviceStatus
from runtime.physics.params import PlantParams

CHANNELS = ("p_src", "p_a", "p_b", "temperature", "alpha", "beta")
"""The sensor channels, in the order of the sensor frame (docs/protocol.md)."""
FAULT_KINDS = (
    "stuck-open",
    "source",
    "nan",
    "stuck",
    "blackout",
    "unarmed",
    "ack-frozen",
    "clock-back",
    "bad-status",
    "bad-reserved",
)
NO_ARG_FAULTS = ("unarmed", "ack-frozen", "bad-reserved")


@dataclass(frozen=True)
class Fault:
    """An injected fault: ``kind`` (see FAULT_KINDS), its argument, start time [s]."""

    kind: str
    arg: float | int | str
    start: float

    def active(self, t: float) -> bool:
        return t >= self.start


def parse_fault(text: str) -> Fault:
    """Parse ``KIND:ARG@T`` (see the module docstring).

    Raises:
        ConfigError: naming ``--fault`` and the spec, with what is allowed.
    """
    head, sep, when = text.partition("@")
    kind, colon, arg = head.partition(":")
    try:
        start = float(when) if sep else 0.0
    except ValueError:
        start = -1.0
    has_arg = bool(colon) if kind not in NO_ARG_FAULTS else not colon
    if kind not in FAULT_KINDS or not has_arg or not math.isfinite(start) or start < 0.0:
        raise ConfigError(
            "--fault",
            f"{text!r}: expected KIND:ARG@T (or KIND@T for {', '.join(NO_ARG_FAULTS)}), "
            f"KIND one of {FAULT_KINDS}, T >= 0 s",
        )
    if kind in NO_ARG_FAULTS:
        return Fault(kind, 0, start)
    if kind == "bad-status":
        if not (arg.isdigit() and 8 <= int(arg) <= 31):
            raise ConfigError("--fault", f"{text!r}: status bit must be an undefined one, 8-31")
        return Fault(kind, int(arg), start)
    if kind == "stuck-open":
        if arg not in ("1", "2", "3", "4"):
            raise ConfigError("--fault", f"{text!r}: valve must be 1, 2, 3 or 4")
        return Fault(kind, int(arg), start)
    if kind in ("nan", "stuck"):
        if arg not in CHANNELS:
            raise ConfigError("--fault", f"{text!r}: channel must be one of {CHANNELS}")
        return Fault(kind, arg, start)
    try:
        value = float(arg)
    except ValueError:
        value = math.nan
    if kind == "source" and not (math.isfinite(value) and value > 0.0):
        raise ConfigError("--fault", f"{text!r}: source pressure must be a positive number [Pa]")
    if kind == "blackout" and not value > 0.0:
        raise ConfigError("--fault", f"{text!r}: blackout length must be > 0 s (or inf)")
    if kind == "clock-back" and not (math.isfinite(value) and value > 0.0):
        raise ConfigError("--fault", f"{text!r}: clock step must be a positive number [s]")
    return Fault(kind, value, start)


class FaultInjector:
    """The effects of the injected ``faults`` at time ``t`` [s] after start: each method
    applies the active faults of its kinds to one thing the emulator is about to do."""

    def __init__(self, faults: tuple[Fault, ...]):
        self.faults = faults
        self.started: set[Fault] = set()
        self._frozen: dict[str, float] = {}
        self._frozen_ack: int | None = None

    def active(self, kind: str, t: float) -> list[Fault]:
        return [f for f in self.faults if f.kind == kind and f.active(t)]

    def newly_active(self, t: float) -> list[Fault]:
        """The faults active from ``t`` on that were not before (each one once)."""
        new = []
        for f in self.faults:
            if f.active(t) and f not in self.started:
                self.started.add(f)
                new.append(f)
        return new

    def blackout(self, t: float) -> bool:
        """Whether a command arriving at ``t`` is dropped by a blackout."""
        return any(t < f.start + f.arg for f in self.active("blackout", t))

    def plant_params(self, params: PlantParams, t: float) -> PlantParams:
        """The plant as the active faults make it (a failed regulator changes p_src)."""
        for f in self.active("source", t):
            params = params.replace(**{"supply.p_src": f.arg})
        return params

    def sensors(self, values: dict[str, float], t: float) -> dict[str, float]:
        """The sensor values (by :data:`CHANNELS`) with stuck and NaN channels, in place."""
        for f in self.active("stuck", t):
            values[f.arg] = self._frozen.setdefault(f.arg, values[f.arg])
        for f in self.active("nan", t):
            values[f.arg] = math.nan
        return values

    def device_output(
        self, duties: tuple[float, ...], status: DeviceStatus, t: float
    ) -> tuple[tuple[float, ...], DeviceStatus]:
        """The device's duties and status as a firmware fault leaves them."""
        if self.active("unarmed", t) and status & DeviceStatus.ARMED:
            # a firmware fault: the host's duties quietly not applied, no LATCHED
            duties, status = (0.0, 0.0, 0.0, 0.0), status & ~DeviceStatus.ARMED
        return duties, status

    def ack(self, ack: int, t: float) -> int:
        """The ``ack_sequence`` to report (frozen by ``ack-frozen``)."""
        if self.active("ack-frozen", t):
            ack = self._frozen_ack = self._frozen_ack or ack
        return ack

    def sensor_time(self, now_ns: int, t: float) -> int:
        """The ``time_ns`` to report (stepped back by ``clock-back``)."""
        for f in self.active("clock-back", t):
            now_ns -= int(f.arg * 1e9)
        return now_ns

    def tamper(
        self, frame: bytes, status: DeviceStatus, t: float, seal: Callable[[bytes], bytes]
    ) -> bytes:
        """The encoded sensor ``frame`` with an undefined status bit or a non-zero reserved
        field, authenticated again with ``seal``; unchanged without such a fault."""
        raw = bytearray(frame[:-TAG_BYTES])
        for f in self.active("bad-status", t):  # authenticated, with an undefined bit
            raw[80:84] = (int(status) | 1 << f.arg).to_bytes(4, "little")
        if self.active("bad-reserved", t):
            raw[84:88] = (1).to_bytes(4, "little")
        if raw != frame[:-TAG_BYTES]:
            frame = seal(bytes(raw))
        return frame

    def valves(self, duties: tuple[float, ...], t: float) -> np.ndarray:
        """The duties the valves apply: a stuck-open valve is fully open."""
        applied = np.array(duties, dtype=float)
        for f in self.active("stuck-open", t):
            applied[f.arg - 1] = 1.0
        return applied
