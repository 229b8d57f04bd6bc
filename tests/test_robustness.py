"""The robustness map's numbers: which parameters it shows and the binned fractions."""

import numpy as np

from synthesis import robustness


def test_the_map_shows_the_parameters_that_decide_balancing():
    rng = np.random.default_rng(0)
    n = 400
    drawn = {k: rng.uniform(0, 1, n) for k in ("a", "b", "c", "d")}
    balanced = ((drawn["c"] < 0.5) & (drawn["a"] < 0.8)).astype(float)  # c decides, a a bit
    assert robustness.telling(balanced, drawn, k=2) == ["c", "a"]
    assert robustness.telling(np.ones(n), drawn, k=2) == ["a", "b"]  # no information: order


def test_binned_fraction_counts_each_bin():
    x = np.array([0.1, 0.2, 0.7, 0.9, 0.8])
    y = np.array([0.1, 0.1, 0.1, 0.9, 0.9])
    up = np.array([1.0, 0.0, 1.0, 1.0, 1.0])
    edges = np.array([0.0, 0.5, 1.0])
    grid = robustness.binned_fraction(x, y, up, edges, edges)  # [y bin, x bin]
    assert grid[0, 0] == 0.5 and grid[0, 1] == 1.0 and grid[1, 1] == 1.0
    assert np.isnan(grid[1, 0])  # no run there: blank, not 0
