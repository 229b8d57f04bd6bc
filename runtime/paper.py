"""The seed paper's numbers, each with its citation: defined here once, imported elsewhere.

Plant values that a calibration may change live in the plant file
(runtime/data/reference_plant.toml); these are the controller side's fixed numbers.
"""

from __future__ import annotations

import math

import numpy as np

INNER_RATE_HZ = 200.0  # PWM and pressure-loop rate (Sec. III-A, IV-A)
OUTER_RATE_HZ = 50.0  # balancing LQG rate (Sec. V-B)
TAU_P = 0.02  # s, time constant of the pressure loop's first-order response (Sec. V)
KAPPA = 1.0  # polytropic exponent the pressure law assumes, isothermal (Sec. V)
FILTER_HZ = 32.0  # pressure-sensor low-pass cut-off (Sec. IV-A)
TRANSPORT_DELAY = 0.006  # s, T of the arm transfer function (eq. (4))
JITTER_BAR = 0.04  # bar, amplitude of the jitter against joint stiction (Sec. V-B)
U_SCALE_PA = 1e5  # Pa per normalised unit of the input Delta p (Sec. III-C: 1 bar)
Y_SCALE_ANGLES = (math.pi, math.pi)  # rad per normalised unit of alpha, beta (Sec. III-C)

# LQG weights of Sec. V-B in the normalised coordinates of eq. (7)
Q = np.diag([20.0, 0.5, 100.0, 0.5])
R = np.array([[10.0]])
V = np.diag([1.0, 1e4, 1.0, 1e4])  # process noise, G = I
W = np.diag([1.0, 1.0])  # measurement noise on (alpha, beta)
