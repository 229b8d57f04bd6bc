"""Open-loop scenario files (TOML) for ``synthesize simulate``.

A scenario names the plant parameter file, the integration settings, the initial state
and an open-loop input: four valve duty waveforms at 200 Hz, or an imposed Delta p
("ideal actuator"). Everything is validated before any simulation; errors name the key.
Every quantity carries its unit (``{ value = ..., unit = "..." }``; the Delta p offset and
amplitude ``{ value = [x], unit = "bar" }``); duties are plain numbers in [0, 1]. Values a
plant cannot hold are refused: a bladder pressure at or below 0 Pa absolute or above the
supply, an arm angle beyond its end stops, a Delta p beyond what the supply can make.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.errors import ConfigError
from runtime.physics.params import PlantParams, load_params
from runtime.physics.plant import PWM_MODES, StepConfig
from synthesis.config import (
    get_choice,
    get_integer,
    get_quantity,
    get_quantity_list,
    get_table,
    get_vector,
    read_config,
)

WAVEFORMS = ("constant", "sine", "square")
INPUT_KINDS = ("duty", "dp")


@dataclass(frozen=True)
class Scenario:
    """A validated open-loop scenario (SI units)."""

    params: PlantParams
    config: StepConfig
    duration: float  # s
    seed: int
    alpha0: float  # rad
    beta0: float  # rad
    p_a0: float  # Pa absolute
    p_b0: float  # Pa absolute
    kind: str  # "duty" or "dp"
    waveform: str
    offset: np.ndarray  # (4,) duty, or (1,) Pa for dp
    amplitude: np.ndarray
    frequency: float  # Hz

    @property
    def n_ticks(self) -> int:
        return int(round(self.duration * self.config.tick_rate))

    def drive(self) -> np.ndarray:
        """Duties (n_ticks, 4) or imposed Delta p at tick boundaries (n_ticks + 1,) [Pa]."""
        n = self.n_ticks + (1 if self.kind == "dp" else 0)
        t = np.arange(n) / self.config.tick_rate
        phase = 2.0 * np.pi * self.frequency * t
        shape = {
            "constant": np.zeros_like(t),
            "sine": np.sin(phase),
            "square": np.sign(np.sin(phase)),
        }
        wave = self.offset[None, :] + self.amplitude[None, :] * shape[self.waveform][:, None]
        if self.kind == "duty":
            return np.clip(wave, 0.0, 1.0)
        return wave[:, 0]


def scenario_from_mapping(data: dict, *, base_dir: Path) -> Scenario:
    """Validate a parsed scenario mapping (see ``studies/scenarios/*.toml``)."""
    extra = set(data) - {"scenario", "initial", "input"}
    if extra:
        raise ConfigError(sorted(extra)[0], "unknown table; allowed: scenario, initial, input")
    sc = get_table(data, "scenario", {"params", "duration", "pwm", "substeps", "seed"})
    params_ref = sc.get("params", "reference")
    if not isinstance(params_ref, str) or not params_ref:
        raise ConfigError("scenario.params", "expected 'reference' or a path to a parameter file")
    params = load_params(None if params_ref == "reference" else base_dir / params_ref)
    duration = get_quantity(sc, "scenario", "duration", "s")
    if not 0.0 < duration <= 600.0:
        raise ConfigError("scenario.duration", f"{duration:g} s is outside (0, 600] s")
    substeps = get_integer(sc, "scenario", "substeps", lo=1, hi=1000, default=StepConfig.substeps)
    seed = get_integer(sc, "scenario", "seed", lo=0, hi=2**31 - 1, default=0)
    pwm = get_choice(sc, "scenario", "pwm", PWM_MODES, "averaged")
    config = StepConfig.covering(substeps, pwm=pwm, delay=params.arm.delay)
    init = get_table(data, "initial", {"alpha", "beta", "p_a", "p_b"})
    p0, p_src, stop = params.gas.p0, params.supply.p_src, params.arm.alpha_stop
    pressures = {}
    for name in ("p_a", "p_b"):
        pressures[name] = get_quantity(init, "initial", name, "Pa", hi=p_src, default=p0)
        if not pressures[name] > 0.0:  # absolute: the bladder holds no negative amount of air
            raise ConfigError(
                f"initial.{name}",
                f"{pressures[name]:g} Pa absolute is impossible; give a pressure > 0 Pa "
                f'absolute (> {-p0 / 1e5:g} bar_g), e.g. {{ value = 0.0, unit = "bar_g" }}',
            )
    inp = get_table(data, "input", {"kind", "waveform", "offset", "amplitude", "frequency"})
    kind = get_choice(inp, "input", "kind", INPUT_KINDS)
    waveform = get_choice(inp, "input", "waveform", WAVEFORMS)
    if kind == "duty":  # duties are fractions of a PWM period: plain numbers
        offset, amplitude = (
            get_vector(inp, "input", "offset", 4),
            get_vector(inp, "input", "amplitude", 4),
        )
        if np.any(offset < 0) or np.any(offset > 1):
            raise ConfigError("input.offset", f"duties must lie in [0, 1], got {offset.tolist()}")
        if np.any(np.abs(amplitude) > 1):
            raise ConfigError(
                "input.amplitude", f"duty amplitudes must lie in [-1, 1], got {amplitude.tolist()}"
            )
    else:  # an imposed Delta p: what the supply can make against the ambient, at most
        dp_max = p_src - p0
        offset, amplitude = (
            np.asarray(get_quantity_list(inp, "input", name, "Pa", lo=-dp_max, hi=dp_max, length=1))
            for name in ("offset", "amplitude")
        )
        if abs(offset[0]) + abs(amplitude[0]) > dp_max:
            raise ConfigError(
                "input.amplitude",
                f"|offset| + |amplitude| = {abs(offset[0]) + abs(amplitude[0]):g} Pa exceeds "
                f"p_src - p0 = {dp_max:g} Pa, the largest Delta p the supply can make",
            )
    frequency = get_quantity(inp, "input", "frequency", "Hz", lo=0.0, hi=100.0, default=1.0)
    return Scenario(
        params=params,
        config=config,
        duration=duration,
        seed=seed,
        alpha0=get_quantity(init, "initial", "alpha", "rad", lo=-stop, hi=stop, default=0.0),
        beta0=get_quantity(init, "initial", "beta", "rad", lo=-math.pi, hi=math.pi, default=0.0),
        p_a0=pressures["p_a"],
        p_b0=pressures["p_b"],
        kind=kind,
        waveform=waveform,
        offset=offset,
        amplitude=amplitude,
        frequency=frequency,
    )


def load_scenario(path: str | Path) -> Scenario:
    """Read (strict UTF-8 TOML) and validate a scenario file; ConfigError on any fault."""
    return scenario_from_mapping(
        read_config(path, what="scenario file"), base_dir=Path(path).parent
    )
