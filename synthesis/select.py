"""Aggregate per-run metrics, apply the study's requirements, rank, choose.

Ranking uses the held-out runs only. A statistic is a metric's held-out mean
(``alpha_p2p_deg``) or percentile (``alpha_p2p_deg_q90``: numpy's linear interpolation
over the runs with a value). A candidate qualifies when it balances in at least one
held-out run, its ``minimize`` and ``then`` statistics are defined, its statistics meet
every ``require`` bound and its mean air rate is within the air budget (:func:`budget_of`:
absolute, a factor times a reference candidate that balanced in every held-out run, or
none); qualified candidates are ordered by ``minimize`` then ``then`` (both lower is
better). The metrics of ``synthesis.metrics.WHEN_BALANCED`` are NaN for a run that fell,
so their means and percentiles are over the balanced runs only (``Aggregate.n`` of
``Aggregate.runs``). :func:`pareto_front` gives the candidates no other one beats on both
the ``minimize`` statistic and air.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from synthesis.metrics import WHEN_BALANCED
from synthesis.study import METRICS, TRACKING, Selection, split_metric

Z95 = 1.959963984540054  # two-sided 95% normal quantile
AIR = "air_g_per_s"  # the metric an air budget bounds [g/s]


@dataclass(frozen=True)
class Aggregate:
    """Mean, 95% confidence half-width and percentiles of a metric over runs (NaN runs
    ignored).

    ``n`` runs of ``runs`` had a finite value; ``mean`` and every percentile are NaN when
    ``n`` is 0, ``ci95`` when ``n`` is below 2. ``quantiles``: percent -> value.
    """

    mean: float
    ci95: float
    n: int
    runs: int
    quantiles: dict[int, float] = field(default_factory=dict)


def aggregate(values: np.ndarray, quantiles: tuple[int, ...] = ()) -> Aggregate:
    """Aggregate of per-run ``values`` (runs,) with the given percentiles [percent]."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        nan = {q: math.nan for q in quantiles}
        return Aggregate(math.nan, math.nan, 0, int(values.size), nan)
    half = Z95 * finite.std(ddof=1) / math.sqrt(finite.size) if finite.size > 1 else math.nan
    qs = {q: float(np.percentile(finite, q)) for q in quantiles}
    return Aggregate(float(finite.mean()), float(half), int(finite.size), int(values.size), qs)


def statistic(heldout: dict[str, Aggregate], name: str) -> float:
    """The value of statistic ``name`` (``METRIC`` mean or ``METRIC_qNN`` percentile)."""
    metric, q = split_metric(name)
    return heldout[metric].mean if q is None else heldout[metric].quantiles[q]


def undefined_reason(metric: str, agg: Aggregate) -> str:
    """Why ``agg.mean`` (or a percentile) of ``metric`` is NaN (call only when it is)."""
    if metric in TRACKING:
        return (
            f"no finite value in {agg.runs} held-out runs: a set-point metric, defined for a "
            "run that balanced through [scenarios] setpoint moves (settling_s: and settled "
            "after every move)"
        )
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
class Budget:
    """The air budget in force: ``g_per_s`` [g/s] (inf: none; NaN: undefined, ``reason``
    says why) and ``basis``, how it was set, in words."""

    g_per_s: float
    basis: str
    reason: str | None = None


def budget_of(heldout: dict[str, dict[str, np.ndarray]], selection: Selection) -> Budget:
    """The study's air budget from its ``[selection]`` and the held-out runs."""
    if selection.air_budget is not None:
        g = 1e3 * selection.air_budget
        return Budget(g, f"absolute, {g:.3g} g/s")
    if selection.air_budget_factor is None:
        return Budget(math.inf, "none")
    ref, factor = selection.air_budget_reference, selection.air_budget_factor
    up = aggregate(heldout[ref]["balanced_rate"])
    basis = f"{factor:g} x the mean air rate of {ref}"
    if balanced_runs(up) < up.runs:
        why = (
            f"its reference {ref} balanced in {balanced_runs(up)} of {up.runs} held-out runs; "
            "a budget set by a controller that falls means nothing (give an absolute "
            "air_budget or a reference that balances)"
        )
        return Budget(math.nan, basis, why)
    rate = aggregate(heldout[ref][AIR]).mean
    return Budget(factor * rate, f"{basis} ({rate:.3g} g/s)")


@dataclass(frozen=True)
class Ranked:
    """One candidate's held-out aggregates and verdict; ``reasons`` why it does not
    qualify (empty: it does), ``over_budget`` whether the air budget is one of them."""

    name: str
    group: str
    heldout: dict[str, Aggregate]
    qualified: bool
    reasons: tuple[str, ...]
    over_budget: bool = False

    @property
    def balanced(self) -> int:
        """Held-out runs in which this candidate balanced."""
        return balanced_runs(self.heldout["balanced_rate"])

    @property
    def runs(self) -> int:
        """Held-out runs evaluated."""
        return self.heldout["balanced_rate"].runs

    @property
    def meets_all_but_budget(self) -> bool:
        """Qualified, or fails the air budget only."""
        return self.qualified or (self.over_budget and len(self.reasons) == 1)


def _meets(value: float, rule: tuple[str, float]) -> bool:
    op, bound = rule
    return math.isfinite(value) and (value >= bound if op == ">=" else value <= bound)


def _reasons(agg: dict[str, Aggregate], selection: Selection) -> list[str]:
    """Why a candidate with these held-out aggregates does not qualify, the air budget
    aside (empty: it does)."""
    reasons = []
    runs = agg["balanced_rate"].runs
    if balanced_runs(agg["balanced_rate"]) == 0:
        reasons.append(f"balanced in none of the {runs} held-out runs")
    else:
        for name in dict.fromkeys((selection.minimize, selection.then)):
            metric = split_metric(name)[0]
            if not math.isfinite(statistic(agg, name)):
                reasons.append(f"{name} undefined ({undefined_reason(metric, agg[metric])})")
    for name, rule in selection.require.items():
        metric = split_metric(name)[0]
        value = statistic(agg, name)
        if not math.isfinite(value):
            reasons.append(
                f"{name} undefined ({undefined_reason(metric, agg[metric])}), "
                f"required {rule[0]} {rule[1]:g}"
            )
        elif not _meets(value, rule):
            reasons.append(f"{name} = {value:.3g} fails {rule[0]} {rule[1]:g}")
    return reasons


def _budget_reason(agg: dict[str, Aggregate], budget: Budget) -> str | None:
    if math.isnan(budget.g_per_s):
        return f"air budget undefined ({budget.reason})"
    if not agg[AIR].mean <= budget.g_per_s:
        return f"air {agg[AIR].mean:.3g} g/s > budget {budget.g_per_s:.3g} g/s"
    return None


def rank(
    results: dict[str, dict[str, np.ndarray]], groups: dict[str, str], selection: Selection
) -> list[Ranked]:
    """Rank candidates by their held-out metrics (``results[name][metric]`` per run)."""
    budget = budget_of(results, selection)
    ranked = []
    for name, metrics in results.items():
        agg = {m: aggregate(metrics[m], selection.quantiles) for m in METRICS}
        reasons = _reasons(agg, selection)
        over = _budget_reason(agg, budget)
        reasons += [over] if over else []
        ranked.append(Ranked(name, groups[name], agg, not reasons, tuple(reasons), bool(over)))

    def key(r: Ranked):
        primary = statistic(r.heldout, selection.minimize)
        secondary = statistic(r.heldout, selection.then)
        return (not r.qualified, _nan_last(primary), _nan_last(secondary), r.name)

    return sorted(ranked, key=key)


def pareto_front(ranked: list[Ranked], metric: str) -> list[Ranked]:
    """The candidates that meet every requirement but the air budget and that no other
    such candidate beats on both ``metric`` (a statistic) and mean air rate (lower is
    better; one at least as good on both and better on one dominates), by air ascending."""
    points = [
        (r, statistic(r.heldout, metric), r.heldout[AIR].mean)
        for r in ranked
        if r.meets_all_but_budget
    ]
    points = [(r, y, x) for r, y, x in points if math.isfinite(y) and math.isfinite(x)]
    front = [
        (r, y, x)
        for r, y, x in points
        if not any(y2 <= y and x2 <= x and (y2 < y or x2 < x) for _, y2, x2 in points)
    ]
    return [r for r, _, _ in sorted(front, key=lambda p: (p[2], p[1], p[0].name))]


def _nan_last(v: float) -> float:
    return v if math.isfinite(v) else math.inf
