"""Fig. 8 and Fig. 9 from one parameter set (issue 12, deliverable 5): the set that
``studies/fig89_fit.toml`` chose, ``studies/fig89_plant.toml``, against the paper's targets
(``studies/figures/fig89_fit.py`` holds the protocols and their sources).

* Fig. 9, paper Sec. V-B: the limit cycle of alpha is "8 deg in peak-to-peak amplitude
  without the jitter signal" and "less than 2 deg with the jitter signal" (0.04 bar,
  60 Hz): every run balances, |ln(p2p / 8 deg)| <= 0.25 and the mean with jitter < 2 deg,
  on noise seeds 200-207, which the fit never used (grid 0-7, refinement 100-111); with
  the study's --quick run length (8 s, limit cycle over 4-8 s; the fit ran 12 s).
* Fig. 8, paper Sec. IV-A ("we cannot correct for small deviations from the pressure set
  point") and Sec. V-A ("the bypass approach improves tracking performance for lower
  pressures, the improvement decreases for higher pressures"): without bypass a steady
  error of at least 10 mbar at 0.1-0.3 bar (a reading: the paper prints no magnitude), and
  with the 0.1 l/(s bar) bypass compensated by eq. (14) a relative improvement at 0.1-0.3
  bar that is positive and larger than at 0.7-1.0 bar (--quick: 0.6 s per step).
* The residual that needs the leak: the same set with ``bypass.C_leak = 0`` (the model
  family of ``studies/calibration.toml``) misses both Fig. 8 targets.
"""

import dataclasses
import tomllib
from pathlib import Path

import numpy as np
import pytest

from runtime.units import LITRE_PER_SECOND_BAR
from studies.common import load_plant
from studies.figures import fig89_fit

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_one_parameter_set_shows_fig8_and_fig9():
    figure = tomllib.loads((ROOT / "studies/fig89_fit.toml").read_text())["figure"]
    settings = fig89_fit.quick(fig89_fit.validate(figure))  # the fit's protocol, --quick
    settings |= {"bypass": [0.1 * LITRE_PER_SECOND_BAR], "tuned_at": []}
    plant = dataclasses.replace(load_plant("studies/fig89_plant.toml"), provenance=())
    assert plant.bypass.C_leak == pytest.approx(0.03 * LITRE_PER_SECOND_BAR)

    fig9, _ = fig89_fit.fig9_stats([plant], settings, range(200, 208))
    assert fig9["balanced_0"][0] == fig9["balanced_j"][0] == 1.0
    assert abs(np.log(fig9["p2p_0"][0] / 8.0)) <= 0.25, fig9["p2p_0"]
    assert fig9["p2p_j"][0] < 2.0, fig9["p2p_j"]

    fig8 = fig89_fit.fig8_stats([plant], settings, seed=0)
    assert fig8["error_off_low_bar"][0] >= 0.010
    assert 0.0 < fig8["improvement_high"][0] < fig8["improvement_low"][0]
    no_leak = fig89_fit.fig8_stats([plant.replace(**{"bypass.C_leak": 0.0})], settings, seed=0)
    assert no_leak["error_off_low_bar"][0] < 0.010
    assert no_leak["improvement_low"][0] < no_leak["improvement_high"][0]


def test_the_grid_crosses_axes_zips_within_them_and_the_front_keeps_the_undominated():
    figure = {
        "axis": [
            {"valve.a0": {"unit": "1", "values": [0.01, 0.02]},
             "valve.a1": {"unit": "s/kg", "values": [2.0, 5.0]}},
            {"bypass.C_leak": {"unit": "l/(s*bar)", "values": [0.0, 0.01, 0.03]}},
        ]
    }  # fmt: skip
    sets = fig89_fit.plant_sets(fig89_fit.validate(figure))
    assert len(sets) == 6 and {(s["valve.a0"], s["valve.a1"]) for s in sets} == {
        (0.01, 2.0),
        (0.02, 5.0),
    }
    assert sets[5]["bypass.C_leak"] == pytest.approx(0.03 * LITRE_PER_SECOND_BAR)
    cost = np.array([0.1, 0.2, 0.3, np.nan, 0.05, 0.2])
    gain = np.array([5.0, 4.0, 9.0, 99.0, 1.0, 6.0])  # NaN cost (a fall) never on the front
    assert fig89_fit.pareto(cost, gain).tolist() == [4, 0, 5, 2]
