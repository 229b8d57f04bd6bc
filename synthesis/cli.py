"""The ``synthesize`` command: a thin dispatcher over ``synthesis.commands.*``.

Exit codes: 0 done; 2 bad input (the message names the key, the value and the fix);
3 a study finished but no candidate met its requirements; 1 an unexpected internal error.
"""

from __future__ import annotations

import argparse
import importlib
import os

from threadpoolctl import threadpool_limits

from runtime.cliutil import console_main, run_main
from synthesis.jaxsetup import enable_float64

# Each module defines ``add_parser(subparsers)``, which registers a sub-command whose
# ``func(args) -> int`` does the work.
COMMAND_MODULES = (
    "simulate",
    "linearize",
    "identify",
    "design",
    "emit",
    "run",
    "bench",
    "calibrate",
    "reach",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="synthesize",
        description="Controller-synthesis workbench for the pneumatic soft arm (seed paper).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"synthesis.commands.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one ``synthesize`` command with float64 jax and single-threaded BLAS.

    OpenBLAS's worker threads spin between calls: on a loaded 2-core machine an SVD of
    the closed-loop calibration's 4,000 x 183 Jacobian took 9.1 s with them and 0.08 s
    without, and the jax work beside them ran 2-3 times slower (README, "Calibration").
    The heavy work is jax's, on its own threads; numpy's matrices here are small. An
    explicit OPENBLAS_NUM_THREADS or OMP_NUM_THREADS in the environment is respected.
    """
    enable_float64()  # before any jax array is made (see synthesis.jaxsetup)
    if any(os.environ.get(name) for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")):
        return run_main(build_parser(), argv)
    import scipy.linalg  # noqa: F401  (loads scipy's own OpenBLAS, so the limit covers it)

    with threadpool_limits(limits=1, user_api="blas"):
        return run_main(build_parser(), argv)


def console() -> None:
    """The ``synthesize`` console script: :func:`main`, then the process exit."""
    console_main(main)


if __name__ == "__main__":
    console()
