"""Aggregate per-run metrics, apply the study's requirements, rank, choose.

Ranking uses the held-out runs only. A candidate qualifies when it balances in at least
one held-out run, its ``minimize`` and ``then`` metrics are defined, its held-out means
meet every ``require`` bound and it uses at most ``air_budget_factor`` times the
baseline's air; qualified candidates are ordered by ``minimize`` then ``then`` (both lower
is better). The metrics of ``synthesis.metrics.WHEN_BALANCED`` are NaN for a run that
fell, so their means are over the balanced runs only (``Aggregate.n`` of
``Aggregate.runs``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from synthesis.metrics import WHEN_BALANCED
from synthesis.study import METRICS, Selection

Z95 = 1.959963984540054  # two-sided 95% normal quantile


@dataclass(frozen=True)
class Aggregate:
    """Mean and 95% confidence half-width of a metric over runs (NaN runs ignored).

    ``n`` runs of ``runs`` had a finite value; ``mean`` is NaN when ``n`` is 0 and
    ``ci95`` when ``n`` is below 2.
    """

    mean: float
    ci95: float
    n: int
    runs: int


def aggregate(values: np.ndarray) -> Aggregate:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return Aggregate(math.nan, math.nan, 0, int(values.size))
    half = Z95 * finite.std(ddof=1) / math.sqrt(finite.size) if finite.size > 1 else math.nan
    return Aggregate(float(finite.mean()), float(half), int(finite.size), int(values.size))


def undefined_reason(metric: str, agg: Aggregate) -> str:
    """Why ``agg.mean`` of ``metric`` is NaN (call only when it is)."""
    if metric in WHEN_BALANCED:
        return f"no balanced run: fell in all {agg.runs} held-out runs"
    return f"no finite value in {agg.runs} held-out runs"


def ci_reason(metric: str, agg: Aggregate) -> str:
    """Why ``agg.ci95`` of ``metric`` is NaN (call only when it is)."""
    if agg.n == 0:
        return undefined_reason(metric, agg)
    return f"{agg.n} run with a value: no spread to estimate"


def balanced_runs(agg: Aggregate) -> int:
    """Number of balanced runs from the ``balanced_rate`` aggregate (1.0 or 0.0 per run)."""
    return int(round(agg.mean * agg.n))


@dataclass(frozen=True)
class Ranked:
    name: str
    group: str
    heldout: dict[str, Aggregate]
    qualified: bool
    reasons: tuple[str, ...]

    @property
    def balanced(self) -> int:
        """Held-out runs in which this candidate balanced."""
        return balanced_runs(self.heldout["balanced_rate"])

    @property
    def runs(self) -> int:
        """Held-out runs evaluated."""
        return self.heldout["balanced_rate"].runs


def _meets(value: float, rule: tuple[str, float]) -> bool:
    op, bound = rule
    return math.isfinite(value) and (value >= bound if op == ">=" else value <= bound)


def _reasons(agg: dict[str, Aggregate], selection: Selection, budget: float) -> list[str]:
    """Why a candidate with these held-out aggregates does not qualify (empty: it does)."""
    reasons = []
    runs = agg["balanced_rate"].runs
    if balanced_runs(agg["balanced_rate"]) == 0:
        reasons.append(f"balanced in none of the {runs} held-out runs")
    else:
        for metric in dict.fromkeys((selection.minimize, selection.then)):
            if not math.isfinite(agg[metric].mean):
                reasons.append(f"{metric} undefined ({undefined_reason(metric, agg[metric])})")
    for metric, rule in selection.require.items():
        value = agg[metric].mean
        if not math.isfinite(value):
            reasons.append(
                f"{metric} undefined ({undefined_reason(metric, agg[metric])}), "
                f"required {rule[0]} {rule[1]:g}"
            )
        elif not _meets(value, rule):
            reasons.append(f"{metric} = {value:.3g} fails {rule[0]} {rule[1]:g}")
    if math.isfinite(budget) and not agg["air_g"].mean <= budget:
        reasons.append(f"air {agg['air_g'].mean:.3g} g > budget {budget:.3g} g")
    return reasons


def rank(
    results: dict[str, dict[str, np.ndarray]], groups: dict[str, str], selection: Selection
) -> list[Ranked]:
    """Rank candidates by their held-out metrics (``results[name][metric]`` per run)."""
    budget = selection.air_budget_factor * aggregate(results[selection.baseline]["air_g"]).mean
    ranked = []
    for name, metrics in results.items():
        agg = {m: aggregate(metrics[m]) for m in METRICS}
        reasons = _reasons(agg, selection, budget)
        ranked.append(Ranked(name, groups[name], agg, not reasons, tuple(reasons)))

    def key(r: Ranked):
        primary, secondary = r.heldout[selection.minimize].mean, r.heldout[selection.then].mean
        return (not r.qualified, _nan_last(primary), _nan_last(secondary), r.name)

    return sorted(ranked, key=key)


def _nan_last(v: float) -> float:
    return v if math.isfinite(v) else math.inf
