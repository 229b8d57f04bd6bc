"""Hostile command-line values (issue "Nothing lost", item 10): every numeric flag of every
command refuses NaN, infinities, huge, negative and non-numeric values with exit 2 and a
message naming the flag, before any work starts and without writing anything."""

from pathlib import Path

import pytest

from runtime import cli as deploy_cli
from synthesis import cli as synthesize_cli

BAD_VALUES = ("nan", "inf", "-inf", "-1e9", "1e400", "abc", "9" * 5000)

# (main, command prefix, flag); each flag takes one number and none of BAD_VALUES
SYNTHESIZE_FLAGS = [
    (["simulate", "studies/scenarios/open_loop.toml", "--out", "{tmp}/o"], "--seed"),
    (["run", "studies/paper.toml", "--out", "{tmp}/o"], "--seed"),
    (["emit", "--controller", "lqg-aware", "--out", "{tmp}/o"], "--seed"),
    (["emit", "--controller", "lqg-aware", "--out", "{tmp}/o"], "--duration"),
    (["emit", "--controller", "lqg-aware", "--out", "{tmp}/o"], "--jitter-bar"),
    (["emit", "--controller", "lqg-aware", "--out", "{tmp}/o"], "--substeps"),
    (["design", "--controller", "lqg-aware"], "--tau-p"),
    (["design", "--controller", "lqg-aware"], "--rate"),
    (["identify", "valve", "--simulate"], "--seed"),
    (["identify", "arm", "--simulate"], "--seed"),
    (["identify", "arm", "--simulate"], "--period"),
    (["identify", "arm", "--simulate"], "--average"),
    (["identify", "arm", "--simulate"], "--discard"),
    (["identify", "arm", "--simulate"], "--fmin"),
    (["identify", "arm", "--simulate"], "--fmax"),
    (["identify", "arm", "--simulate"], "--dp-peak"),
    (["bench", "sim"], "--seed"),
    (["bench", "sim"], "--grad-batch"),
    (["bench", "sim"], "--batches"),
    (["bench", "mpc"], "--seed"),
    (["bench", "mpc"], "--solves"),
    (["bench", "mpc"], "--cvxpy-solves"),
    (["bench", "nmpc"], "--seed"),
    (["bench", "nmpc"], "--solves"),
    (["bench", "nmpc"], "--horizon"),
    (["design", "--controller", "nmpc"], "--horizon"),
    (["reach", "studies/envelope.toml", "--out", "{tmp}/o"], "--horizon"),
    (["reach", "studies/envelope.toml", "--out", "{tmp}/o"], "--substeps"),
]


def _exit_code(main, argv) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's usage errors
        return exc.code


@pytest.mark.parametrize(("prefix", "flag"), SYNTHESIZE_FLAGS, ids=lambda x: str(x))
def test_synthesize_numeric_flags_refuse_bad_values(prefix, flag, tmp_path, capsys):
    for value in BAD_VALUES:
        argv = [a.format(tmp=tmp_path) for a in prefix] + [flag, value]
        code = _exit_code(synthesize_cli.main, argv)
        err = capsys.readouterr().err
        assert code == 2, (argv, err)
        assert flag in err and "Traceback" not in err, (argv, err)
        assert list(tmp_path.iterdir()) == [], argv


ARTIFACT = "tests/data/lqg-aware-artifact"
DEPLOY_FLAGS = [
    ([ARTIFACT, "--lockstep"], "--duration"),
    ([ARTIFACT, "--lockstep"], "--substeps"),
    ([ARTIFACT, "--lockstep"], "--beta0"),
    ([ARTIFACT, "--lockstep"], "--seed"),
    ([ARTIFACT, "--plant", "udp", "--peer-port", "9", "--key-env", "K"], "--port"),
    ([ARTIFACT, "--plant", "udp", "--port", "0", "--key-env", "K"], "--peer-port"),
    (["bench", ARTIFACT], "--duration"),
    (["bench", ARTIFACT], "--seed"),
    (["emulate", "--peer-port", "9", "--key-env", "K"], "--port"),
    (["emulate", "--port", "0", "--key-env", "K"], "--peer-port"),
    (["emulate", "--port", "0", "--peer-port", "9", "--key-env", "K"], "--seed"),
    (["emulate", "--port", "0", "--peer-port", "9", "--key-env", "K"], "--substeps"),
    (["emulate", "--port", "0", "--peer-port", "9", "--key-env", "K"], "--drop-commands"),
]


@pytest.mark.parametrize(("prefix", "flag"), DEPLOY_FLAGS, ids=lambda x: str(x))
def test_deploy_numeric_flags_refuse_bad_values(prefix, flag, capsys, monkeypatch):
    monkeypatch.chdir(Path(__file__).resolve().parents[1])
    monkeypatch.setenv("K", "00" * 32)
    for value in BAD_VALUES:
        code = _exit_code(deploy_cli.main, [*prefix, flag, value])
        err = capsys.readouterr().err
        assert code == 2, ([*prefix, flag, value], err)
        assert flag in err and "Traceback" not in err, ([*prefix, flag, value], err)
