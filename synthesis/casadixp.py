"""An array namespace over casadi symbols: the plant's own physics, evaluated symbolically.

``runtime.physics`` is written once against an array namespace ``xp`` (numpy, jax.numpy).
This module is one more: arrays are :class:`SymArray`, numpy object arrays whose elements
are casadi ``SX`` expressions (or plain numbers), so numpy's indexing, broadcasting,
stacking and sums work unchanged; comparisons give symbolic arrays (not bool), and only the
elementwise functions need a casadi form. Give the plant a leading batch axis of 1
(:func:`symbols`), so that ``x[..., i]`` stays an array. A casadi Function built
from ``runtime.physics.plant.advance_tick_unrolled(..., xp=casadixp)`` is then the project's
plant itself, for optimal control with IPOPT (``synthesis.reach_nonlinear``), not a
transcription by hand. ``where`` is casadi's ``if_else`` (both branches evaluated, as
with ``numpy.where``: the plant's double-where guards keep each branch finite).

Only what the plant calls is here; a numeric argument (no symbol in it) goes to numpy.
"""

from __future__ import annotations

import operator

import casadi as ca
import numpy as np

arange = np.arange


def _compare(op):
    vectorised = np.frompyfunc(op, 2, 1)

    def method(self, other):
        return vectorised(self, other).view(SymArray)

    return method


class SymArray(np.ndarray):
    """An object array of casadi expressions whose comparisons are symbolic, elementwise."""

    __lt__ = _compare(operator.lt)
    __le__ = _compare(operator.le)
    __gt__ = _compare(operator.gt)
    __ge__ = _compare(operator.ge)


def symbols(name: str, n: int) -> tuple[ca.SX, SymArray]:
    """A casadi column of ``n`` symbols and the same as a (1, n) :class:`SymArray`."""
    symbol = ca.SX.sym(name, n)
    array = np.empty((1, n), dtype=object)
    for i in range(n):
        array[0, i] = symbol[i]
    return symbol, array.view(SymArray)


def column(array) -> ca.SX:
    """The casadi column of a (1, n) array of expressions."""
    return ca.vertcat(*np.asarray(array, dtype=object).reshape(-1))


def _wrap(result):
    return (
        result.view(SymArray)
        if isinstance(result, np.ndarray) and result.dtype == object
        else result
    )


def stack(arrays, axis=0):
    return _wrap(np.stack(arrays, axis=axis))


def concatenate(arrays, axis=0):
    return _wrap(np.concatenate(arrays, axis=axis))


def sum(array, axis=None):  # noqa: A001 - the namespace's own name, as numpy's
    return _wrap(np.sum(array, axis=axis))


def _symbolic(*args) -> bool:
    """True when any argument holds a casadi expression."""
    for a in args:
        if isinstance(a, ca.SX | ca.MX | ca.DM):
            return True
        if isinstance(a, np.ndarray) and a.dtype == object:
            return True
    return False


def _elementwise(numeric, symbolic):
    """A namespace function: ``numeric`` (numpy) on numbers, ``symbolic`` per element else."""
    vectorised = np.frompyfunc(symbolic, 1, 1)

    def f(x):
        return _wrap(vectorised(x)) if _symbolic(x) else numeric(x)

    return f


def _binary(numeric, symbolic):
    vectorised = np.frompyfunc(symbolic, 2, 1)

    def f(x, y):
        return _wrap(vectorised(x, y)) if _symbolic(x, y) else numeric(x, y)

    return f


sqrt = _elementwise(np.sqrt, ca.sqrt)
exp = _elementwise(np.exp, ca.exp)
expm1 = _elementwise(np.expm1, ca.expm1)
sin = _elementwise(np.sin, ca.sin)
cos = _elementwise(np.cos, ca.cos)
abs = _elementwise(np.abs, ca.fabs)  # noqa: A001
sign = _elementwise(np.sign, ca.sign)
floor = _elementwise(np.floor, ca.floor)
maximum = _binary(np.maximum, ca.fmax)
minimum = _binary(np.minimum, ca.fmin)


def _if_else(condition, x, y):
    if isinstance(condition, bool | np.bool_):
        return x if condition else y
    return ca.if_else(condition, x, y)


_where = np.frompyfunc(_if_else, 3, 1)


def where(condition, x, y):
    """Elementwise x where ``condition`` else y (casadi ``if_else`` on symbols)."""
    if not _symbolic(condition, x, y):
        return np.where(condition, x, y)
    return _wrap(_where(condition, x, y))
