"""A closed-loop balancing log as calibration data: read, checked, and replayed through
the logged controller's artifact.

Sources: the MCAP written by ``deploy --log`` (``runtime.telemetry``), or a CSV with a
header and one row per 200 Hz tick:

==========  ===========================================================================
column      meaning
==========  ===========================================================================
t           time [s] of the tick (uniform, one PWM period apart)
p_src       source pressure [Pa absolute], measured at the tick start
p_a, p_b    bladder pressures [Pa absolute], measured at the tick start
alpha       arm angle [rad] as the motion capture reported it (through its latency)
beta        pendulum angle [rad], likewise
dc_1..4     duties [-] applied over the tick (valves source->A, A->ambient, source->B,
            B->ambient)
==========  ===========================================================================

Checks, each refusing with ConfigError naming ``FILE:field``: a damaged MCAP, time gaps
or missing sensor samples (``fresh`` false), stuck or saturated sensors, a supervisor
mode other than ``armed`` (a trip) anywhere in the log, units, too few ticks; and the
controller: the log's MCAP metadata must name the artifact (``controller`` and, where the
log has it, ``artifact_sha256`` of its controller.json), and the artifact's own schedule
(``runtime.control.schedule``), replayed in numpy on the logged measurements, must
reproduce the logged duties. The replay also gives the controller's state at every tick,
from which the closed-loop fit re-initialises its windows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import ArtifactError, ConfigError
from runtime.physics.params import PlantParams
from synthesis import identify as ident
from synthesis.calibrate.checks import check_not_stuck, check_range, check_time

LOG_COLUMNS = ("t", "p_src", "p_a", "p_b", "alpha", "beta", "dc_1", "dc_2", "dc_3", "dc_4")
MIN_TICKS = 400  # 2 s: the fit needs windows after the start-up transient
DUTY_TOLERANCE = 1e-6  # replayed vs logged duty (the same code in float64)
SETTLE_TICKS = 100  # ticks after which the replay's filters have forgotten their start


@dataclass(frozen=True)
class BalancingLog:
    """A checked balancing log, each (n,) per tick: t [s], p_src, p_a, p_b [Pa abs] and
    alpha, beta [rad] as measured at the tick start, duty (n, 4) [-]; ctrl: the logged
    controller's schedule states (a list of n, the state before tick k's update);
    controller: the artifact (``runtime.artifact.Controller``)."""

    path: Path
    t: np.ndarray
    p_src: np.ndarray
    p_a: np.ndarray
    p_b: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    duty: np.ndarray
    ctrl: list
    controller: Any

    def columns(self) -> dict[str, np.ndarray]:
        duty = {f"dc_{i + 1}": self.duty[:, i] for i in range(4)}
        keys = ("t", "p_src", "p_a", "p_b", "alpha", "beta")
        return {k: getattr(self, k) for k in keys} | duty


def _read_mcap(path: Path, artifact_dir: Path, controller) -> dict[str, np.ndarray]:
    from runtime.control.nmpc import sha256_file
    from runtime.telemetry import read_log

    log = read_log(path)
    if log.damage is not None:
        raise ConfigError(f"{path}", f"damaged log ({log.damage}): give a complete log")
    named = log.metadata.get("controller")
    if named != controller.name:
        raise ConfigError(
            f"{path}:metadata.controller",
            f"the log ran controller {named!r}, the artifact {artifact_dir} is "
            f"{controller.name!r}: give the artifact the log was recorded with",
        )
    digest = log.metadata.get("artifact_sha256")
    if digest is not None and digest != sha256_file(artifact_dir / "controller.json"):
        raise ConfigError(
            f"{path}:metadata.artifact_sha256",
            f"{digest[:12]}... is not the digest of {artifact_dir}/controller.json: "
            "give the artifact the log was recorded with",
        )
    ticks = log.ticks
    if not ticks or ticks["t"].size == 0:
        raise ConfigError(f"{path}:/tick", "no tick records: data too short")
    ticks_k = ticks["tick"].astype(float)
    jumps = np.flatnonzero(np.diff(ticks_k) != 1.0)
    if jumps.size:
        j = int(jumps[0])
        raise ConfigError(
            f"{path}:tick",
            f"gap in the log: tick {ticks_k[j]:.0f} is followed by {ticks_k[j + 1]:.0f}",
        )
    stale = np.flatnonzero(~ticks["fresh"].astype(bool))
    if stale.size:
        raise ConfigError(
            f"{path}:fresh",
            f"no sensor sample at tick {int(ticks_k[stale[0]])} (t = {ticks['t'][stale[0]]:.4g}"
            f" s): a gap in the measurements",
        )
    modes = ticks["mode"]
    bad = np.flatnonzero(modes != "armed")
    if bad.size:
        k = int(bad[0])
        reason = ticks["reason"][k] or "none given"
        raise ConfigError(
            f"{path}:mode",
            f"supervisor mode {modes[k]!r} (reason: {reason}) at tick {int(ticks_k[k])}, "
            f"t = {ticks['t'][k]:.4g} s: give a log in which the controller ran throughout",
        )
    cols = {k: np.asarray(ticks[k], dtype=float) for k in LOG_COLUMNS[:6]}
    for i in range(4):
        cols[f"dc_{i + 1}"] = np.asarray(ticks["duties"][:, i], dtype=float)
    return cols


def read_balancing_log(path: Path, artifact_dir: Path | None, prior: PlantParams) -> BalancingLog:
    """Read and check the log at ``path`` (``.mcap`` or CSV) recorded with the artifact
    at ``artifact_dir``; replay the artifact's controller on it.

    Raises:
        ConfigError: naming ``FILE:field`` (see the module docstring), or ``--artifact``
            when the artifact is missing or not loadable.
    """
    from runtime import artifact

    if artifact_dir is None:
        raise ConfigError(
            "--artifact", f"the balancing log {path} needs the controller artifact it ran"
        )
    if not (artifact_dir / "controller.json").is_file():
        raise ConfigError("--artifact", f"{artifact_dir}: no controller.json (artifact missing)")
    try:
        controller = artifact.load(artifact_dir)
    except ArtifactError as exc:
        raise ConfigError(f"--artifact {artifact_dir}:{exc.key}", exc.message) from None
    if controller.kind != "lqg":
        raise ConfigError(
            f"--artifact {artifact_dir}:kind",
            f"{controller.kind!r}: the closed-loop fit runs LQG artifacts only",
        )
    if path.suffix.lower() == ".mcap":
        cols = _read_mcap(path, artifact_dir, controller)
    else:
        cols = ident.read_csv_columns(path, LOG_COLUMNS)
    if cols["t"].size < MIN_TICKS:
        raise ConfigError(
            f"{path}:t", f"{cols['t'].size} ticks: data too short (need >= {MIN_TICKS})"
        )
    check_time(f"{path}:t", cols["t"], period=1.0 / prior.valve.f_pwm)
    for name in ("p_src", "p_a", "p_b"):
        check_range(f"{path}:{name}", cols[name], 1e4, 2e6, "Pa absolute")
        check_not_stuck(f"{path}:{name}", cols[name])
    for name in ("alpha", "beta"):
        check_range(f"{path}:{name}", cols[name], -math.pi, math.pi, "rad")
        check_not_stuck(f"{path}:{name}", cols[name])
    for i in range(1, 5):
        check_range(f"{path}:dc_{i}", cols[f"dc_{i}"], 0.0, 1.0, "duty")
    duty = np.column_stack([cols[f"dc_{i}"] for i in range(1, 5)])
    ctrl = replay(controller, cols, duty, path, artifact_dir)
    keys = ("t", "p_src", "p_a", "p_b", "alpha", "beta")
    return BalancingLog(path, *(cols[k] for k in keys), duty, ctrl, controller)


def replay(controller, cols: dict, duty: np.ndarray, path: Path, artifact_dir: Path) -> list:
    """The artifact's schedule run in numpy on the logged measurements (as ``runtime.loop``
    runs it); returns the schedule state before each tick.

    Raises:
        ConfigError: ``FILE:dc_N`` when a replayed duty differs from the logged one (after
            SETTLE_TICKS): the log was not recorded with this artifact.
    """
    from runtime import scalarxp
    from runtime.control.lqg import lqg_init
    from runtime.control.schedule import inner_tick, lqg_law, outer_tick, schedule_init

    every, delay = controller.outer_every, controller.compute_delay_ticks
    first = (cols["p_src"][0], cols["p_a"][0], cols["p_b"][0])
    ctrl = schedule_init(
        controller.pressure, lqg_init(controller.law, xp=np), first, cols["alpha"][0], xp=scalarxp
    )
    states = []
    for k in range(cols["t"].size):
        states.append(ctrl)
        phase = k % every
        if phase == 0:
            ctrl, _ = outer_tick(
                lqg_law, controller.law, ctrl, cols["alpha"][k], cols["beta"][k], xp=np
            )
            ctrl = ctrl._replace(u_next=float(ctrl.u_next))
        p = (cols["p_src"][k], cols["p_a"][k], cols["p_b"][k])
        ctrl, out = inner_tick(
            controller.pressure, ctrl, p, cols["alpha"][k], phase, delay, xp=scalarxp
        )
        if k >= SETTLE_TICKS:
            miss = np.abs(np.asarray(out.duty, dtype=float) - duty[k])
            if np.max(miss) > DUTY_TOLERANCE:
                i = int(np.argmax(miss))
                raise ConfigError(
                    f"{path}:dc_{i + 1}",
                    f"at t = {cols['t'][k]:.4g} s the artifact {artifact_dir} gives duty "
                    f"{float(out.duty[i]):.6g}, the log {duty[k, i]:.6g}: the log was not "
                    "recorded with this controller",
                )
    return states
