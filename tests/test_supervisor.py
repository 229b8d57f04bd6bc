"""The supervisor state machine (runtime.supervisor)."""

import dataclasses
import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.errors import ConfigError, SafetyError
from runtime.io.protocol import CommandFlags
from runtime.supervisor import (
    BLADDER_RATING,
    Mode,
    SensorValues,
    SupervisorConfig,
    SupervisorInput,
    Trip,
    command_flags,
    disarm,
    init,
    rearm,
    safe_duties,
    select_duties,
    update,
)

CFG = SupervisorConfig()
P0 = CFG.p0
NOMINAL = SensorValues(
    p_src=4.013e5, p_a=1.5e5, p_b=1.5e5, temperature=293.15, alpha=0.0, beta=0.01
)
rng = np.random.default_rng(0)


def noisy(**overrides):
    """A fresh sample with sensor noise (real readings are never bit-identical)."""
    base = dataclasses.asdict(NOMINAL) | overrides
    for name in ("p_a", "p_b", "p_src"):
        if name not in overrides:
            base[name] += 200.0 * rng.standard_normal()
    return SensorValues(**base)


def armed(config=CFG, tick=0):
    state = update(config, init(config), SupervisorInput(tick=tick, sensors=noisy()))
    return rearm(config, state, tick=tick)


def step(state, tick, sensors="noisy", config=CFG, **kwargs):
    sample = noisy() if sensors == "noisy" else sensors
    return update(config, state, SupervisorInput(tick=tick, sensors=sample, **kwargs))


def assert_safe(state):
    assert state.mode in (Mode.CLOSED, Mode.VENT, Mode.TRIPPED)
    assert state.duties[0] == 0.0 and state.duties[2] == 0.0  # inlets closed


# --- arming ---------------------------------------------------------------------------------


def test_starts_disarmed_and_rearm_is_explicit():
    state = init(CFG)
    assert state.mode is Mode.VENT
    for k in range(3):
        state = step(state, k)
        assert state.mode is Mode.VENT and state.duties == (0.0, 1.0, 0.0, 1.0)  # venting
    state = rearm(CFG, state, tick=3)
    assert state.mode is Mode.ARMED
    assert step(state, 4).mode is Mode.ARMED
    with pytest.raises(SafetyError, match="armed"):
        rearm(CFG, state, tick=5)


def test_rearm_refuses_without_fresh_sensors_or_while_a_limit_is_violated():
    state = update(CFG, init(CFG), SupervisorInput(tick=0, sensors=None))
    with pytest.raises(SafetyError, match="fresh"):
        rearm(CFG, state, tick=0)
    state = step(init(CFG), 1, noisy(alpha=1.0))
    assert state.mode is Mode.TRIPPED and state.reason is Trip.ALPHA_RANGE
    state = step(state, 2, noisy(alpha=1.0))
    with pytest.raises(SafetyError, match="alpha_range"):
        rearm(CFG, state, tick=2)


# --- every trip condition --------------------------------------------------------------------

TRIP_CASES = [
    (dict(p_a=4.01e5), Trip.OVERPRESSURE),
    (dict(p_b=4.2e5), Trip.OVERPRESSURE),
    (dict(p_src=4.6e5), Trip.SOURCE_OVERPRESSURE),
    (dict(p_a=0.3e5), Trip.PRESSURE_IMPLAUSIBLE),
    (dict(temperature=350.0), Trip.TEMPERATURE),
    (dict(alpha=-0.9), Trip.ALPHA_RANGE),
    (dict(beta=0.4), Trip.BETA_RANGE),
    (dict(p_a=math.nan), Trip.NON_FINITE),
    (dict(p_src=math.inf), Trip.NON_FINITE),
    (dict(temperature=math.nan), Trip.NON_FINITE),
    (dict(alpha=math.nan), Trip.NON_FINITE),
    (dict(beta=-math.inf), Trip.NON_FINITE),
]


@pytest.mark.parametrize(("overrides", "reason"), TRIP_CASES)
def test_each_sample_limit_trips_in_the_same_tick_and_latches(overrides, reason):
    state = armed()
    for k in range(1, 5):
        state = step(state, k)
        assert state.mode is Mode.ARMED
    state = step(state, 5, noisy(**overrides))
    assert state.mode is Mode.TRIPPED and state.reason is reason and state.trip_tick == 5
    assert_safe(state)
    assert state.detail  # says which value tripped
    for k in range(6, 30):  # conditions clear: still tripped
        state = step(state, k)
        assert state.mode is Mode.TRIPPED and state.reason is reason
    state = rearm(CFG, state, tick=30)
    assert step(state, 31).mode is Mode.ARMED


def test_just_inside_the_limits_does_not_trip():
    state = armed()
    inside = noisy(
        p_a=CFG.p_max - 1.0, p_b=CFG.p_min + 1.0, alpha=CFG.alpha_max * 0.999, beta=-0.34
    )
    assert step(state, 1, inside).mode is Mode.ARMED


def test_nan_gives_the_safe_state_within_one_tick_and_vents_the_unknown_bladder():
    state = armed()
    state = step(state, 1, noisy(p_a=math.nan, p_b=P0 + 100.0))
    assert state.mode is Mode.TRIPPED and state.reason is Trip.NON_FINITE
    assert state.duties == (0.0, 1.0, 0.0, 0.0)  # A unknown: exhaust held open; B at ambient
    # an authenticated frame the bridge dropped for its content (SensorPoll.invalid) trips
    # at once too, as sensor_invalid (docs/protocol.md), whatever was wrong in it
    state = step(armed(), 1, None, sensor_invalid=True, invalid_detail="non_finite")
    assert state.reason is Trip.SENSOR_INVALID and "non_finite" in state.detail
    assert state.duties == (0.0, 1.0, 0.0, 1.0)


@pytest.mark.parametrize("what", ["flags", "reserved", "non_finite"])
def test_an_invalid_authenticated_frame_trips_sensor_invalid_not_non_finite(what):
    state = step(armed(), 1, None, sensor_invalid=True, invalid_detail=what)
    assert state.mode is Mode.TRIPPED and state.reason is Trip.SENSOR_INVALID
    assert Trip.SENSOR_INVALID.value == "sensor_invalid" and what in state.detail


def test_a_device_that_stops_following_trips_after_the_documented_lag():
    assert CFG.follow_lag_ticks == 8  # 40 ms: docs/protocol.md, host behaviour
    state = armed()
    for k in range(1, 20):
        state = step(state, k, device_lag_ticks=min(k, CFG.follow_lag_ticks))
        assert state.mode is Mode.ARMED
    state = step(state, 20, device_lag_ticks=CFG.follow_lag_ticks + 1)
    assert state.reason is Trip.DEVICE_NOT_FOLLOWING and "9 ticks" in state.detail
    # disarmed (VENT): the host commands no ARM, nothing to follow
    vent = step(init(CFG), 1, device_lag_ticks=100)
    assert vent.mode is Mode.VENT


def test_a_device_protocol_fault_trips_device_fault():
    state = step(armed(), 1, device_fault="device time_ns 5 not after the previous frame's 9")
    assert state.reason is Trip.DEVICE_FAULT and "time_ns" in state.detail


def test_first_reason_is_kept_while_tripped():
    state = step(armed(), 1, noisy(beta=0.5))
    state = step(state, 2, noisy(p_a=4.3e5))
    assert state.reason is Trip.BETA_RANGE and state.trip_tick == 1


@pytest.mark.parametrize("norm", [2.01, 1e6, math.nan, math.inf])
def test_estimator_divergence_trips(norm):
    state = step(armed(), 1, estimator_norm=1.99)
    assert state.mode is Mode.ARMED
    state = step(state, 2, estimator_norm=norm)
    assert state.reason is Trip.ESTIMATOR_DIVERGED


def test_overruns_trip_at_k_of_the_last_m_ticks():
    state = armed()
    overrun_ticks = {3, 10}  # two of twenty: fine
    for k in range(1, 40):
        state = step(state, k, overrun=k in overrun_ticks)
    assert state.mode is Mode.ARMED
    state = armed()
    for k in range(1, 100):  # one overrun every 11 ticks: never 3 within 20
        state = step(state, k, overrun=k % 11 == 0)
    assert state.mode is Mode.ARMED
    state = armed()
    for k, flag in zip(range(100, 110), [1, 0, 0, 0, 0, 1, 0, 0, 0, 1], strict=True):
        state = step(state, k, overrun=bool(flag))
    assert state.reason is Trip.OVERRUNS and state.trip_tick == 109


def test_stuck_pressure_sensor_trips_only_while_flow_is_commanded():
    frozen = noisy(p_a=2.0e5)
    filling = (0.5, 0.0, 0.0, 0.0)
    state = armed()
    for k in range(1, 40):  # identical readings, but no valve commands flow: no trip
        state = step(state, k, frozen, duties=(0.0, 0.0, 0.0, 0.0))
    assert state.mode is Mode.ARMED
    state = armed()
    for k in range(1, 40):  # changing readings with flow: no trip
        state = step(state, k, duties=filling)
    assert state.mode is Mode.ARMED
    state = armed()
    for k in range(1, CFG.stuck_ticks + 5):  # identical with the inlet open
        state = step(state, k, dataclasses.replace(frozen, p_src=4.0e5 + k), duties=filling)
        if state.mode is not Mode.ARMED:
            break
    assert state.reason is Trip.STUCK_SENSOR
    assert k == CFG.stuck_ticks + 1  # the first frozen reading, then N repeats of it


def test_stuck_detection_also_sees_the_exhaust():
    frozen = noisy(p_b=2.0e5)
    state = armed()
    for k in range(1, CFG.stuck_ticks + 2):
        state = step(state, k, frozen, duties=(0.0, 0.0, 0.0, 0.6))
    assert state.reason is Trip.STUCK_SENSOR and "p_b" in state.detail


def test_device_latched_status_trips_after_the_grace_period():
    state = armed(tick=0)
    for k in range(1, CFG.device_grace_ticks):  # frames made before the device saw us
        state = step(state, k, device_latched=True)
        assert state.mode is Mode.ARMED
    state = step(state, CFG.device_grace_ticks, device_latched=True)
    assert state.reason is Trip.DEVICE_LATCHED


# --- sensor timeout ladder -------------------------------------------------------------------


def test_sensor_timeout_ladder_hold_closed_vent():
    state = armed()
    modes = []
    for k in range(1, 8):
        state = step(state, k, None)
        modes.append(state.mode)
        if state.mode is Mode.CLOSED:
            assert state.duties == (0.0, 0.0, 0.0, 0.0)
    assert modes == [Mode.HOLD, Mode.CLOSED, Mode.CLOSED, Mode.CLOSED] + [Mode.TRIPPED] * 3
    assert state.reason is Trip.SENSOR_TIMEOUT and state.trip_tick == 5
    assert state.duties == (0.0, 1.0, 0.0, 1.0)  # pressures unknown: both exhausts open
    assert step(state, 8).mode is Mode.TRIPPED  # latched when sensors return


def test_ladder_recovers_before_the_fifth_missing_period():
    state = armed()
    for k in range(1, 5):
        state = step(state, k, None)
    assert state.mode is Mode.CLOSED
    state = step(state, 5)
    assert state.mode is Mode.ARMED and state.missing == 0
    assert step(step(armed(), 1, None), 2).mode is Mode.ARMED  # HOLD -> ARMED


def test_select_duties_and_command_flags_per_mode():
    state = armed()
    ctrl, prev = (0.3, 0.0, 0.1, 0.0), (0.2, 0.0, 0.2, 0.0)
    assert select_duties(state, controller=ctrl, previous=prev) == ctrl
    hold = step(state, 1, None)
    assert select_duties(hold, controller=ctrl, previous=prev) == prev
    closed = step(hold, 2, None)
    assert select_duties(closed, controller=ctrl, previous=prev) == (0.0,) * 4
    flags = {m: command_flags(m) for m in Mode}
    assert flags == {
        Mode.ARMED: CommandFlags.ARM,
        Mode.HOLD: CommandFlags.ARM,
        Mode.CLOSED: CommandFlags.CLOSED,
        Mode.VENT: CommandFlags.VENT,
        Mode.TRIPPED: CommandFlags.VENT,
    }


def test_disarm_vents_without_erasing_a_trip():
    state = disarm(armed())
    assert state.mode is Mode.VENT and state.reason is None
    tripped = step(armed(), 1, noisy(beta=1.0))
    assert disarm(tripped) is tripped


# --- the safe state ---------------------------------------------------------------------------


def test_safe_duties_rules():
    assert safe_duties(Mode.CLOSED, 3e5, 3e5, P0)[0] == (0.0, 0.0, 0.0, 0.0)
    assert safe_duties(Mode.VENT, 3e5, P0, P0)[0] == (0.0, 1.0, 0.0, 0.0)
    assert safe_duties(Mode.TRIPPED, P0 + 1.9e3, P0 + 2.1e3, P0)[0] == (0.0, 0.0, 0.0, 1.0)
    # hysteresis: an open exhaust stays open down to p0 + close margin
    assert safe_duties(Mode.VENT, P0 + 1e3, P0 + 1e3, P0, exhaust_open=(True, False))[0] == (
        0.0, 1.0, 0.0, 0.0,
    )  # fmt: skip
    assert safe_duties(Mode.VENT, None, math.nan, P0)[0] == (0.0, 1.0, 0.0, 1.0)
    with pytest.raises(ConfigError):
        safe_duties(Mode.ARMED, P0, P0, P0)


def _vent_run(p_a0, p_b0, seed, ticks=200, sigma=200.0, tau=0.03):
    """Closed loop of the vent sequence on a first-order bladder discharge with noise."""
    gen = np.random.default_rng(seed)
    state = step(armed(), 1, noisy(beta=1.0))  # trip
    p = np.array([p_a0, p_b0])
    history = []
    for k in range(2, ticks):
        exhaust = np.array([state.duties[1], state.duties[3]])
        p = P0 + (p - P0) * np.exp(-exhaust * 0.005 / tau)
        measured = p + sigma * gen.standard_normal(2)
        state = step(state, k, noisy(p_a=measured[0], p_b=measured[1], beta=1.0))
        history.append((state.duties, p.copy()))
    return history


@settings(derandomize=True, max_examples=60, deadline=None)
@given(
    p_a0=st.floats(P0 - 5e3, 4.0e5),
    p_b0=st.floats(P0 - 5e3, 4.0e5),
    seed=st.integers(0, 2**16),
)
def test_vent_never_pulses_a_valve_and_ends_all_closed(p_a0, p_b0, seed):
    history = _vent_run(p_a0, p_b0, seed)
    duties = np.array([d for d, _ in history])
    assert np.all(duties[:, [0, 2]] == 0.0)  # inlets closed throughout
    assert set(np.unique(duties)) <= {0.0, 1.0}  # open or closed, never a PWM duty
    for col in (1, 3):
        switches = np.count_nonzero(np.diff(duties[:, col]))
        assert switches <= 2  # opens at most once and closes once: no chatter near ambient
    assert np.all(duties[-1] == 0.0)  # at ambient: all closed, no flow possible
    for d, p in history:  # an exhaust is never open on a bladder already at ambient
        for col, pi in ((1, p[0]), (3, p[1])):
            if d[col] == 1.0:
                assert pi > P0


def test_update_is_cheap():
    state = armed()
    costs = []
    for k in range(1, 2001):
        sample = noisy()
        t = time.perf_counter()
        state = update(CFG, state, SupervisorInput(tick=k, sensors=sample, estimator_norm=0.3))
        costs.append(time.perf_counter() - t)
    costs.sort()
    print(f"supervisor update: median {costs[1000] * 1e6:.1f} us, p99 {costs[1980] * 1e6:.1f} us")
    assert state.mode is Mode.ARMED and costs[1000] < 5e-4


# --- configuration ---------------------------------------------------------------------------


def test_default_limit_is_below_the_rating_under_either_reading():
    assert CFG.p_max < 4.5e5 < BLADDER_RATING
    assert BLADDER_RATING == pytest.approx(5.51325e5)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(p_max=6e5),
        dict(p_max=9e4),
        dict(close_after=5, vent_after=5),
        dict(overrun_k=5, overrun_m=4),
        dict(overrun_m=65),
        dict(alpha_max=math.nan),
        dict(stuck_ticks=2.5),
        dict(vent_open_margin=100.0),
        dict(p_min=True),
        dict(follow_lag_ticks=0),
    ],
)
def test_bad_config_is_refused_naming_the_key(kwargs):
    with pytest.raises(ConfigError, match="supervisor\\."):
        SupervisorConfig(**kwargs)


def test_config_from_mapping_rejects_unknown_keys():
    assert SupervisorConfig.from_mapping({"p_max": 3.5e5}).p_max == 3.5e5
    with pytest.raises(ConfigError, match="supervisor.p_maxx"):
        SupervisorConfig.from_mapping({"p_maxx": 3.5e5})
