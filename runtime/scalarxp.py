"""An array namespace for Python floats: the elementwise functions the 200 Hz loop uses.

The controller laws are written once against an array namespace ``xp`` (numpy in tests,
jax.numpy inside the synthesis simulation). On the runtime's scalars numpy spends about
1-2 us of dispatch per call, which makes up most of a tick; the same law evaluated with
this module on floats does the arithmetic in tens of nanoseconds per operation.

Only what the pressure loop calls is here (``runtime.control.pressure`` and the valve,
chamber and clip helpers it uses). Semantics follow numpy's on 0-d inputs wherever the
laws can see a difference: NaN propagates through ``maximum``/``minimum``/``floor``;
``where`` picks between two already evaluated branches; a comparison with NaN is false.
Two differences remain, which valid parameters never reach (the artifact loader checks
their ranges, e.g. r_lam > b): ``sqrt`` of a negative number and a float division by zero
raise (ValueError, ZeroDivisionError) where numpy returns NaN or inf. The laws guard the
square roots and divisions that sensor values reach with a ``where``.
"""

from __future__ import annotations

import math

sqrt = math.sqrt
tan = math.tan


def where(condition, x, y):
    """x if condition else y (both already evaluated, as with ``numpy.where``)."""
    return x if condition else y


def maximum(x, y):
    """The larger of x and y; NaN if either is NaN (``numpy.maximum``)."""
    return x if (x >= y or x != x) else y


def minimum(x, y):
    """The smaller of x and y; NaN if either is NaN (``numpy.minimum``)."""
    return x if (x <= y or x != x) else y


def floor(x):
    """Largest integer value <= x, as a float; NaN and infinities pass (``numpy.floor``)."""
    return float(math.floor(x)) if math.isfinite(x) else x
