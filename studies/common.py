"""Settings helpers shared by the figure studies (``studies/figures/``): the plant a study
names, lists, flags and the PWM mode of a ``[figure]`` table, and the integration settings
at the 200 Hz tick. Each raises ConfigError naming ``figure.<key>``."""

from __future__ import annotations

from pathlib import Path

from runtime.errors import ConfigError
from runtime.physics.params import PlantParams, load_params
from runtime.physics.plant import PWM_MODES, StepConfig
from synthesis.config import get_choice, get_number

REPO = Path(__file__).resolve().parents[1]


def load_plant(value) -> PlantParams:
    """``"reference"`` or a plant TOML path (relative to the repository root)."""
    if not isinstance(value, str) or not value:
        raise ConfigError("figure.params", f"{value!r}: give 'reference' or a parameter file path")
    if value == "reference":
        return load_params(None)
    path = Path(value) if Path(value).is_absolute() else REPO / value
    try:
        return load_params(path)
    except ConfigError as exc:
        raise ConfigError("figure.params", str(exc)) from None


def number_list(table: dict, name: str, *, lo: float, hi: float, default=None) -> list[float]:
    """``figure.<name>``: a non-empty list of finite numbers within [lo, hi]."""
    values = table.get(name, default)
    if not isinstance(values, list) or not values:
        raise ConfigError(f"figure.{name}", f"{values!r} is not a non-empty list of numbers")
    return [get_number({name: v}, "figure", name, lo=lo, hi=hi) for v in values]


def flag(table: dict, name: str, default: bool) -> bool:
    """``figure.<name>``: true or false."""
    value = table.get(name, default)
    if not isinstance(value, bool):
        raise ConfigError(f"figure.{name}", f"{value!r} is not true or false")
    return value


def pwm_setting(table: dict) -> str:
    """``figure.pwm``: ``"resolved"`` (default) or ``"averaged"``."""
    return get_choice(table, "figure", "pwm", PWM_MODES, default="resolved")


def step_config(substeps: int, pwm: str) -> StepConfig:
    """Integration at the 200 Hz tick with a delay buffer covering 10 ms."""
    return StepConfig.covering(substeps, pwm=pwm)
