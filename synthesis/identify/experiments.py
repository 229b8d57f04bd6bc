"""The identification experiments run on the simulated plant, so that every fit can be
checked against known truth: the static valve flow test (Sec. III-A) with the plant's own
valve functions, and the arm driven by a Newman-phase multisine in Delta p (Sec. III-B)
through the jax rollout with the ideal actuator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.errors import ConfigError
from runtime.physics.params import PlantParams
from runtime.physics.plant import ALPHA, StepConfig
from runtime.physics.valve import averaged_open_fraction, iso6358_flow, resolved_open_fraction
from runtime.units import BAR
from synthesis.identify.arm import MIN_LINES, crest_factor
from synthesis.identify.data import ArmData, ValveData

# Paper Sec. III-A / Fig. 4: duty steps of 0.01 for small duty, 0.1 above 0.2.
PAPER_DUTIES = np.concatenate([np.arange(1, 21) / 100.0, np.arange(3, 11) / 10.0])
# Source pressures of the simulated valve experiment [Pa gauge]: 0.2 ... 3 bar in 0.1 bar
# (the paper gives none; finer steps pin b down better in noise, see the README).
VALVE_SOURCE_GAUGE = np.arange(2, 31) * 0.1 * BAR
MDOT_SIGMA = 1.0e-5  # kg/s, assumed flow-meter noise (0.2 % of the 3 bar full-open flow)


def simulate_valve_experiment(
    params: PlantParams,
    *,
    duties: np.ndarray = PAPER_DUTIES,
    source_gauge: np.ndarray = VALVE_SOURCE_GAUGE,
    pwm: str = "resolved",
    noise: bool = True,
    seed: int = 0,
) -> ValveData:
    """Static flow test of one plant valve (Sec. III-A): outlet at ambient, the source set to
    each of ``source_gauge`` [Pa gauge], every duty of ``duties`` held for one PWM period.

    The mean flow over the period is the plant's ISO 6358 flow times its open fraction:
    ``resolved`` integrates the pulse with its switching delay (steady PWM: the previous
    period had the same duty), ``averaged`` uses eq. (3) directly. With ``noise`` the
    pressures carry the sensor noise of ``params.sensors`` and the flow MDOT_SIGMA.
    Returns (n_duties * n_pressures,) samples.
    """
    v, gas = params.valve, params.gas
    dc, p_g = (a.ravel() for a in np.meshgrid(duties, source_gauge))
    p_up, p_down = p_g + gas.p0, np.full_like(p_g, gas.p0)
    mdot_f0 = iso6358_flow(p_up, p_down, v.C, v.b, v.r_lam, gas, xp=np)
    if pwm == "resolved":
        fraction = resolved_open_fraction(dc, dc, mdot_f0, 0.0, 1.0 / v.f_pwm, v, xp=np)
    elif pwm == "averaged":
        fraction = averaged_open_fraction(dc, mdot_f0, v, xp=np)
    else:
        raise ConfigError("pwm", f"{pwm!r} is not 'resolved' or 'averaged'")
    mdot = fraction * mdot_f0
    if noise:
        rng = np.random.default_rng(seed)
        sigma = params.sensors.pressure_sigma
        p_up = p_up + sigma * rng.standard_normal(p_up.shape)
        p_down = p_down + sigma * rng.standard_normal(p_down.shape)
        mdot = mdot + MDOT_SIGMA * rng.standard_normal(mdot.shape)
    return ValveData(dc=dc, p_up=p_up, p_down=p_down, mdot=mdot)


@dataclass(frozen=True)
class Multisine:
    """A periodic sum of cosines with Newman phases, sampled over one period.

    freqs: (N,) line frequencies [Hz] (multiples of 1/period); phases: (N,) [rad],
    phi_k = pi k^2 / N; signal: (M,) one period at ``sample_rate`` [Pa]; crest_factor:
    max |signal| / rms(signal) [-].
    """

    period: float
    sample_rate: float
    freqs: np.ndarray
    phases: np.ndarray
    signal: np.ndarray
    crest_factor: float


def newman_multisine(
    *,
    f_min: float = 0.1,
    f_max: float = 4.0,
    period: float = 10.0,
    sample_rate: float = 200.0,
    peak: float = 0.3 * BAR,
) -> Multisine:
    """Flat-spectrum multisine on every line k/period in [f_min, f_max] Hz, Newman phases,
    scaled to the ``peak`` [Pa] of its samples (one period, period * sample_rate samples).

    The default 0.3 bar keeps the reference arm clear of its end stops, which would bias
    the fit of eq. (4) even without friction; smaller peaks let the joint friction weigh
    more (the measured margins are in the README).
    """
    n_samples = round(period * sample_rate)
    if abs(n_samples - period * sample_rate) > 1e-9 * n_samples:
        raise ConfigError("period", f"{period} s is not a whole number of samples")
    harmonics = np.arange(math.ceil(f_min * period - 1e-9), math.floor(f_max * period + 1e-9) + 1)
    harmonics = harmonics[harmonics > 0]
    if harmonics.size < MIN_LINES:
        raise ConfigError(
            "fmin", f"{harmonics.size} lines in [{f_min}, {f_max}] Hz; need >= {MIN_LINES}"
        )
    k = np.arange(1, harmonics.size + 1)
    phases = np.pi * k**2 / harmonics.size
    t = np.arange(n_samples) / sample_rate
    freqs = harmonics / period
    signal = np.cos(2.0 * np.pi * freqs[:, None] * t[None, :] + phases[:, None]).sum(axis=0)
    signal *= peak / np.max(np.abs(signal))
    return Multisine(period, sample_rate, freqs, phases, signal, crest_factor(signal))


def simulate_arm_experiment(
    params: PlantParams,
    excitation: Multisine,
    *,
    n_periods: int = 13,
    config: StepConfig | None = None,
    noise: bool = True,
    seed: int = 0,
) -> ArmData:
    """The arm driven by the ideal actuator (Delta p imposed) with the multisine repeated
    ``n_periods`` times, from rest, with the plant's friction and end stops (jax rollout).

    As in the paper the pendulum is detached: eq. (5) has no back-coupling, so alpha does
    not depend on it, but the plant's pendulum would fall from upright and spin out of the
    rollout's envelope. It is made massless (m2 scaled by 1e-9) and laid flat (beta =
    pi/2), where neither the coupling (cos beta) nor the centrifugal term (sin 2 beta)
    moves it. The tick rate of ``config`` must equal the multisine's sample rate. With
    ``noise`` the recorded Delta p carries two pressure sensors' noise and alpha the mocap
    noise (no mocap latency: a real log's T includes it). Returns n_periods * M + 1
    samples.

    Raises:
        ConfigError: the rates differ, or the rollout failed (non-finite or diverged).
    """
    import jax
    import jax.numpy as jnp

    from synthesis.simulate import STATUS_NAMES, STATUS_OK, initial_state_jax, rollout

    config = config or StepConfig()
    if config.tick_rate != excitation.sample_rate:
        raise ConfigError("tick_rate", "the multisine must be sampled at the tick rate")
    dp = np.concatenate([np.tile(excitation.signal, n_periods), excitation.signal[:1]])
    detached = params.replace(**{"pendulum.m2": params.pendulum.m2 * 1e-9})

    def run(p, drive):
        state0 = initial_state_jax(p, config, beta=0.5 * np.pi)
        return rollout(p, state0, drive, config, ideal_actuator=True)

    result = jax.jit(run)(detached, jnp.asarray(dp))
    if int(result.status) != STATUS_OK:
        raise ConfigError(
            "simulate",
            f"arm rollout {STATUS_NAMES[int(result.status)]} at tick {int(result.failed_tick)}",
        )
    t = np.arange(dp.size) / config.tick_rate
    alpha = np.asarray(result.x)[:, ALPHA]
    if noise:
        rng = np.random.default_rng(seed)
        s = params.sensors
        dp = dp + math.sqrt(2.0) * s.pressure_sigma * rng.standard_normal(dp.shape)
        alpha = alpha + s.mocap_sigma * rng.standard_normal(alpha.shape)
    return ArmData(t=t, dp=dp, alpha=alpha)


def negligible_friction(params: PlantParams) -> PlantParams:
    """The plant with joint friction 1e6 times below the reference (LuGre kept, inert)."""
    f = params.friction
    return params.replace(
        **{"friction.Fs": f.Fs * 1e-6, "friction.Fc": f.Fc * 1e-6, "friction.sigma1": 0.0}
    )
