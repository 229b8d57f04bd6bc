"""Shared command-line plumbing for ``synthesize`` and ``deploy``.

Bad input (:class:`~runtime.errors.ConfigError`) prints one line naming the key and
exits with code 2; an output directory is only created once the inputs are validated,
and a command that fails part-way removes what it started (see :func:`staged_output`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

from runtime.errors import ConfigError, SafetyError

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT, EXIT_NO_CANDIDATE = 0, 1, 2, 3


def run_main(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse ``argv``, run ``args.func(args)`` and map known errors to exit codes."""
    args = parser.parse_args(argv)
    try:
        code = int(args.func(args) or 0)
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


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return _jsonable(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def print_json(summary: dict) -> None:
    """Print a machine-readable summary on stdout (non-finite floats become null)."""
    print(json.dumps(_jsonable(summary), indent=2, allow_nan=False))


@contextlib.contextmanager
def staged_output(out: str | Path):
    """Yield a temporary directory that replaces ``out`` only if the block succeeds.

    A failure part-way leaves ``out`` as it was (absent, or with its previous contents).
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    if out.exists():
        shutil.rmtree(out)
    stage.rename(out)


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--json", action="store_true", help="print a machine-readable summary on stdout"
    )
