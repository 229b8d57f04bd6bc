"""Shared CLI plumbing: exit codes and a reader that leaves early."""

import argparse
import os
import subprocess
import sys
import textwrap

from runtime.cliutil import EXIT_BAD_INPUT, EXIT_ERROR, run_main
from runtime.errors import ConfigError


def _parser(func) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="demo")
    p.set_defaults(func=func)
    return p


def test_config_error_exits_2_naming_the_key(capsys):
    def bad(args):
        raise ConfigError("plant.k", "must be > 0, got -1")

    assert run_main(_parser(bad), []) == EXIT_BAD_INPUT
    assert "plant.k" in capsys.readouterr().err


def test_closed_stdout_exits_1_without_a_traceback():
    """``deploy ... --json | head -1``: the reader closes the pipe, no traceback follows."""
    code = textwrap.dedent(
        """
        import argparse
        import time
        from runtime.cliutil import run_main

        def chatty(args):
            print("0")
            print("x" * 40_000)  # over the 8 kB buffer: written to the pipe now
            time.sleep(0.5)  # the reader reads one line and leaves meanwhile
            print("tail")  # buffered: reaches the closed pipe only at the final flush

        p = argparse.ArgumentParser()
        p.set_defaults(func=chatty)
        raise SystemExit(run_main(p, []))
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env
    )
    assert proc.stdout.readline() == b"0\n"
    proc.stdout.close()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == EXIT_ERROR
    assert b"Traceback" not in err
