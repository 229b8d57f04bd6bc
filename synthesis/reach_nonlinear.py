"""How hard a pendulum kick any valve-level controller could bring back, on the plant itself.

The linear bound (:mod:`synthesis.reachability`) treats the pneumatics as a rate limit on
the design model. Here the plant is the project's own (``runtime.physics``: both bladder
pressures through ISO 6358 valve flows, eq. (1) with V(alpha), the arm eq. (5) with its
transport delay and LuGre friction, the pendulum eq. (6) unlinearised), evaluated
symbolically (:mod:`synthesis.casadixp`), and the input is the open fraction of each of
the four valves in every 200 Hz tick, in [0, 1]: any controller at the valve level, with
perfect knowledge of the state. The dead band is left out (a duty under it cannot open the
valve: leaving it out only gives the controller more), the PWM is averaged (eq. (3)).

The problem (direct multiple shooting over 200 Hz ticks, IPOPT): maximise the kick K
[rad/s] over the rest pressure p_m of both bladders (the controller may balance
co-contracted) and the open fractions, subject to

* the balanced plant at rest (p_A = p_B = p_m, arm and pendulum still) kicked to beta' = K;
* ``held_ticks`` ticks with every valve shut: no input sees the kick before a measurement
  shows it (:class:`synthesis.reachability.KickTiming`), then the compute delay;
* the arm inside its stops, |alpha| <= alpha_stop, and the pendulum up, |beta| <= 90 deg,
  at every tick of the nonlinear phase (``horizon_ticks``);
* a linear tail from the end of that phase: on the linearised arm and pendulum (eq. (5),
  (6) at upright, :func:`synthesis.linearize.linearize`) driven by Delta p itself, held
  over ``tail_dt`` (the valves' own 200 Hz tick), some input |Delta p| <= p_src - p0 (no
  slew, no lag, no delay: a relaxation of the valves) keeps the arm inside its stops for
  ``tail_steps`` samples and leaves the unstable mode where bounded inputs can still bring
  it back (the condition of the linear LP).

IPOPT finds a local optimum from each start (:class:`ReachStart`): the largest K found is a
kick some valve sequence recovers from on this model (an achievable kick, certified by
:func:`replay`), not a proof that no larger one exists; the starts and their results are
reported so that their spread shows how far the optimum is from settled.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg

from runtime.physics.params import PlantParams
from runtime.physics.plant import (
    ALPHA,
    ALPHA_RATE,
    BETA,
    BETA_RATE,
    NX,
    PlantState,
    StepConfig,
    advance_tick_unrolled,
    end_tick,
    initial_state,
    plant_substep,
)
from runtime.units import BAR
from synthesis import casadixp
from synthesis.linearize import STATE_SCALE, linearize
from synthesis.reachability import BETA_RATE_STATE, impulse_bound

DYNAMIC = 7  # p_a, p_b, alpha, alpha', beta, beta', z: the states that feed back
# decision-variable units of those states: bar, rad, 10 rad/s, rad, 10 rad/s, mrad
UNITS = np.array([BAR, BAR, 1.0, 10.0, 1.0, 10.0, 1e-3])
FALL = math.pi / 2  # rad, |beta| beyond which the pendulum is down (synthesis.metrics)


@dataclass(frozen=True)
class ReachSettings:
    """The problem's size and timing.

    held_ticks: 200 Hz ticks after the kick with every valve shut (KickTiming.held outer
    ticks of ``outer_every`` ticks, plus the compute delay); horizon_ticks: ticks of the
    nonlinear phase; substeps: RK4 steps per tick; tail_steps, tail_dt [s]: the linear tail;
    terminal: None, or bounds (|alpha| [rad], |alpha'| [rad/s], |beta| [rad], |beta'|
    [rad/s]) on the end of the nonlinear phase, where the linear tail is then accurate.
    """

    held_ticks: int
    horizon_ticks: int = 80
    substeps: int = 5
    tail_steps: int = 400
    tail_dt: float = 0.005
    terminal: tuple[float, float, float, float] | None = None

    @property
    def step(self) -> StepConfig:
        """The plant's integration: ``substeps`` per tick, a Delta-p buffer for 3 ms."""
        return step_config(self.substeps)


def step_config(substeps: int) -> StepConfig:
    """Averaged PWM, ``substeps`` RK4 steps per tick, a Delta-p buffer covering 3 ms."""
    return StepConfig(substeps=substeps, history=math.ceil(3e-3 * 200 * substeps) + 2)


@dataclass(frozen=True)
class ReachStart:
    """An initial guess: kick [deg/s], rest pressure [bar_g], constant open fraction, and
    optionally the open fractions of the first free ticks ((k, 4); ``duty`` after them)."""

    kick_deg_s: float
    rest_bar: float
    duty: float
    duties: np.ndarray | None = None

    def guess(self, ticks: int) -> np.ndarray:
        """(ticks, 4) open fractions: ``duties`` then ``duty``."""
        out = np.full((ticks, 4), self.duty)
        if self.duties is not None:
            k = min(ticks, len(self.duties))
            out[:k] = np.clip(self.duties[:k], 0.0, 1.0)
        return out


@dataclass(frozen=True)
class ReachResult:
    """One start's local optimum: IPOPT's status, the kick [deg/s], the rest pressure
    [bar_g], the open fractions of the free ticks (horizon_ticks - held_ticks, 4) and the
    tail input (tail_steps,) [Delta p / p_bar]."""

    start: ReachStart
    status: str
    kick_deg_s: float
    rest_bar: float
    duties: np.ndarray
    tail_u: np.ndarray


def relaxed_plant(plant: PlantParams) -> PlantParams:
    """The plant without the valves' dead band (every open fraction in [0, 1] reachable)
    and without the end stops' spring and damper (moved to pi): the problem bounds
    |alpha| <= alpha_stop itself, so that no solution brakes the arm on a stop."""
    return plant.replace(**{"valve.a0": 0.0, "valve.a1": 0.0, "arm.alpha_stop": math.pi})


def tick_function(plant: PlantParams, step: StepConfig) -> ca.Function:
    """F(x (7,), h (history,), duty (4,)) -> (x+, h+): one 200 Hz tick of
    ``runtime.physics.plant.advance_tick_unrolled`` (averaged PWM) on the dynamic states
    [SI] and the Delta-p history [Pa], evaluated symbolically; the air masses, which feed
    nothing back, are dropped."""
    if step.pwm != "averaged":
        raise ValueError("the optimal control takes open fractions: use averaged PWM")
    x, xs = casadixp.symbols("x", DYNAMIC)
    h, hs = casadixp.symbols("h", step.history)
    d, ds = casadixp.symbols("duty", 4)
    full = casadixp.concatenate([xs, np.zeros((1, NX - DYNAMIC))], axis=-1)
    new = advance_tick_unrolled(
        plant, PlantState(full, hs, np.zeros((1, 4))), ds, step, xp=casadixp
    )
    out = casadixp.column(new.x)[:DYNAMIC]
    return ca.Function("tick", [x, h, d], [out, casadixp.column(new.dp_history)])


def rest_state(plant: PlantParams, step: StepConfig, rest_pa: float, kick: float) -> PlantState:
    """The balanced plant at rest, both bladders at ``rest_pa`` [Pa absolute], just kicked
    to beta' = ``kick`` [rad/s] (numpy)."""
    s = initial_state(plant, step, xp=np, p_a=rest_pa, p_b=rest_pa)
    x = s.x.copy()
    x[BETA_RATE] = kick
    return PlantState(x, s.dp_history, s.duty_prev)


def tail_model(plant: PlantParams, dt: float):
    """The tail: (A_d (4, 4), B_d (4,), w (4,), reach) of the linearised arm and pendulum
    sampled at ``dt`` (normalised units, input Delta p / p_bar), its unstable mode's left
    eigenvector w and the largest |w' x| bounded inputs bring back."""
    sys = linearize(plant)
    a = np.asarray(sys.A)
    b = np.asarray(sys.B)
    block = np.zeros((5, 5))
    block[:4, :4], block[:4, 4:] = a, b
    e = scipy.linalg.expm(block * dt)
    a_d, b_d = e[:4, :4], e[:4, 4]
    mu, left = np.linalg.eig(a_d.T)
    (i,) = np.flatnonzero(np.abs(mu) > 1.0)
    w = left[:, i].real
    reach = abs(w @ b_d) * input_range(plant) / (abs(mu[i].real) - 1.0)
    return a_d, b_d, w, reach


def input_range(plant: PlantParams) -> float:
    """Largest |Delta p| / p_bar the bladders hold: both between ambient and the source."""
    return (plant.supply.p_src - plant.gas.p0) / BAR


def mechanical_state(x):
    """(alpha, alpha', beta, beta') of a plant state [SI], normalised (Sec. III-C)."""
    idx = [ALPHA, ALPHA_RATE, BETA, BETA_RATE]
    return [x[i] / STATE_SCALE[j] for j, i in enumerate(idx)]


def kick_reach(
    plant: PlantParams, settings: ReachSettings, starts: list[ReachStart], *, max_iter: int = 300
) -> list[ReachResult]:
    """The largest kick from each start (see the module docstring); ``plant`` as simulated
    (its dead band is removed here)."""
    relaxed = relaxed_plant(plant)
    step = settings.step
    tick = tick_function(relaxed, step)
    stop = plant.arm.alpha_stop
    return [_solve(relaxed, stop, settings, step, tick, s, max_iter) for s in starts]


def continued(
    plant: PlantParams,
    settings: ReachSettings,
    start: ReachStart,
    stages: tuple[int, ...],
    *,
    max_iter: int = 300,
) -> list[ReachResult]:
    """Continuation in the horizon: solve over each of ``stages`` ticks (ascending, the
    last ``settings.horizon_ticks``; the terminal bounds on the last only), each started
    from the one before (its kick, rest pressure and open fractions). Returns every stage's
    result (the last answers the problem)."""
    if list(stages) != sorted(stages) or stages[-1] != settings.horizon_ticks:
        raise ValueError(f"stages {stages} must ascend to horizon_ticks {settings.horizon_ticks}")
    results = []
    for i, ticks in enumerate(stages):
        last = i == len(stages) - 1
        stage = dataclasses.replace(
            settings, horizon_ticks=ticks, terminal=settings.terminal if last else None
        )
        (result,) = kick_reach(plant, stage, [start], max_iter=max_iter)
        results.append(result)
        start = ReachStart(result.kick_deg_s, result.rest_bar, 0.0, result.duties)
    return results


def _solve(
    plant, stop: float, settings: ReachSettings, step, tick, start: ReachStart, max_iter
) -> ReachResult:
    n, held = settings.horizon_ticks, settings.held_ticks
    p0, p_src = plant.gas.p0, plant.supply.p_src
    opti = ca.Opti()
    kick = opti.variable()  # rad/s
    rest = opti.variable()  # bar_g
    xs = opti.variable(DYNAMIC, n + 1)  # in UNITS, pressures as gauge
    hs = opti.variable(step.history, n + 1)  # bar
    duty = opti.variable(4, n - held)
    units, offset = ca.DM(UNITS), ca.DM([p0, p0, 0, 0, 0, 0, 0])

    def si(k):
        return units * xs[:, k] + offset

    opti.subject_to(si(0) == ca.vertcat(p0 + BAR * rest, p0 + BAR * rest, 0, 0, 0, kick, 0))
    opti.subject_to(hs[:, 0] == 0)
    shut = ca.DM.zeros(4)
    for k in range(n):
        d = shut if k < held else duty[:, k - held]
        x_next, h_next = tick(si(k), BAR * hs[:, k], d)
        opti.subject_to(si(k + 1) == x_next)
        opti.subject_to(BAR * hs[:, k + 1] == h_next)
        opti.subject_to(opti.bounded(-stop, xs[2, k + 1], stop))
        opti.subject_to(opti.bounded(-FALL, xs[4, k + 1], FALL))
    opti.subject_to(opti.bounded(0, duty, 1))
    opti.subject_to(opti.bounded(0, rest, (p_src - p0) / BAR))
    end = mechanical_state(si(n))
    if settings.terminal is not None:
        for value, bound, scale in zip(end, settings.terminal, STATE_SCALE, strict=True):
            opti.subject_to(opti.bounded(-bound / scale, value, bound / scale))
    tail_u = _tail(opti, plant, stop, settings, end)
    opti.minimize(-kick)
    _initial_guess(opti, plant, settings, step, tick, start, (kick, rest, xs, hs, duty))
    opti.solver("ipopt", {"print_time": False}, {"max_iter": max_iter, "print_level": 0})
    try:
        sol = opti.solve()
        status = sol.stats()["return_status"]
        value = sol.value
    except RuntimeError:
        status = opti.stats()["return_status"]
        value = opti.debug.value
    return ReachResult(
        start=start,
        status=status,
        kick_deg_s=math.degrees(float(value(kick))),
        rest_bar=float(value(rest)),
        duties=np.asarray(value(duty)).T.reshape(n - held, 4),
        tail_u=np.atleast_1d(np.asarray(value(tail_u), float)).reshape(-1),
    )


def _tail(opti: ca.Opti, plant: PlantParams, stop: float, settings: ReachSettings, x_end):
    """The linear tail's constraints on the normalised end state ``x_end``; its input."""
    a_d, b_d, w, reach = tail_model(plant, settings.tail_dt)
    m, u_max = settings.tail_steps, input_range(plant)
    u = opti.variable(m)
    x = opti.variable(4, m + 1)
    opti.subject_to(opti.bounded(-u_max, u, u_max))
    opti.subject_to(x[:, 0] == ca.vertcat(*x_end))
    alpha_max = stop / STATE_SCALE[0]
    for j in range(m):
        opti.subject_to(x[:, j + 1] == ca.DM(a_d) @ x[:, j] + ca.DM(b_d) * u[j])
    opti.subject_to(opti.bounded(-alpha_max, x[0, 1:], alpha_max))
    z = ca.DM(w).T @ x[:, m]
    opti.subject_to(opti.bounded(-reach, z, reach))
    return u


def _initial_guess(opti, plant, settings: ReachSettings, step, tick, start: ReachStart, v):
    """The start's guess, the states rolled out from it (consistent shooting nodes)."""
    kick, rest, xs, hs, duty = v
    n, held = settings.horizon_ticks, settings.held_ticks
    k0, p_rest = math.radians(start.kick_deg_s), plant.gas.p0 + BAR * start.rest_bar
    s = rest_state(plant, step, p_rest, k0)
    x, h = s.x[:DYNAMIC], s.dp_history
    offset = np.array([plant.gas.p0, plant.gas.p0, 0, 0, 0, 0, 0])
    guess = start.guess(n - held)
    for k in range(n + 1):
        opti.set_initial(xs[:, k], (x - offset) / UNITS)
        opti.set_initial(hs[:, k], h / BAR)
        if k == n:
            break
        d = np.zeros(4) if k < held else guess[k - held]
        out = tick(x, h, d)
        x, h = np.asarray(out[0]).ravel(), np.asarray(out[1]).ravel()
    opti.set_initial(kick, k0)
    opti.set_initial(rest, start.rest_bar)
    opti.set_initial(duty, guess.T)


def replay(
    plant: PlantParams, settings: ReachSettings, result: ReachResult, *, substeps: int | None = None
) -> dict:
    """An independent check of one result: the numpy plant (``advance_tick_unrolled``, the
    dead band removed) driven by the result's open fractions from its kick, and the tail as
    a scipy LP (HiGHS) from the state it ends in. Returns the largest |alpha| and |beta|
    [deg] over the phase's sub-steps (the NLP bounds alpha at the ticks only: a little
    more is the stop's spring met between two ticks), the state it ends in and whether the
    tail LP is feasible from there; ``substeps``: integrate finer than the problem did."""
    relaxed = relaxed_plant(plant)
    step = settings.step if substeps is None else step_config(substeps)
    s = rest_state(
        relaxed, step, relaxed.gas.p0 + BAR * result.rest_bar, math.radians(result.kick_deg_s)
    )
    alpha = beta = 0.0
    for k in range(settings.horizon_ticks):
        d = np.zeros(4) if k < settings.held_ticks else result.duties[k - settings.held_ticks]
        d = np.clip(d, 0.0, 1.0)
        for j in range(step.substeps):  # advance_tick_unrolled, watching every sub-step
            s = plant_substep(relaxed, s, d, j, step, xp=np)
            alpha, beta = max(alpha, abs(s.x[ALPHA])), max(beta, abs(s.x[BETA]))
        s = end_tick(s, d)
    end = np.array(mechanical_state(s.x))
    return {
        "alpha_max_deg": math.degrees(alpha),
        "beta_max_deg": math.degrees(beta),
        "end_deg": [
            round(float(math.degrees(v * c)), 2) for v, c in zip(end, STATE_SCALE, strict=True)
        ],
        "tail_feasible": tail_feasible(relaxed, plant.arm.alpha_stop, settings, end),
    }


def tail_feasible(
    plant: PlantParams, stop: float, settings: ReachSettings, x_end: np.ndarray
) -> bool:
    """The tail (see the module docstring) from the normalised end state ``x_end`` (4,),
    with the arm inside +-``stop`` [rad]: the linear LP of
    :func:`synthesis.reachability.impulse_bound` (scipy HiGHS) along the direction of
    ``x_end``, whose feasible sizes are an interval from 0 (convexity): feasible iff it
    reaches size 1."""
    a_d, b_d, _, _ = tail_model(plant, settings.tail_dt)
    unit = np.zeros(4)
    unit[BETA_RATE_STATE] = STATE_SCALE[BETA_RATE_STATE]
    size = impulse_bound(
        a_d, b_d[:, None], state=BETA_RATE_STATE, u_max=input_range(plant), du_max=math.inf,
        alpha_max=stop, steps=settings.tail_steps, entry=np.outer(x_end, unit),
    )  # fmt: skip
    return size >= 1.0 - 1e-7  # the NLP's constraint tolerance


DEFAULT_STARTS = (  # kick [deg/s], rest pressure [bar_g], constant open fraction
    ReachStart(150.0, 0.0, 0.0),
    ReachStart(250.0, 1.0, 0.1),
    ReachStart(200.0, 2.0, 0.0),
)
# end of the nonlinear phase: |alpha| <= 30 deg, |alpha'| <= 60 deg/s, |beta| <= 5 deg,
# |beta'| <= 60 deg/s, where the linearised tail is accurate
DEFAULT_TERMINAL = tuple(math.radians(v) for v in (30.0, 60.0, 5.0, 60.0))
FIRST_STAGE_TICKS = 40  # 0.2 s: the first continuation stage, the kick's catch


def _holds(check: dict) -> bool:
    """A replay stays up, ends inside the terminal bounds (to 1e-3 deg) with a feasible tail."""
    inside = all(
        abs(v) <= b + 1e-3
        for v, b in zip(check["end_deg"], map(math.degrees, DEFAULT_TERMINAL), strict=True)
    )
    return check["tail_feasible"] and check["beta_max_deg"] < math.degrees(FALL) and inside


def study_reach(
    study, spec, *, horizon_s: float, substeps: int, starts=DEFAULT_STARTS, max_iter: int = 300
) -> dict:
    """The valve-level reachability of an envelope study's kick (``synthesis.envelope``):
    the information delay of its loop (:func:`synthesis.envelope.kick_timing`: the blind
    outer ticks and the compute delay, in 200 Hz ticks), a nonlinear phase of
    ``horizon_s`` [s] ending inside :data:`DEFAULT_TERMINAL`, each start continued from
    0.2 s (:func:`continued`) and replayed on the numpy plant with the problem's
    integration and with twice as many sub-steps. Returns plain data: settings, one row
    per start, the largest kick whose replay holds (None when none does)."""
    from synthesis.envelope import kick_timing
    from synthesis.evaluate import loop_config

    baseline = next(c for c in study.candidates if c.name == spec.baseline)
    timing, config = kick_timing(study, baseline), loop_config(study)
    held = timing.held * config.outer_every + config.compute_delay_ticks
    ticks = int(round(horizon_s * config.step.tick_rate))
    settings = ReachSettings(
        held_ticks=held, horizon_ticks=ticks, substeps=substeps, terminal=DEFAULT_TERMINAL
    )
    stages = tuple(sorted({min(FIRST_STAGE_TICKS, ticks), ticks}))
    rows = []
    for start in starts:
        result = continued(study.plant, settings, start, stages, max_iter=max_iter)[-1]
        check = replay(study.plant, settings, result)
        rows.append(
            {
                "start": {"kick_deg_s": start.kick_deg_s, "rest_bar_g": start.rest_bar,
                          "duty": start.duty},
                "status": result.status,
                "kick_deg_s": result.kick_deg_s,
                "rest_bar_g": result.rest_bar,
                "replay": check,
                "replay_finer": replay(study.plant, settings, result, substeps=2 * substeps),
                "holds": result.status == "Solve_Succeeded" and _holds(check),
            }
        )  # fmt: skip
    held_rows = [r["kick_deg_s"] for r in rows if r["holds"]]
    return {
        "plant": "the study's nominal plant, dead band and end stops removed (|alpha| bounded "
        "at every tick instead), averaged PWM, open fractions free in [0, 1] per 200 Hz tick",
        "blind_ticks": held,
        "horizon_s": horizon_s,
        "substeps": substeps,
        "terminal_deg": [math.degrees(v) for v in DEFAULT_TERMINAL],
        "tail_s": settings.tail_steps * settings.tail_dt,
        "starts": rows,
        "kick_deg_s": max(held_rows) if held_rows else None,
        "note": "IPOPT local optima: each a kick some valve sequence brings back on this "
        "model (replayed), not a proof that no larger kick can be",
    }
