"""Aggregate per-run metrics, apply the study's requirements, rank, choose.

Ranking uses the held-out runs only. A candidate qualifies when its held-out means meet
every ``require`` bound and it uses at most ``air_budget_factor`` times the baseline's air;
qualified candidates are ordered by ``minimize`` then ``then`` (both lower is better).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from synthesis.study import METRICS, Selection

Z95 = 1.959963984540054  # two-sided 95% normal quantile


@dataclass(frozen=True)
class Aggregate:
    """Mean and 95% confidence half-width of a metric over runs (NaN runs ignored)."""

    mean: float
    ci95: float
    n: int


def aggregate(values: np.ndarray) -> Aggregate:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return Aggregate(math.nan, math.nan, 0)
    half = Z95 * finite.std(ddof=1) / math.sqrt(finite.size) if finite.size > 1 else math.nan
    return Aggregate(float(finite.mean()), float(half), int(finite.size))


@dataclass(frozen=True)
class Ranked:
    name: str
    group: str
    heldout: dict[str, Aggregate]
    qualified: bool
    reasons: tuple[str, ...]


def _meets(value: float, rule: tuple[str, float]) -> bool:
    op, bound = rule
    return math.isfinite(value) and (value >= bound if op == ">=" else value <= bound)


def rank(
    results: dict[str, dict[str, np.ndarray]], groups: dict[str, str], selection: Selection
) -> list[Ranked]:
    """Rank candidates by their held-out metrics (``results[name][metric]`` per run)."""
    baseline_air = aggregate(results[selection.baseline]["air_g"]).mean
    ranked = []
    for name, metrics in results.items():
        agg = {m: aggregate(metrics[m]) for m in METRICS}
        reasons = []
        for metric, rule in selection.require.items():
            if not _meets(agg[metric].mean, rule):
                reasons.append(f"{metric} = {agg[metric].mean:.3g} fails {rule[0]} {rule[1]:g}")
        budget = selection.air_budget_factor * baseline_air
        if math.isfinite(budget) and not agg["air_g"].mean <= budget:
            reasons.append(f"air {agg['air_g'].mean:.3g} g > budget {budget:.3g} g")
        ranked.append(Ranked(name, groups[name], agg, not reasons, tuple(reasons)))

    def key(r: Ranked):
        primary, secondary = r.heldout[selection.minimize].mean, r.heldout[selection.then].mean
        return (not r.qualified, _nan_last(primary), _nan_last(secondary), r.name)

    return sorted(ranked, key=key)


def _nan_last(v: float) -> float:
    return v if math.isfinite(v) else math.inf
