"""Shared command-line plumbing for ``synthesize`` and ``deploy``.

Exit codes (every command): 0 done; 1 internal error, or stdout closed early; 2 bad input
(one line naming the key, the value and the fix; nothing written under ``--out``); 3 a
study finished but no candidate met its requirements; 4 a run ended in a safe state
(supervisor trip, device lost, refused to arm); 5 partial: the input was damaged (a
corrupted log) and the outputs cover only its readable part, or some tasks of a study
raised and the outputs cover the rest (``synthesize run``: ``failed_tasks``); 130
interrupted by SIGINT (Ctrl-C), 143 by SIGTERM: one line on stderr, the previous
``--out`` intact, the stage removed.
``--out`` is checked before any work starts (:func:`runtime.outdir.check_output_dir`)
and written through :func:`runtime.outdir.staged_output`.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

from runtime import interrupts
from runtime.errors import ConfigError, SafetyError
from runtime.fileio import dumps_json
from runtime.outdir import check_output_dir, staged_output

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT, EXIT_NO_CANDIDATE, EXIT_SAFE_STOP = 0, 1, 2, 3, 4
EXIT_PARTIAL = 5
EXIT_SIGINT, EXIT_SIGTERM = 128 + signal.SIGINT, 128 + signal.SIGTERM
SEED_MAX = 2**32 - 1


def input_paths(args: argparse.Namespace) -> list[Path]:
    """Every path argument of a command other than ``--out`` (its inputs)."""
    found = []
    for name, value in vars(args).items():
        values = value if isinstance(value, list) else [value]
        found += [v for v in values if isinstance(v, Path) and name != "out"]
    return found


@contextlib.contextmanager
def output_stage(args: argparse.Namespace) -> Iterator[Path]:
    """:func:`runtime.outdir.staged_output` for ``args.out``, guarding the command's inputs."""
    command = " ".join(str(getattr(args, k, "")) for k in ("command", "experiment")).strip()
    with staged_output(args.out, inputs=input_paths(args), command=command) as stage:
        yield stage


def _shown(text: str) -> str:
    return repr(text if len(text) <= 24 else text[:20] + "...")


def number(lo: float, hi: float, unit: str = "", *, open_lo: bool = False):
    """argparse type: a finite float in [lo, hi] (``(lo, hi]`` with ``open_lo``); the
    usage error names the flag, the value and the range."""
    span = f"{'(' if open_lo else '['}{lo:g}, {hi:g}]{' ' + unit if unit else ''}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{_shown(text)} is not a number") from None
        above = value > lo if open_lo else value >= lo
        if not (math.isfinite(value) and above and value <= hi):
            raise argparse.ArgumentTypeError(f"{_shown(text)} is not in {span}")
        return value

    parse.__name__ = "number"
    return parse


def integer(lo: int, hi: int):
    """argparse type: an integer in [lo, hi] (usage error naming the flag otherwise)."""

    def parse(text: str) -> int:
        if len(text) > 24 or not text.strip().lstrip("+-").isdigit():
            raise argparse.ArgumentTypeError(f"{_shown(text)} is not an integer")
        value = int(text)
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{value} is not in [{lo}, {hi}]")
        return value

    parse.__name__ = "integer"
    return parse


seed = integer(0, SEED_MAX)
seed.__doc__ = "argparse type of ``--seed``: an integer in [0, 2**32 - 1]."


def run_main(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse ``argv``, check ``--out`` (if the command has one), run ``args.func(args)``
    and map known errors and interrupts to the exit codes of this module."""
    args = parser.parse_args(argv)
    with interrupts.handled():
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    try:
        if getattr(args, "out", None) is not None:
            check_output_dir(args.out, input_paths(args))
        code = int(args.func(args) or 0)
        interrupts.raise_if_pending()
        sys.stdout.flush()  # inside the try: a reader that left shows here, not at exit
        return code
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except SafetyError as exc:
        print(f"refused: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:  # the reader of stdout left (``| head``): no traceback
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_ERROR
    except KeyboardInterrupt:
        return _interrupted("SIGINT", EXIT_SIGINT)
    except interrupts.Terminated:
        return _interrupted("SIGTERM", EXIT_SIGTERM)


def console_main(main) -> None:
    """Run a console script's ``main() -> int`` with the interrupt handlers installed
    from the start (parser construction and the command modules' imports included), then
    end the process with its code (:func:`exit_process`)."""
    with interrupts.handled():
        try:
            code = main()
        except KeyboardInterrupt:
            code = _interrupted("SIGINT", EXIT_SIGINT)
        except interrupts.Terminated:
            code = _interrupted("SIGTERM", EXIT_SIGTERM)
    exit_process(code)


def exit_process(code: int) -> None:
    """End a command-line process with ``code``. After an interrupt the interpreter's
    normal shutdown is skipped (``os._exit``, streams flushed first): with jax's compiler
    threads caught mid-work, that shutdown crashed with SIGSEGV in 5 of 8 interrupted
    ``synthesize run`` processes measured here, turning exit 130/143 into 139."""
    if code in (EXIT_SIGINT, EXIT_SIGTERM):
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError, ValueError):
                stream.flush()
        os._exit(code)
    sys.exit(code)


def _interrupted(name: str, code: int) -> int:
    print(f"interrupted ({name}): stopped; previous outputs left as they were", file=sys.stderr)
    return code


def print_json(summary: dict) -> None:
    """Print a machine-readable summary on stdout (:func:`runtime.fileio.dumps_json`:
    non-finite floats become null, with ``<key>_reason`` next to them)."""
    print(dumps_json(summary))


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--json", action="store_true", help="print a machine-readable summary on stdout"
    )
