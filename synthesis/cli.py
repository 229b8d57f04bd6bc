"""The ``synthesize`` command: a thin dispatcher over ``synthesis.commands.*``.

Exit codes: 0 done; 2 bad input (the message names the key, the value and the fix);
3 a study finished but no candidate met its requirements; 1 an unexpected internal error.
"""

from __future__ import annotations

import argparse
import importlib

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
    enable_float64()  # before any jax array is made (see synthesis.jaxsetup)
    return run_main(build_parser(), argv)


def console() -> None:
    """The ``synthesize`` console script: :func:`main`, then the process exit."""
    console_main(main)


if __name__ == "__main__":
    console()
