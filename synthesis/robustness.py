"""The robustness map of a study with many plant draws: balanced fraction over two drawn
parameters at a time.

The parameters shown are the ``PARAMETERS`` drawn ones whose value tells most about
balancing: by the absolute correlation between a parameter's value and the per-run
balanced indicator (0 or 1), over every shown candidate's held-out runs. Each panel bins
a pair uniformly on the drawn range (``BINS`` x ``BINS``) and colours the balanced
fraction of the runs in a bin; a bin without runs is blank.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from synthesis.plots import pyplot

MIN_DRAWS = 100  # fewer held-out runs than this: too few per bin for a map
PARAMETERS = 3  # the most telling drawn parameters: their 3 pairs
BINS = 6


def telling(balanced: np.ndarray, drawn: dict[str, np.ndarray], k: int = PARAMETERS) -> list[str]:
    """The ``k`` drawn parameters most correlated (in absolute value) with ``balanced``
    (per run, 0/1); parameters that do not vary, or a constant ``balanced``, count 0."""

    def score(values: np.ndarray) -> float:
        if np.ptp(values) == 0 or np.ptp(balanced) == 0:
            return 0.0
        return abs(float(np.corrcoef(values, balanced)[0, 1]))

    return sorted(drawn, key=lambda key: -score(drawn[key]))[:k]


def binned_fraction(x, y, balanced, x_edges, y_edges) -> np.ndarray:
    """Balanced fraction per (y bin, x bin); NaN where a bin holds no run."""
    total, _, _ = np.histogram2d(y, x, bins=(y_edges, x_edges))
    up, _, _ = np.histogram2d(y, x, bins=(y_edges, x_edges), weights=balanced)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, up / np.maximum(total, 1), np.nan)


def plot_maps(
    metrics: dict[str, dict[str, np.ndarray]], drawn: dict[str, np.ndarray], path: Path
) -> bool:
    """Write the map of ``metrics`` (candidate -> per-run metrics, held-out ``labels``
    order) over ``drawn`` (parameter -> per-run SI value); False (nothing written) with
    fewer than ``MIN_DRAWS`` runs or fewer than two drawn parameters."""
    n = len(next(iter(drawn.values()))) if drawn else 0
    if n < MIN_DRAWS or len(drawn) < 2:
        return False
    names = list(metrics)
    balanced = {c: np.asarray(metrics[c]["balanced_rate"], dtype=float) for c in names}
    keys = telling(np.concatenate([balanced[c] for c in names]), {
        k: np.tile(v, len(names)) for k, v in drawn.items()
    })  # fmt: skip
    pairs = list(itertools.combinations(keys, 2))
    plt = pyplot()
    fig, axes = plt.subplots(
        len(names), len(pairs), figsize=(3.6 * len(pairs), 3.0 * len(names)),
        squeeze=False, constrained_layout=True,
    )  # fmt: skip
    for (i, c), (j, (kx, ky)) in itertools.product(enumerate(names), enumerate(pairs)):
        x, y = drawn[kx], drawn[ky]
        xe = np.linspace(x.min(), x.max(), BINS + 1)
        ye = np.linspace(y.min(), y.max(), BINS + 1)
        ax = axes[i, j]
        im = ax.imshow(
            binned_fraction(x, y, balanced[c], xe, ye), origin="lower", aspect="auto",
            extent=(xe[0], xe[-1], ye[0], ye[-1]), vmin=0.0, vmax=1.0, cmap="viridis",
        )  # fmt: skip
        ax.set_xlabel(f"{kx} [SI]", fontsize=8)
        ax.set_ylabel(f"{ky} [SI]", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_title(f"{c}: balanced fraction", fontsize=8)
    fig.colorbar(im, ax=axes, shrink=0.6)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True
