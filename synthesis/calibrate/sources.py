"""The calibration sources: one kind per experiment, run in a fixed order, each seeing
the estimates of the kinds before it (the pressure steps use the valve fit).

A kind is a :class:`SourceKind`: its command-line flag, what it identifies and a
``run(path, prior, earlier, settings)`` that returns a result with ``estimates``. The
closed-loop balancing log comes last: it starts from, and is combined with, the open-loop
estimates.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.physics.params import PlantParams
from synthesis.calibrate.arm import ArmSettings, calibrate_arm
from synthesis.calibrate.closedloop import calibrate_log
from synthesis.calibrate.estimate import Estimate
from synthesis.calibrate.steps import calibrate_steps
from synthesis.calibrate.valve import calibrate_valve


@dataclass(frozen=True)
class Settings:
    """What the sources need besides their files: the arm multisine's settings and the
    controller artifact the balancing log ran (None: not given)."""

    arm: ArmSettings = ArmSettings()
    artifact: Path | None = None


@dataclass(frozen=True)
class SourceKind:
    """name (also the flag --NAME), help text, and run(path, prior, earlier estimates by
    key, settings) -> result with ``.estimates`` (tuple of Estimate)."""

    name: str
    help: str
    run: Callable[[Path, PlantParams, dict[str, Estimate], Settings], Any]


SOURCE_KINDS = (
    SourceKind(
        "valve",
        "valve static data, Fig. 4 (CSV: dc, p_up, p_down [Pa abs], mdot [kg/s])",
        lambda path, prior, earlier, s: calibrate_valve(path, prior),
    ),
    SourceKind(
        "arm",
        "arm multisine data, Fig. 6 (CSV: t, dp [Pa], alpha [rad]; or a runtime .mcap log)",
        lambda path, prior, earlier, s: calibrate_arm(path, prior, s.arm),
    ),
    SourceKind(
        "steps",
        "pressure-step log, Fig. 8 (CSV: t, p_src, p_a, p_b [Pa abs], alpha [rad], "
        "dc_1..dc_4, bypass)",
        lambda path, prior, earlier, s: calibrate_steps(
            path, prior, {k: e for k, e in earlier.items() if k.startswith("valve.")}
        ),
    ),
    SourceKind(
        "log",
        "closed-loop balancing log (the MCAP of deploy --log, or CSV: t, p_src, p_a, p_b "
        "[Pa abs], alpha, beta [rad], dc_1..dc_4), with --artifact",
        lambda path, prior, earlier, s: calibrate_log(path, prior, earlier, s.artifact),
    ),
)


def run_sources(
    paths: dict[str, Path], prior: PlantParams, settings: Settings
) -> tuple[dict[str, Any], dict[str, Estimate]]:
    """Run the given kinds (``paths``: kind name -> file) in SOURCE_KINDS order.

    Returns the results by kind and all estimates by dotted key (a later kind's estimate
    of the same key replaces an earlier one)."""
    results: dict[str, Any] = {}
    estimates: dict[str, Estimate] = {}
    for kind in SOURCE_KINDS:
        if kind.name in paths:
            result = kind.run(paths[kind.name], prior, dict(estimates), settings)
            results[kind.name] = result
            estimates |= {e.key: e for e in result.estimates}
    return results, estimates
