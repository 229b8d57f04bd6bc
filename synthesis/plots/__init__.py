"""Pictures (matplotlib, Agg backend): compute modules return numbers, these draw them."""

from __future__ import annotations


def pyplot():
    """``matplotlib.pyplot`` drawing to files only: the Agg backend selected explicitly,
    here rather than as a side effect of importing a module."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
