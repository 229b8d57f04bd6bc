"""The runtime loop: 200 Hz inner loop, 50 Hz outer loop, supervisor first, every tick.

Each 200 Hz tick reads the sensors, runs the supervisor, then the pressure loop and jitter
on the measured pressures and angle, and writes four duties; every ``outer_every``-th tick
the outer law runs first on the motion-capture measurement, and its input is applied
``compute_delay_ticks`` ticks later. The duties reach the valves only through the
supervisor (:func:`runtime.supervisor.select_duties`): safe duties when it is not armed.

Plants: :class:`SimPlant` (in-process numpy plant, the default) and :class:`UdpPlant`
(a bridge to hardware or to the plant emulator). With the simulated plant the order of
operations, the measurement model and the noise rows are those of
``synthesis.closed_loop``, so a lockstep run reproduces synthesis's jax evaluation.

Pacing: ``lockstep`` runs as fast as possible (simulated plant only); ``realtime`` paces
each tick to an absolute deadline (sleep, then spin the last stretch); an overrun is
counted and its missed deadlines are skipped, never caught up in a burst.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from dataclasses import dataclass

import numpy as np

from runtime import scalarxp
from runtime import supervisor as sv
from runtime.artifact import Controller
from runtime.control.lqg import LqgState, lqg_estimate, lqg_init, lqg_update
from runtime.control.mpc import MpcSolver
from runtime.control.pressure import pressure_init, pressure_update
from runtime.physics.params import PlantParams
from runtime.physics.plant import (
    ALPHA,
    BETA,
    BETA_RATE,
    P_A,
    P_B,
    PlantState,
    StepConfig,
    advance_tick_unrolled,
    initial_state,
    mocap_measurement,
    pressure_measurement,
)

SPIN_S = 1.5e-3  # normal scheduling: sleep until this long before a deadline, then spin
# Under SCHED_FIFO the wake-up is prompt but on this shared VM still overshoots by 0.1-0.3 ms
# on about 0.5% of ticks (measured: 3-19 of 2000 ticks late by > 20 us with a 0.1 ms spin,
# 0-2 with 0.3 ms, none with 0.5 ms), so the last 0.5 ms is spun (10% of a tick).
SPIN_FIFO_S = 5e-4
LATE_S = 0.5e-3  # a tick starting later than this after its deadline counts as late


@dataclass(frozen=True)
class RunOptions:
    """duration [s]; beta0 [rad] initial pendulum deflection (simulated plant); pacing."""

    duration: float = 10.0
    beta0: float = float(np.radians(5.0))
    realtime: bool = False


def noise_rows(seed: int, n_ticks: int) -> np.ndarray:
    """(n_ticks, 5) standard normals (mocap alpha, beta; p_src, p_A, p_B) for a seed."""
    return np.random.default_rng(seed).standard_normal((n_ticks, 5))


class SimPlant:
    """The numpy plant with the sensor model of ``synthesis.closed_loop``.

    Motion capture sees the state through its latency (interpolated between tick states),
    pressure sensors see the current state; noise row ``k`` serves tick ``k``.
    """

    def __init__(self, plant: PlantParams, step: StepConfig, noise, *, beta0: float, kicks=None):
        self.plant, self.step, self.noise = plant, step, noise
        self.kicks = np.zeros(noise.shape[0]) if kicks is None else kicks
        self.state = initial_state(plant, step, xp=np, beta=beta0)
        self.x_prev = self.state.x
        self.latency = min(max(plant.sensors.mocap_latency * step.tick_rate, 0.0), 1.0)

    def prepare(self) -> sv.SensorValues:
        """The first sample, before arming (the plant does not move)."""
        return self.sample(0)

    def sample(self, k: int) -> sv.SensorValues:
        x, nz = self.state.x, self.noise[k]
        seen = x + self.latency * (self.x_prev - x)
        mocap = mocap_measurement(self.plant, seen, nz[0:2], xp=np)
        p = pressure_measurement(self.plant, x, nz[2:5], xp=np)
        return sv.SensorValues(
            p_src=float(p[0]),
            p_a=float(p[1]),
            p_b=float(p[2]),
            temperature=self.plant.gas.T,
            alpha=float(mocap[0]),
            beta=float(mocap[1]),
        )

    def apply(self, k: int, duty, mode: sv.Mode) -> None:
        x = self.state.x.copy()
        x[BETA_RATE] += self.kicks[k]
        self.x_prev = self.state.x
        kicked = PlantState(x, self.state.dp_history, self.state.duty_prev)
        self.state = advance_tick_unrolled(self.plant, kicked, np.asarray(duty), self.step, xp=np)

    def truth(self) -> dict[str, float]:
        x = self.state.x
        return {"alpha": x[ALPHA], "beta": x[BETA], "p_a": x[P_A], "p_b": x[P_B]}


class UdpPlant:
    """A valve/sensor bridge over UDP (``runtime.io.udp.UdpBridge``)."""

    def __init__(self, bridge):
        self.bridge = bridge
        self.invalid = 0
        self.latched = False

    def prepare(self, *, timeout: float = 2.0):
        """Command VENT every 5 ms until a sensor frame arrives without the device's LATCHED
        bit (the device refuses ARM after power-up or a watchdog stage until it has seen a
        safe command); returns that frame, or None on timeout."""
        from runtime.io.protocol import CommandFlags

        deadline = time.perf_counter() + timeout
        while time.perf_counter() < deadline:
            self.bridge.send_command((0.0, 1.0, 0.0, 1.0), CommandFlags.VENT)
            time.sleep(0.005)
            frame = self.sample(0)
            if frame is not None and not self.latched:
                return frame
        return None

    def sample(self, k: int):
        poll = self.bridge.poll()
        self.invalid = poll.invalid
        if poll.frame is None:
            return None
        from runtime.io.protocol import DeviceStatus

        self.latched = bool(poll.frame.status & DeviceStatus.LATCHED)
        return poll.frame

    def apply(self, k: int, duty, mode: sv.Mode) -> None:
        self.bridge.send_command(tuple(float(d) for d in duty), sv.command_flags(mode))

    def truth(self) -> dict[str, float]:
        return {}


@contextlib.contextmanager
def realtime_priority():
    """Raise this process's scheduling priority for a real-time run, where permitted.

    Tries SCHED_FIFO (priority 10) first: a FIFO task is woken without delay even with every
    core busy, so the loop sleeps to ``SPIN_FIFO_S`` before each deadline and spins only that
    last stretch (10% of a tick, far below the kernel's RT throttling, which made long spins
    under FIFO stall for 50 ms in DESIGN.md's measurements). Without that privilege it tries
    nice -15 and spins the last ``SPIN_S``. Yields the spin window [s] to pass to :func:`run`;
    the previous policy is restored afterwards.
    """
    policy, nice = os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        spin = SPIN_FIFO_S
    except (OSError, AttributeError):
        try:
            os.setpriority(os.PRIO_PROCESS, 0, -15)
        except OSError:
            pass
        spin = SPIN_S
    try:
        yield spin
    finally:
        try:
            os.sched_setscheduler(0, policy, os.sched_param(0))
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except OSError:
            pass


def _wait_until(deadline: float, spin: float) -> float:
    """Sleep until ``spin`` before ``deadline``, spin the rest; return the lateness [s]."""
    now = time.perf_counter()
    if deadline - now > spin:
        time.sleep(deadline - now - spin)
    while time.perf_counter() < deadline:
        pass
    return time.perf_counter() - deadline


def supervisor_config(controller: Controller, plant_p0: float) -> sv.SupervisorConfig:
    """Supervisor limits from the artifact (pressure trip, working range, recovery angle)."""
    lim = controller.limits
    return sv.SupervisorConfig(
        p0=plant_p0, p_max=lim["p_trip"], alpha_max=lim["alpha_max"], beta_max=lim["beta_max"]
    )


def run(
    controller: Controller,
    plant,
    *,
    n_ticks: int,
    realtime: bool,
    p0: float,
    telemetry=None,
    on_tick=None,
    spin: float = SPIN_S,
) -> tuple[dict[str, np.ndarray], dict]:
    """Run ``controller`` against ``plant`` (SimPlant or UdpPlant) for ``n_ticks`` ticks.

    Returns per-tick columns (measured and, for the simulated plant, true angles and
    pressures; duties; set points; timing; mode) and a summary. ``telemetry`` is an
    optional ``runtime.telemetry.TelemetryWriter``; ``on_tick(k, record)`` a callback;
    ``spin`` the busy-wait window before each deadline (see :func:`realtime_priority`).
    """
    law, every, delay = controller.law, controller.outer_every, controller.compute_delay_ticks
    cfg = supervisor_config(controller, p0)
    sup = sv.init(cfg)
    first = plant.prepare()
    if first is None:
        raise sv.SafetyError("no sensor sample from an unlatched device: refusing to arm")
    sup = sv.update(cfg, sup, sv.SupervisorInput(tick=0, sensors=first))
    sup = sv.rearm(cfg, sup, tick=0)
    pls = pressure_init(
        controller.pressure, (first.p_src, first.p_a, first.p_b), first.alpha, xp=scalarxp
    )
    ocs = lqg_init(law, xp=np)
    solver = None if controller.mpc is None else MpcSolver(controller.mpc, settings=controller.osqp)
    mpc_fallbacks = 0
    u_old = u_new = 0.0
    prev_duty = (0.0, 0.0, 0.0, 0.0)
    names = (
        "t",
        "alpha",
        "beta",
        "p_a",
        "p_b",
        "alpha_true",
        "beta_true",
        "p_a_true",
        "p_b_true",
        "u",
        "late_s",
        "compute_s",
        "p_a_des",
        "p_b_des",
    )
    cols = {k: np.full(n_ticks, np.nan) for k in names}
    duties = np.zeros((n_ticks, 4))
    modes: list[str] = []
    period = 1.0 / controller.inner_hz
    start = time.perf_counter()
    late = overrun_streak = max_outer_miss_streak = 0
    overrun = safe_entered = False
    trips: list[str] = []
    last_sample = first
    for k in range(n_ticks):
        if realtime:
            lag = _wait_until(start + k * period, spin)
            overrun = lag > LATE_S
            if lag > period:  # overrun: skip the missed deadlines, do not catch up
                start += (lag // period) * period
            cols["late_s"][k] = max(lag, 0.0)
            late += overrun
        sample = plant.sample(k)
        t0 = time.perf_counter()
        sup = sv.update(
            cfg,
            sup,
            sv.SupervisorInput(
                tick=k,
                sensors=sample,
                duties=prev_duty,
                overrun=overrun,
                estimator_norm=math.hypot(*ocs.x_hat.tolist()),
                sensor_invalid=getattr(plant, "invalid", 0) > 0,
                device_latched=getattr(plant, "latched", False),
            ),
        )
        if sample is not None:
            last_sample = sample
        s = last_sample
        if k % every == 0:
            if realtime and overrun and k > 0:
                overrun_streak += 1
                max_outer_miss_streak = max(max_outer_miss_streak, overrun_streak)
            else:
                overrun_streak = 0
            y_phys = np.array([s.alpha, s.beta, pls.p_filt[0] - pls.p_filt[1]])
            y = y_phys[: law.C.shape[0]] / law.y_scale
            if solver is None:
                ocs, u_k = lqg_update(law, ocs, y, xp=np)
                u_k = float(u_k[0])
            else:
                ocs, u_k, ok = _mpc_step(law, solver, ocs, y)
                mpc_fallbacks += not ok
            u_old, u_new = u_new, u_k
        u = u_old if k % every < delay else u_new
        pls, out = pressure_update(
            controller.pressure, pls, (s.p_src, s.p_a, s.p_b), s.alpha, u, xp=scalarxp
        )
        duty = sv.select_duties(sup, controller=out.duty, previous=prev_duty)
        cols["compute_s"][k] = time.perf_counter() - t0  # supervisor + controllers, not the plant
        plant.apply(k, duty, sup.mode)
        prev_duty = duty
        if sup.mode in sv.SAFE_MODES and not safe_entered and sup.mode is not sv.Mode.CLOSED:
            safe_entered = True
        if sup.mode is sv.Mode.TRIPPED and (not trips or trips[-1] != sup.reason.value):
            trips.append(sup.reason.value)
        cols["t"][k] = (k + 1) * period
        cols["alpha"][k], cols["beta"][k], cols["p_a"][k], cols["p_b"][k] = (
            s.alpha,
            s.beta,
            s.p_a,
            s.p_b,
        )
        for name, value in plant.truth().items():
            cols[f"{name}_true"][k] = value
        cols["u"][k] = float(out.u_total)
        cols["p_a_des"][k], cols["p_b_des"][k] = out.p_des
        duties[k] = duty
        modes.append(sup.mode.value)
        if telemetry is not None:
            telemetry.log_tick(
                tick=k,
                t=cols["t"][k],
                fresh=sample is not None,
                p_src=s.p_src,
                p_a=s.p_a,
                p_b=s.p_b,
                temperature=s.temperature,
                alpha=s.alpha,
                beta=s.beta,
                p_a_des=out.p_des[0],
                p_b_des=out.p_des[1],
                u=cols["u"][k],
                x_hat=np.asarray(ocs.x_hat),
                duties=np.asarray(duty),
                mode=sup.mode.value,
                reason=sup.reason.value if sup.reason else None,
                lateness_us=cols["late_s"][k] * 1e6 if realtime else 0.0,
                compute_us=cols["compute_s"][k] * 1e6,
                overrun=bool(overrun),
            )
        if on_tick is not None:
            on_tick(
                k,
                {
                    "t": cols["t"][k],
                    "alpha": s.alpha,
                    "beta": s.beta,
                    "p_a": s.p_a,
                    "p_b": s.p_b,
                    "late_s": cols["late_s"][k],
                    "mode": sup.mode.value,
                    "late_ticks": late,
                },
            )
    for j in range(4):
        cols[f"duty_{j + 1}"] = duties[:, j]
    summary = summarize(cols, late_ticks=late, n_ticks=n_ticks, every=every)
    summary.update(
        {
            "safe_state_entered": safe_entered,
            "trips": trips,
            "final_mode": sup.mode.value,
            "max_consecutive_outer_overruns": max_outer_miss_streak,
        }
    )
    if solver is not None:
        summary["mpc_solves"] = (n_ticks + every - 1) // every
        summary["mpc_fallbacks"] = mpc_fallbacks
    return cols, summary


def _mpc_step(law, solver: MpcSolver, state: LqgState, y):
    """MPC on the LQG's current estimate; the LQG's own input when the solve fails or runs
    out of its time budget. Returns (state, u, ok)."""
    x_hat = lqg_estimate(law, state, y, xp=np)
    u_mpc, ok, _ = solver.solve(x_hat, float(state.u_prev[0]))
    u_lqg = float(np.clip(-(x_hat @ law.K.T)[0], -law.u_max[0], law.u_max[0]))
    u = u_mpc if ok else u_lqg
    return LqgState(x_hat=x_hat, u_prev=np.array([u])), u, ok


def summarize(cols: dict[str, np.ndarray], *, late_ticks: int, n_ticks: int, every: int) -> dict:
    """Balance and limit-cycle figures of a run (second half taken as steady state).

    Angles are the true ones for the simulated plant, the measured ones otherwise.
    """
    beta = cols["beta_true"] if np.all(np.isfinite(cols["beta_true"])) else cols["beta"]
    alpha = cols["alpha_true"] if np.all(np.isfinite(cols["alpha_true"])) else cols["alpha"]
    finite = bool(np.all(np.isfinite(beta)))
    balanced = finite and bool(np.max(np.abs(beta)) < np.pi / 2)
    half = slice(n_ticks // 2, None)
    compute = cols["compute_s"]
    outer = compute[::every]
    inner = np.delete(compute, np.arange(0, n_ticks, every))
    late = cols["late_s"][np.isfinite(cols["late_s"])]
    return {
        "balanced": balanced,
        "alpha_p2p_deg": float(np.degrees(np.ptp(alpha[half]))) if finite else None,
        "beta_rms_deg": float(np.degrees(np.sqrt(np.mean(beta[half] ** 2)))) if finite else None,
        "ticks": n_ticks,
        "late_ticks": int(late_ticks),
        "lateness_p50_us": float(np.percentile(late, 50) * 1e6) if late.size else None,
        "lateness_p99_us": float(np.percentile(late, 99) * 1e6) if late.size else None,
        "lateness_max_us": float(np.max(late) * 1e6) if late.size else None,
        "compute_p99_us_outer_ticks": float(np.percentile(outer, 99) * 1e6),
        "compute_p99_us_inner_ticks": float(np.percentile(inner, 99) * 1e6) if inner.size else None,
    }


def run_simulated(
    controller: Controller,
    plant: PlantParams,
    step: StepConfig,
    noise: np.ndarray,
    *,
    options: RunOptions,
    kicks: np.ndarray | None = None,
    telemetry=None,
    on_tick=None,
) -> tuple[dict[str, np.ndarray], dict]:
    """Run against the in-process numpy plant (see :class:`SimPlant`)."""
    sim = SimPlant(plant, step, noise, beta0=options.beta0, kicks=kicks)
    return run(
        controller,
        sim,
        n_ticks=noise.shape[0],
        realtime=options.realtime,
        p0=plant.gas.p0,
        telemetry=telemetry,
        on_tick=on_tick,
    )
