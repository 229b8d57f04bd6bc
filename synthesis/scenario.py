"""Open-loop scenario files (TOML) for ``synthesize simulate``.

A scenario names the plant parameter file, the integration settings, the initial state
and an open-loop input: four valve duty waveforms at 200 Hz, or an imposed Delta p
("ideal actuator"). Everything is validated before any simulation; errors name the key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.errors import ConfigError
from runtime.physics.params import PlantParams, load_params
from runtime.physics.plant import PWM_MODES, StepConfig
from synthesis.config import get_choice, get_quantity, get_table, get_vector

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
    if not isinstance(params_ref, str):
        raise ConfigError("scenario.params", "expected 'reference' or a path to a parameter file")
    params = load_params(None if params_ref == "reference" else base_dir / params_ref)
    duration = get_quantity(sc, "scenario", "duration", "s")
    if not 0.0 < duration <= 600.0:
        raise ConfigError("scenario.duration", f"{duration:g} s is outside (0, 600] s")
    substeps = sc.get("substeps", StepConfig.substeps)
    if isinstance(substeps, bool) or not isinstance(substeps, int) or not 1 <= substeps <= 1000:
        raise ConfigError("scenario.substeps", f"{substeps!r} is not an integer in [1, 1000]")
    seed = sc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError("scenario.seed", f"{seed!r} is not a non-negative integer")
    pwm = get_choice(sc, "scenario", "pwm", PWM_MODES, "averaged")
    history = int(math.ceil(max(params.arm.delay, 0.010) * 200.0 * substeps)) + 2
    config = StepConfig(substeps=substeps, history=max(history, 2), pwm=pwm)
    init = get_table(data, "initial", {"alpha", "beta", "p_a", "p_b"})
    p0 = params.gas.p0
    inp = get_table(data, "input", {"kind", "waveform", "offset", "amplitude", "frequency"})
    kind = get_choice(inp, "input", "kind", INPUT_KINDS)
    waveform = get_choice(inp, "input", "waveform", WAVEFORMS)
    n = 4 if kind == "duty" else 1
    offset, amplitude = (
        get_vector(inp, "input", "offset", n),
        get_vector(inp, "input", "amplitude", n),
    )
    if kind == "duty" and (np.any(offset < 0) or np.any(offset > 1)):
        raise ConfigError("input.offset", f"duties must lie in [0, 1], got {offset.tolist()}")
    if kind == "dp":  # Delta p waveforms are given in bar
        offset, amplitude = offset * 1e5, amplitude * 1e5
    frequency = get_quantity(inp, "input", "frequency", "Hz", default=1.0)
    return Scenario(
        params=params,
        config=config,
        duration=duration,
        seed=seed,
        alpha0=get_quantity(init, "initial", "alpha", "rad", default=0.0),
        beta0=get_quantity(init, "initial", "beta", "rad", default=0.0),
        p_a0=get_quantity(init, "initial", "p_a", "Pa", default=p0),
        p_b0=get_quantity(init, "initial", "p_b", "Pa", default=p0),
        kind=kind,
        waveform=waveform,
        offset=offset,
        amplitude=amplitude,
        frequency=frequency,
    )


def load_scenario(path: str | Path) -> Scenario:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(str(path), "scenario file not found")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from None
    return scenario_from_mapping(data, base_dir=path.parent)
