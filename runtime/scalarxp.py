"""An array namespace for Python floats: the elementwise functions the 200 Hz loop uses.

The controller laws are written once against an array namespace ``xp`` (numpy in tests,
jax.numpy inside the synthesis simulation). On the runtime's scalars numpy spends about
1-2 us of dispatch per call, which makes up most of a tick; the same law evaluated with
this module on floats does the arithmetic in tens of nanoseconds per operation.

Semantics follow numpy's on 0-d inputs wherever the laws can see a difference: NaN
propagates through ``maximum``/``minimum``/``sign``/``floor``; ``where`` evaluates both
branches (its arguments are already computed) and picks one; a comparison with NaN is
false. Unlike numpy, ``sqrt`` of a negative number raises ValueError: the laws guard
every square root with a ``where`` first, so this never happens on valid code paths.
"""

from __future__ import annotations

import math

exp = math.exp
expm1 = math.expm1
sqrt = math.sqrt
tan = math.tan
abs = abs  # noqa: A001 - the namespace mirrors numpy's name


def where(condition, x, y):
    """x if condition else y (both already evaluated, as with ``numpy.where``)."""
    return x if condition else y


def maximum(x, y):
    """The larger of x and y; NaN if either is NaN (``numpy.maximum``)."""
    return x if (x >= y or x != x) else y


def minimum(x, y):
    """The smaller of x and y; NaN if either is NaN (``numpy.minimum``)."""
    return x if (x <= y or x != x) else y


def sign(x):
    """-1.0, 0.0 or 1.0; NaN for NaN (``numpy.sign``)."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return x * 0.0  # 0.0, or NaN for NaN


def floor(x):
    """Largest integer value <= x, as a float; NaN and infinities pass (``numpy.floor``)."""
    return float(math.floor(x)) if math.isfinite(x) else x
