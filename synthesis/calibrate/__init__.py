"""Calibration: from the robot's identification experiments to a plant file.

One job per module:

- ``estimate``: an identified parameter with its 95 % interval; Gauss-Newton and jackknife;
- ``checks``: units, stuck or saturated sensors, gaps, before any fit;
- ``valve``, ``arm``, ``steps``: one source kind each (paper Fig. 4, Fig. 6, Fig. 8);
- ``sources``: the kinds in their order (a closed-loop kind is one more entry);
- ``experiments``: the experiments simulated on a plant that plays the hidden robot;
- ``plantfile``: the prior with the identified entries replaced, written as a plant TOML;
- ``report``: report.html with each fit against its data and the parameter table;
- ``pipeline``: calibrate from files, or simulate the experiments and calibrate.

Units are SI in every computation; the plant file keeps the prior file's units.
"""

from synthesis.calibrate.estimate import Estimate
from synthesis.calibrate.pipeline import Calibration, calibrate, simulate_and_calibrate
from synthesis.calibrate.sources import SOURCE_KINDS

__all__ = ["SOURCE_KINDS", "Calibration", "Estimate", "calibrate", "simulate_and_calibrate"]
