"""The arm identification procedure (paper Sec. III-B): the frequency response, eq. (4)
fitted to it, and with ``model="friction"`` that fit refined with eq. (5) plus joint
friction in the time domain.
"""

from __future__ import annotations

from dataclasses import dataclass

from runtime.errors import ConfigError
from synthesis.identify.arm import (
    ArmFit,
    FrfEstimate,
    average_period,
    estimate_frf,
    fit_second_order_delay,
)
from synthesis.identify.data import ArmData
from synthesis.identify.friction import FrictionFit, fit_friction_model

ARM_MODELS = ("linear", "friction")


@dataclass(frozen=True)
class ArmIdentification:
    """One arm identification: model (``"linear"`` or ``"friction"``, the reported one);
    est: the frequency response at the excited lines; linear: eq. (4) fitted to it (the
    start of the refinement); friction: the friction-aware refinement (None for linear)."""

    model: str
    est: FrfEstimate
    linear: ArmFit
    friction: FrictionFit | None

    @property
    def fit(self) -> ArmFit | FrictionFit:
        """The reported model's fit (k [rad/Pa], omega0 [rad/s], delta [-], T [s])."""
        return self.linear if self.friction is None else self.friction


def check_arm_model(model: str, *, key: str = "model") -> None:
    """Raise ConfigError naming ``key`` unless ``model`` is one of ARM_MODELS."""
    if model not in ARM_MODELS:
        raise ConfigError(key, f"{model!r} is not one of {', '.join(ARM_MODELS)}")


def identify_arm(
    data: ArmData,
    *,
    model: str = "friction",
    period: float = 10.0,
    n_average: int = 12,
    n_discard: int = 1,
    f_min: float = 0.1,
    f_max: float = 4.0,
) -> ArmIdentification:
    """FRF estimate and eq. (4) fit (``estimate_frf``, ``fit_second_order_delay``); with
    ``model="friction"`` refined by ``fit_friction_model`` on the averaged period.

    Raises:
        ConfigError: ``model`` not in ARM_MODELS, or the data or experiment settings (see
            estimate_frf).
    """
    check_arm_model(model)
    periods = {"period": period, "n_average": n_average, "n_discard": n_discard}
    est = estimate_frf(data, **periods, f_min=f_min, f_max=f_max)
    linear = fit_second_order_delay(est.freqs, est.G)
    friction = None
    if model == "friction":
        friction = fit_friction_model(average_period(data, **periods), linear)
    return ArmIdentification(model, est, linear, friction)
