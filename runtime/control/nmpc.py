"""The nonlinear MPC at run time: casadi-generated C loaded through ctypes (numpy, no casadi).

The library (``synthesis.nmpc.generate``) exports the casadi C API of one function,
``nmpc_tick(x0 (n,), u_prev, X (n (N+1),), U (N,)) -> (X+, U+, S (N,), u0)``: the
real-time-iteration step of the NMPC from the warm start (X, U), in the normalised units
of the pressure-aware LQG (Sec. III-C; u = Delta p_des / p_bar). :class:`NmpcSolver`
checks the library's SHA-256 before it is loaded (a library is code: one whose bytes are
not the recorded ones is never opened), checks the exported symbols and the function's
signature (number and sizes of inputs and outputs), keeps the warm start (the previous plan
shifted by one sample) and returns ``(u0, ok, info)`` like ``runtime.control.mpc.MpcSolver``
so that ``runtime.control.schedule.mpc_law`` falls back to the LQG on a failed tick.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from runtime.errors import ArtifactError

SYMBOL = "nmpc_tick"
# the casadi C API the loader needs, each "<symbol>_<suffix>" (casadi CodeGenerator)
API_SUFFIXES = ("work", "n_in", "n_out", "sparsity_in", "sparsity_out", "incref", "checkout")
FEASIBILITY_TOL = 1e-8  # normalised input units: bound and slew violation accepted


@dataclass(frozen=True)
class NmpcParams:
    """What the runtime needs besides the library (normalised units).

    Attributes:
        n_states: n, the LQG estimate's size the library takes as x0.
        horizon: N. u_min, u_max: input range; du_max: slew per outer tick.
        time_limit: a tick slower than this [s] is an overrun: ok False, LQG input used.
        startup_iterations: SQP steps (calls of the generated step) on a cold start, the
            first tick and the one after a failure; 1 on a warm start (real-time iteration).
    """

    n_states: int
    horizon: int
    u_min: float
    u_max: float
    du_max: float
    time_limit: float = 2e-3
    startup_iterations: int = 1


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


_INT = ctypes.c_longlong  # casadi_int of the generated code (long long int)
_REAL_P = ctypes.POINTER(ctypes.c_double)


def open_library(path: Path, sha256: str, symbol: str, params: NmpcParams) -> ctypes.CDLL:
    """Open the library after checking its hash, symbols and signature.

    Raises:
        ArtifactError: ``nmpc.library`` (missing, unreadable or not loadable),
            ``nmpc.sha256`` (bytes differ from the record) or ``nmpc.symbol`` (a symbol
            missing or a signature that is not the tick's for ``params``).
    """
    path = Path(path)
    if not path.is_file():
        raise ArtifactError("nmpc.library", f"{path.name} is missing from the artifact")
    digest = sha256_file(path)
    if digest != sha256:
        raise ArtifactError("nmpc.sha256", f"{path.name} has SHA-256 {digest}, recorded {sha256}")
    try:
        lib = ctypes.CDLL(str(path.resolve()))
    except OSError as exc:
        raise ArtifactError("nmpc.library", f"cannot be loaded: {exc}") from None
    for name in (symbol, *(f"{symbol}_{s}" for s in API_SUFFIXES)):
        if not hasattr(lib, name):
            raise ArtifactError("nmpc.symbol", f"the library does not export {name!r}")
    n, n_h = params.n_states, params.horizon
    expect_in, expect_out = [n, 1, n * (n_h + 1), n_h], [n * (n_h + 1), n_h, n_h, 1]
    getattr(lib, f"{symbol}_n_in").restype = _INT
    getattr(lib, f"{symbol}_n_out").restype = _INT
    for kind, want in (("in", expect_in), ("out", expect_out)):
        count = int(getattr(lib, f"{symbol}_n_{kind}")())
        sparsity = getattr(lib, f"{symbol}_sparsity_{kind}")
        sparsity.restype, sparsity.argtypes = ctypes.POINTER(_INT), [_INT]
        sizes = []
        for i in range(count):
            sp = sparsity(i)
            sizes.append(int(sp[0]) * int(sp[1]))  # dense column vectors: rows x cols
        if sizes != want:
            raise ArtifactError(
                "nmpc.symbol",
                f"{symbol} has {kind}puts of sizes {sizes}; the tick for n = {n}, N = {n_h} "
                f"has {want}",
            )
    return lib


class NmpcTick:
    """The generated tick through ctypes, stateless: ``tick(x0, u_prev, X, U)``.

    Args:
        path: the shared library. sha256: its recorded digest. symbol: the tick's name.
        params: :class:`NmpcParams` (the sizes the signature must have).

    Raises:
        ArtifactError: from :func:`open_library`.
    """

    def __init__(self, path: Path, sha256: str, symbol: str, params: NmpcParams):
        self.params, self.sha256 = params, sha256
        self._lib = open_library(path, sha256, symbol, params)
        lib, n, n_h = self._lib, params.n_states, params.horizon
        getattr(lib, f"{symbol}_incref")()
        self._mem = int(getattr(lib, f"{symbol}_checkout")())
        sizes = [_INT() for _ in range(4)]
        getattr(lib, f"{symbol}_work")(*(ctypes.byref(s) for s in sizes))
        n_arg, n_res, n_iw, n_w = (s.value for s in sizes)
        self._in = [np.zeros(n), np.zeros(1), np.zeros(n * (n_h + 1)), np.zeros(n_h)]
        self._out = [np.zeros(n * (n_h + 1)), np.zeros(n_h), np.zeros(n_h), np.zeros(1)]
        self._iw = (_INT * max(n_iw, 1))()
        self._w = (ctypes.c_double * max(n_w, 1))()
        self._arg = (_REAL_P * max(n_arg, 4))(*(a.ctypes.data_as(_REAL_P) for a in self._in))
        self._res = (_REAL_P * max(n_res, 4))(*(r.ctypes.data_as(_REAL_P) for r in self._out))
        self._fn = getattr(lib, symbol)
        self._fn.restype = ctypes.c_int

    def __call__(self, x0, u_prev: float, plan_x, plan_u):
        """One real-time-iteration step from the warm start (``plan_x`` (n (N+1),),
        ``plan_u`` (N,)) at ``x0`` (n,) after ``u_prev``.

        Returns:
            (code (int, 0 on success), X+ (n (N+1),), U+ (N,), u0): fresh arrays.
        """
        self._in[0][:], self._in[1][0], self._in[2][:], self._in[3][:] = x0, u_prev, plan_x, plan_u
        code = int(self._fn(self._arg, self._res, self._iw, self._w, self._mem))
        return code, self._out[0].copy(), self._out[1].copy(), float(self._out[3][0])


class Plan(NamedTuple):
    """The NMPC's warm start between ticks: states X (n (N+1),), inputs U (N,) and whether
    they are a plan (False: the next tick cold-starts from x0 held, u = 0)."""

    x: np.ndarray
    u: np.ndarray
    warm: bool


def cold_plan(params: NmpcParams) -> Plan:
    """The plan before the first tick (and after a failed one)."""
    n, n_h = params.n_states, params.horizon
    return Plan(np.zeros(n * (n_h + 1)), np.zeros(n_h), False)


def nmpc_step(tick, params: NmpcParams, x0, u_prev: float, plan: Plan):
    """One outer tick of the NMPC, the same arithmetic for every driver (the runtime's
    :class:`NmpcSolver`, the jax closed loop's callback).

    The warm start is ``plan`` shifted by one sample; when it is not warm, x0 held with
    u = 0, from which ``params.startup_iterations`` SQP steps are taken (each from the
    previous one's plan); ``u_prev`` is clipped to [u_min, u_max]. Never raises on bad values: a
    non-finite state, a nonzero return code or a plan that breaks the input bounds or the
    slew limit by more than FEASIBILITY_TOL (NaN included) is a failed tick.

    Args:
        tick: ``tick(x0, u_prev, X, U) -> (code, X+, U+, u0)`` (:class:`NmpcTick`).
        x0: (n,) LQG estimate (normalised); u_prev: the input applied last tick.
    Returns:
        (u0 (NaN when failed), ok, status (str), the next :class:`Plan`).
    """
    n = params.n_states
    try:
        x0 = np.asarray(x0, float).reshape(n)
        u_prev = min(max(float(u_prev), params.u_min), params.u_max)
    except (TypeError, ValueError):
        return math.nan, False, "malformed input", cold_plan(params)
    if not (math.isfinite(float(x0 @ x0)) and math.isfinite(u_prev)):
        return math.nan, False, "non-finite state", cold_plan(params)
    if plan.warm:  # shift the previous plan by one sample
        xs = np.concatenate([plan.x[n:], plan.x[-n:]])
        us = np.concatenate([plan.u[1:], plan.u[-1:]])
        steps = 1
    else:
        xs, us = np.tile(x0, params.horizon + 1), np.zeros(params.horizon)
        steps = params.startup_iterations
    for _ in range(steps):
        code, xs, us, u0 = tick(x0, u_prev, xs, us)
        if code != 0:
            return math.nan, False, f"return code {code}", cold_plan(params)
    x_next, u_next = xs, us
    before = np.concatenate([[u_prev], u_next[:-1]])
    violation = max(
        float(np.max(u_next - params.u_max)),
        float(np.max(params.u_min - u_next)),
        float(np.max(np.abs(u_next - before))) - params.du_max,
    )
    if not violation <= FEASIBILITY_TOL:  # NaN fails here too
        status = f"infeasible plan (violated by {violation:.3g})"
        return math.nan, False, status, cold_plan(params)
    return u0, True, "solved", Plan(x_next, u_next, True)


class NmpcSolver:
    """The generated tick, warm-started, with the ``MpcSolver`` interface (``solve``).

    Args:
        path: the shared library. sha256: its recorded digest. symbol: the tick's name.
        params: :class:`NmpcParams`.

    Raises:
        ArtifactError: from :func:`open_library`.
    """

    def __init__(self, path: Path, sha256: str, symbol: str, params: NmpcParams):
        self.params = params
        self._tick = NmpcTick(path, sha256, symbol, params)
        self._plan = cold_plan(params)

    def reset(self) -> None:
        """Forget the warm start: the next tick starts from x0 held over the horizon, u = 0."""
        self._plan = cold_plan(self.params)

    def solve(self, x0, u_prev: float) -> tuple[float, bool, dict[str, Any]]:
        """One outer tick at the estimate ``x0`` (n,) after the input ``u_prev``
        (:func:`nmpc_step`); a tick over ``time_limit`` is failed as well. A failed tick
        returns u0 NaN, ok False and resets the warm start; the caller uses its LQG input.

        Returns:
            (u0, ok, info) with info's ``status`` (str) and ``solve_time_s`` [s].
        """
        start = time.perf_counter()
        u0, ok, status, plan = nmpc_step(self._tick, self.params, x0, u_prev, self._plan)
        elapsed = time.perf_counter() - start
        if ok and elapsed > self.params.time_limit:
            u0, ok, status, plan = (
                math.nan,
                False,
                f"overrun ({elapsed * 1e3:.3f} ms)",
                cold_plan(self.params),
            )
        self._plan = plan
        return u0, ok, {"status": status, "solve_time_s": elapsed}


@dataclass(frozen=True)
class NmpcArtifact:
    """An artifact's NMPC: ``params``, the library's path, its recorded SHA-256 and symbol,
    and the C source's path (carried for audit and rebuild; never compiled at run time)."""

    params: NmpcParams
    library: Path
    sha256: str
    symbol: str
    source: Path

    def solver(self, **overrides: Any) -> NmpcSolver:
        """A fresh :class:`NmpcSolver` (``overrides``: fields of ``params``, e.g. time_limit)."""
        params = NmpcParams(**{**self.params.__dict__, **overrides})
        return NmpcSolver(self.library, self.sha256, self.symbol, params)

    def tick(self) -> NmpcTick:
        """The library's stateless :class:`NmpcTick` (for a driver that keeps the plan)."""
        return NmpcTick(self.library, self.sha256, self.symbol, self.params)
