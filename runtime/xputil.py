"""Small array-namespace helpers shared by the plant and the controller laws."""

from __future__ import annotations

from typing import Any


def clip(x, lo, hi, *, xp: Any):
    """min(max(x, lo), hi). Same values as ``xp.clip``; numpy's ``clip`` costs about 5 us of
    Python overhead per call on the tiny arrays of the 200 Hz loop, two ufuncs about 1 us."""
    return xp.minimum(xp.maximum(x, lo), hi)
