"""--out safety (runtime.outdir): a command replaces only what the workbench wrote.

Each case is a hostile use of a real command (issue "Nothing lost", items 1, 2, 9, 14):
``--out .``, ``--out`` holding the input, a directory of the user's, a file, /proc, a stage
left by a killed run; and the replacement of a directory the workbench did write.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from runtime import cli as deploy_cli
from runtime.errors import ConfigError
from runtime.outdir import MANIFEST, check_output_dir, staged_output
from runtime.telemetry import TelemetryWriter
from synthesis import cli as synthesize_cli

ROOT = Path(__file__).resolve().parents[1]


def _log(path: Path, n: int = 20) -> Path:
    with TelemetryWriter(path) as writer:
        for k in range(n):
            writer.log_tick(tick=k, t=k / 200.0, p_a=1e5, alpha=0.01 * k)
    return path


@pytest.fixture
def log(tmp_path) -> Path:
    return _log(tmp_path / "logs" / "run.mcap")


def _tree(path: Path) -> dict[str, bytes]:
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in path.rglob("*") if p.is_file()}


def test_out_dot_is_refused_and_deletes_nothing(tmp_path, monkeypatch, capsys):
    (tmp_path / "keep").write_text("mine")
    monkeypatch.chdir(tmp_path)
    code = synthesize_cli.main(
        ["emit", "--controller", "lqg-aware", "--out", ".", "--duration", "1"]
    )
    assert code == 2
    assert "current directory" in capsys.readouterr().err
    assert sorted(os.listdir(tmp_path)) == ["keep"]
    assert (tmp_path / "keep").read_text() == "mine"


def test_out_parent_of_cwd_is_refused(tmp_path, monkeypatch):
    (tmp_path / "sub").mkdir()
    monkeypatch.chdir(tmp_path / "sub")
    with pytest.raises(ConfigError, match="current directory"):
        check_output_dir("..")


def test_out_holding_the_input_is_refused(log, capsys):
    before = _tree(log.parent)
    assert deploy_cli.main(["inspect", str(log), "--out", str(log.parent)]) == 2
    assert "holds the input" in capsys.readouterr().err
    assert _tree(log.parent) == before


def test_user_directory_is_refused_with_its_files_intact(log, tmp_path, capsys):
    mine = tmp_path / "results"
    mine.mkdir()
    (mine / "notes.txt").write_text("do not lose")
    assert deploy_cli.main(["inspect", str(log), "--out", str(mine)]) == 2
    assert "did not write" in capsys.readouterr().err
    assert _tree(mine) == {"notes.txt": b"do not lose"}


def test_workbench_output_is_replaced_but_a_foreign_file_in_it_blocks(log, tmp_path, capsys):
    out = tmp_path / "inspected"
    assert deploy_cli.main(["inspect", str(log), "--out", str(out)]) == 0
    manifest = json.loads((out / MANIFEST).read_text())
    assert sorted(manifest["files"]) == ["events.parquet", "telemetry.png", "ticks.parquet"]
    assert deploy_cli.main(["inspect", str(log), "--out", str(out)]) == 0  # ours: replaced
    (out / "added-by-user.csv").write_text("1,2\n")
    assert deploy_cli.main(["inspect", str(log), "--out", str(out)]) == 2
    assert "added-by-user.csv" in capsys.readouterr().err
    assert (out / "added-by-user.csv").read_text() == "1,2\n"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no stage


def test_file_and_system_paths_are_refused_without_a_stage(log, tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("x")
    for out in (target, Path("/proc/workbench-out"), target / "below"):
        assert deploy_cli.main(["inspect", str(log), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --out:") and "Traceback" not in err
    assert target.read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "logs"]


def test_failure_inside_the_stage_keeps_the_previous_output(tmp_path):
    out = tmp_path / "out"
    with staged_output(out) as stage:
        (stage / "a.txt").write_text("first")
    with pytest.raises(KeyboardInterrupt), staged_output(out) as stage:
        (stage / "a.txt").write_text("second")
        raise KeyboardInterrupt
    assert (out / "a.txt").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_stage_of_a_killed_run_is_cleared_by_the_next(tmp_path):
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        text=True,
        capture_output=True,
        check=True,
    )
    stale = tmp_path / ".out.stage-killed"
    stale.mkdir()
    (stale / ".stage-owner").write_text(dead.stdout.strip())
    (stale / "partial.parquet").write_text("half")
    foreign = tmp_path / ".out.stage-notours"  # no owner file: not ours, left alone
    foreign.mkdir()
    with staged_output(tmp_path / "out") as stage:
        (stage / "a.txt").write_text("ok")
    assert not stale.exists() and foreign.exists()


def test_inspect_json_is_pure_and_names_the_final_paths(log, tmp_path):
    out = tmp_path / "o"
    run = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "inspect", str(log), "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    summary = json.loads(run.stdout)  # nothing but the JSON on stdout
    assert summary["ticks"] == 20 and summary["damage"] is None
    for path in summary["files"].values():
        assert Path(path).parent == out and Path(path).is_file()


def test_corrupted_log_is_not_reported_as_truncated(log, tmp_path, capsys):
    data = bytearray(log.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 32] = b"\xff" * 32
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    assert deploy_cli.main(["inspect", str(bad), "--out", str(tmp_path / "o1")]) == 5
    captured = capsys.readouterr()
    assert "corrupted" in captured.out and "corrupted" in captured.err
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[:middle])
    assert deploy_cli.main(["inspect", str(cut), "--out", str(tmp_path / "o2")]) == 0
    assert "truncated" in capsys.readouterr().out


def test_log_never_overwrites_a_foreign_file(tmp_path):
    notes = tmp_path / "notes.mcap"
    notes.write_text("my notes")
    with pytest.raises(ConfigError, match="not a telemetry log"):
        TelemetryWriter(notes)
    assert notes.read_text() == "my notes"
    ours = _log(tmp_path / "ours.mcap")
    _log(ours, n=3)  # a log the workbench wrote may be replaced
    assert ours.stat().st_size > 0


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "studies/scenarios/open_loop.toml", "--out", "{tmp}/o", "--seed", "-1"],
        ["run", "studies/paper.toml", "--out", "{tmp}/o", "--seed", "-1"],
        ["emit", "--controller", "lqg-aware", "--out", "{tmp}/o", "--seed", "-1"],
        ["identify", "valve", "--simulate", "--seed", "-1"],
        ["emit", "--controller", "lqg-aware", "--out", "{tmp}/o", "--seed", str(2**40)],
    ],
)
def test_bad_seed_is_a_usage_error(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    with pytest.raises(SystemExit) as exit_:
        synthesize_cli.main([a.format(tmp=tmp_path) for a in argv])
    assert exit_.value.code == 2
    assert "--seed" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_binary_and_misnamed_csv_are_clear_errors(log, tmp_path, capsys):
    misnamed = tmp_path / "arm.csv"
    misnamed.write_bytes(log.read_bytes())
    assert synthesize_cli.main(["identify", "arm", str(misnamed)]) == 2
    assert "MCAP" in capsys.readouterr().err
    binary = tmp_path / "valve.csv"
    binary.write_bytes(b"dc,p_up,p_down,mdot\n\xff\xfe\x00,1,2,3\n")
    assert synthesize_cli.main(["identify", "valve", str(binary)]) == 2
    assert "UTF-8" in capsys.readouterr().err
