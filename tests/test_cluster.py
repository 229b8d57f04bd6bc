"""Studies as tasks on a Dask cluster (issue 15): identical numbers, nothing lost.

The study is the tiniest that still splits: 2 candidates x (4 train runs + 6 held-out
runs: 2 seeds x nominal + 2 draws), 1 s, 4 runs per task (so each candidate has a full
held-out task and a padded one, and every task one batch shape). The in-process
reference is computed once per module; its compilation is persisted to a directory of
the module's own, from which the workers load it.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from runtime.cliutil import EXIT_BAD_INPUT, EXIT_PARTIAL, EXIT_SIGINT
from runtime.errors import ConfigError
from runtime.tables import read_parquet
from synthesis import cluster, tasks, tune
from synthesis.cli import main
from synthesis.evaluate import run_set
from synthesis.jaxsetup import CACHE_ENV, compilation_cache_dir, enable_compilation_cache
from synthesis.study import load_study
from synthesis.taskcache import TaskCache, side_directory

TINY = """
[study]
name = "tiny"
duration = { value = 1.0, unit = "s" }
substeps = 5
pwm = "averaged"
seed = 3

[scenarios]
heldout_seeds = 2
heldout_draws = 2
train_seeds = 2
train_draws = 1

[scenarios.uncertainty]
"arm.k" = 0.2
"valve.a0" = 0.5

[[candidate]]
name = "paper-lqg"
design = "lqg-paper"

[[candidate]]
name = "paper-lqg-jitter"
design = "lqg-paper"
jitter = { value = 0.04, unit = "bar" }

[selection]
require = { balanced_rate = [">=", 0.5] }
minimize = "alpha_p2p_deg"
baseline = "paper-lqg"

[cluster]
runs_per_task = 4
"""
RUNS_PER_TASK = 4


def _same(a: dict, b: dict) -> bool:
    """Bit for bit (NaN where NaN), same keys."""
    return a.keys() == b.keys() and all(
        np.array_equal(
            np.asarray(a[k]), np.asarray(b[k]), equal_nan=np.asarray(a[k]).dtype.kind == "f"
        )
        for k in a
    )


def _table_matches(table: dict, expected) -> bool:
    """metrics.parquet's per-run rows hold exactly the ``Evaluated`` metrics."""
    for which, per_candidate in expected.metrics.items():
        for name, metrics in per_candidate.items():
            rows = (table["candidate"] == name) & (table["stat"] == "run") & (table["set"] == which)
            if not _same({k: table[k][rows] for k in metrics}, metrics):
                return False
    return True


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiny") / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def jax_cache(tmp_path_factory):
    """A persistent compilation cache shared with the workers (through the env): the
    session's (tests/conftest.py), or one for this module when the caller turned it off."""
    if compilation_cache_dir() is not None:
        yield compilation_cache_dir()
        return
    directory = str(tmp_path_factory.mktemp("jaxcache"))
    os.environ[CACHE_ENV] = directory
    enable_compilation_cache(directory)
    yield directory
    jax.config.update("jax_compilation_cache_dir", None)
    from jax._src import compilation_cache

    compilation_cache.reset_cache()
    os.environ[CACHE_ENV] = "off"


@pytest.fixture(scope="module")
def reference(tiny, jax_cache):
    """The study's held-out evaluation in-process: (study, sets, Evaluated)."""
    study = load_study(tiny)
    sets = {w: run_set(study, w) for w in ("train", "heldout")}
    return (
        study,
        sets,
        tasks.evaluate_tasks(study, list(study.candidates), sets, runs_per_task=RUNS_PER_TASK),
    )


# --- plan, spec and table: no simulation -------------------------------------------


def test_the_plan_pads_the_last_task_to_the_batch_shape(tiny):
    study = load_study(tiny)
    plan = tasks.plan(study.candidates, {"heldout": run_set(study, "heldout")}, 4)
    assert [(t.name, len(t.labels), t.size) for t in plan] == [
        ("paper-lqg/heldout/0", 4, 4),
        ("paper-lqg/heldout/1", 2, 4),
        ("paper-lqg-jitter/heldout/0", 4, 4),
        ("paper-lqg-jitter/heldout/1", 2, 4),
    ]
    labels = run_set(study, "heldout").labels
    assert [lab for t in plan[:2] for lab in t.labels] == labels  # every run once, in order
    whole = tasks.plan(study.candidates, {"heldout": run_set(study, "heldout")}, 64)
    assert [(len(t.labels), t.size) for t in whole] == [(6, 6), (6, 6)]  # as before: one call


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("local:2", cluster.ClusterSpec(workers=2)),
        ("tcp://127.0.0.1:8786", cluster.ClusterSpec(address="tcp://127.0.0.1:8786")),
        ("tcp://node-7.lab:9000", cluster.ClusterSpec(address="tcp://node-7.lab:9000")),
    ],
)
def test_cluster_specs_parse(text, expected):
    assert cluster.parse_spec(text) == expected


@pytest.mark.parametrize(
    "text", ["local", "local:0", "local:x", "tcp://host", "tcp://h:70000", "udp://h:1", ""]
)
def test_a_spec_that_does_not_parse_exits_2_before_any_work(tiny, tmp_path, capsys, text):
    out = tmp_path / "out"
    assert main(["run", str(tiny), "--out", str(out), "--cluster", text]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "--cluster" in err and "local:N" in err
    assert not out.exists() and not side_directory(out).exists()


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"address": "local:-1"}, "cluster.address"),
        ({"runs_per_task": 0}, "cluster.runs_per_task"),
        ({"runs_per_task": 2.5}, "cluster.runs_per_task"),
        ({"workers": 3}, "cluster.workers"),
    ],
)
def test_a_bad_cluster_table_names_its_key(table, key):
    with pytest.raises(ConfigError) as err:
        cluster.cluster_table({"cluster": table})
    assert err.value.key == key


def _cache_with_one_task(out, key, name):
    cache = TaskCache.open(out, key, name, resume=False)
    task = tasks.Task("c", "heldout", 0, ((1000, 0),), 1)
    cache.store(task, tasks.TaskResult({"balanced_rate": np.ones(1)}, None, 0.5))
    return cache, task


def test_a_cache_is_made_by_the_first_finished_task_and_read_back(tmp_path):
    out = tmp_path / "out"
    TaskCache.open(out, "a" * 64, "first", resume=False)
    assert list(tmp_path.iterdir()) == []  # nothing finished, nothing written
    cache, task = _cache_with_one_task(out, "a" * 64, "first")
    again = TaskCache.open(out, "a" * 64, "first", resume=True).load(task)
    assert again.metrics["balanced_rate"].tolist() == [1.0] and again.seconds == 0.5
    assert TaskCache.open(out, "a" * 64, "first", resume=False).load(task) is None  # anew


def test_resume_refuses_the_cache_of_another_study(tmp_path):
    out = tmp_path / "out"
    _cache_with_one_task(out, "a" * 64, "first")
    with pytest.raises(ConfigError) as err:
        TaskCache.open(out, "b" * 64, "second", resume=True)
    assert err.value.key == "--resume" and "'first'" in str(err.value)
    assert TaskCache.open(out, "a" * 64, "first", resume=True).key == "a" * 64


def test_a_cache_beside_out_with_foreign_files_is_not_removed(tmp_path):
    out = tmp_path / "out"
    side = _cache_with_one_task(out, "a" * 64, "first")[0].directory
    (side / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError) as err:
        TaskCache.open(out, "a" * 64, "first", resume=False)
    assert err.value.key == "--out" and (side / "notes.txt").read_text() == "mine"


# --- in-process: failures, interrupts and --resume ---------------------------------


def _failing_for(name, exc):
    real = tasks.run_task

    def run_task(study, candidate, runs, task):
        if task.candidate == name and task.index == 1:
            raise exc
        return real(study, candidate, runs, task)

    return run_task


@pytest.mark.slow
def test_a_task_that_raises_is_named_and_resume_reruns_only_it(
    tiny, tmp_path, capsys, monkeypatch, reference
):
    study, sets, expected = reference
    out = tmp_path / "out"
    with monkeypatch.context() as m:
        m.setattr(tasks, "run_task", _failing_for("paper-lqg-jitter", ValueError("bad draw")))
        code = main(["run", str(tiny), "--out", str(out), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code == EXIT_PARTIAL
    (failed,) = summary["failed_tasks"]
    assert failed["task"] == "paper-lqg-jitter/heldout/1"
    assert failed["error"] == "ValueError: bad draw"
    assert failed["inputs"] == {  # the second held-out seed (1000 + seed 3 + 1), draws 1, 2
        "candidate": "paper-lqg-jitter",
        "set": "heldout",
        "seeds": [1004],
        "plants": [1, 2],
        "runs": 2,
    }
    assert [c["name"] for c in summary["candidates"]] == ["paper-lqg"]  # the rest completed
    assert "paper-lqg-jitter/heldout/1 failed" in (out / "report.html").read_text()
    code = main(["run", str(tiny), "--out", str(out), "--json", "--resume"])
    summary = json.loads(capsys.readouterr().out)
    assert code != EXIT_PARTIAL and summary["failed_tasks"] == []
    assert summary["tasks_from_cache"] == 5  # only the failed task ran again
    assert _table_matches(read_parquet(out / "metrics.parquet"), expected)


@pytest.mark.slow
def test_an_interrupted_study_resumes_where_it_stopped(
    tiny, tmp_path, capsys, monkeypatch, reference
):
    out = tmp_path / "out"
    with monkeypatch.context() as m:
        m.setattr(tasks, "run_task", _failing_for("paper-lqg-jitter", KeyboardInterrupt()))
        assert main(["run", str(tiny), "--out", str(out)]) == EXIT_SIGINT
    capsys.readouterr()
    assert not out.exists()  # no partial output, the finished tasks kept beside it
    assert len(list(side_directory(out).glob("*.npz"))) == 5
    main(["run", str(tiny), "--out", str(out), "--json", "--resume"])
    summary = json.loads(capsys.readouterr().out)
    assert summary["tasks_from_cache"] == 5 and summary["failed_tasks"] == []
    assert not side_directory(out).exists() and len(list((out / "tasks").glob("*.npz"))) == 6
    main(["run", str(tiny), "--out", str(out), "--json", "--resume"])
    assert json.loads(capsys.readouterr().out)["tasks_from_cache"] == 6  # nothing done twice


# --- a real scheduler and workers over loopback ------------------------------------


def _dask(*args: str) -> subprocess.Popen:
    """A `dask` CLI child (no preexec_fn: this process has jax loaded)."""
    exe = Path(sys.executable).parent / "dask"
    return subprocess.Popen(
        [str(exe), *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=os.environ
    )


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory, jax_cache):
    """A `dask scheduler` and two `dask worker` processes (no nanny) on 127.0.0.1:
    (address, worker processes)."""
    import distributed

    file = tmp_path_factory.mktemp("dask") / "scheduler.json"
    procs = [
        _dask(
            "scheduler",
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--scheduler-file",
            str(file),
            "--no-dashboard",
        )
    ]
    try:
        end = time.monotonic() + 60
        while not file.exists():
            assert time.monotonic() < end, "the scheduler did not start"
            time.sleep(0.1)
        address = json.loads(file.read_text())["address"]
        workers = [
            _dask("worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard")
            for _ in range(2)
        ]
        procs += workers
        with distributed.Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
        yield address, workers
    finally:
        for p in reversed(procs):  # the workers first, while their scheduler still answers
            p.terminate()
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.mark.slow
def test_workers_of_another_version_are_refused_at_connect(
    scheduler, tiny, tmp_path, capsys, monkeypatch
):
    address, _ = scheduler
    mine = {**cluster.versions(), "softarm-workbench": "0.0.0-other"}
    monkeypatch.setattr(cluster, "versions", lambda: mine)  # the client's, not the workers'
    out = tmp_path / "out"
    assert main(["run", str(tiny), "--out", str(out), "--cluster", address]) == 2
    err = capsys.readouterr().err
    assert "other versions" in err and "0.0.0-other" in err
    assert not out.exists() and not side_directory(out).exists()


def test_an_unreachable_scheduler_exits_2(tiny, tmp_path, capsys, monkeypatch):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 1.0)
    out = tmp_path / "out"
    spec = f"tcp://127.0.0.1:{port}"
    assert main(["run", str(tiny), "--out", str(out), "--cluster", spec]) == 2
    err = capsys.readouterr().err
    assert f"no scheduler answers at '{spec}'" in err
    assert not out.exists() and not side_directory(out).exists()


@pytest.mark.slow
def test_a_worker_killed_mid_study_changes_nothing(scheduler, reference):
    """The workers run the study; when the first task is back, a worker still busy with
    one is killed by its PID; its tasks run again on the other, the metrics identical."""
    import distributed

    address, workers = scheduler
    study, sets, expected = reference
    with distributed.Client(address, timeout="30s") as client:
        pids = client.run(os.getpid)
        killed: list[int] = []

        def on_done(task, outcome):
            if killed:
                return
            busy = [w for w, keys in client.processing().items() if keys]
            assert busy, "no worker was busy: nothing to kill mid-study"
            os.kill(pids[busy[0]], signal.SIGKILL)
            killed.append(pids[busy[0]])

        got = tasks.evaluate_tasks(
            study,
            list(study.candidates),
            sets,
            runs_per_task=RUNS_PER_TASK,
            executor=cluster.dask_executor(client),
            on_done=on_done,
        )
    assert killed and killed[0] in {p.pid for p in workers}
    assert got.failures == []
    for which, per_candidate in expected.metrics.items():
        for name, metrics in per_candidate.items():
            assert _same(got.metrics[which][name], metrics), (which, name)
    assert _same(got.traces["paper-lqg"], expected.traces["paper-lqg"])


@pytest.mark.slow
def test_a_local_cluster_gives_the_in_process_numbers(tiny, tmp_path, capsys, reference):
    _, _, expected = reference
    out = tmp_path / "out"
    main(["run", str(tiny), "--out", str(out), "--cluster", "local:1", "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert summary["failed_tasks"] == [] and summary["tasks_from_cache"] == 0
    assert _table_matches(read_parquet(out / "metrics.parquet"), expected)


def test_cluster_flags_on_a_figure_study_are_refused(tmp_path, capsys):
    fig = Path(__file__).resolve().parents[1] / "studies" / "fig4.toml"
    out = tmp_path / "out"
    for flags in (["--cluster", "local:2"], ["--resume"]):
        assert main(["run", str(fig), "--out", str(out), *flags]) == EXIT_BAD_INPUT
        assert f"{flags[0]}: applies to comparison studies" in capsys.readouterr().err
    assert not out.exists()


# --- gradient tuning: each step's batch as tasks -------------------------------------

TUNED = TINY.replace(
    "[selection]",
    """[tuning]
enabled = true
base = "paper-lqg-jitter"
iterations = 2
batch = 9
horizon = { value = 0.5, unit = "s" }

[selection]""",
).replace("train_seeds = 2", "train_seeds = 5")
"""TINY tuned: 9 train runs, 3 tasks of 4 per step (the last padded), 2 steps; the
evaluation's tasks have the batch shape of TINY's (4), compiled for ``reference``."""


@pytest.fixture(scope="module")
def tiny_tuned(tmp_path_factory):
    path = tmp_path_factory.mktemp("tuned") / "tuned.toml"
    path.write_text(TUNED)
    return path


@pytest.fixture(scope="module")
def tuned_reference(tiny_tuned, jax_cache):
    """The tuning in-process: (study, base, train runs, (tuned candidate, cost history))."""
    study = load_study(tiny_tuned)
    base = next(c for c in study.candidates if c.name == study.tuning.base)
    train = run_set(study, "train")
    return study, base, train, tune.tune(study, base, train, runs_per_task=RUNS_PER_TASK)


def test_the_tuning_batch_is_split_like_a_set():
    labels = [(1, 0), (1, 1), (2, 0), (2, 1), (3, 0)]
    split = tasks.split("c", "tuning", labels, 2)
    assert [(t.name, t.labels, t.size) for t in split] == [
        ("c/tuning/0", ((1, 0), (1, 1)), 2),
        ("c/tuning/1", ((2, 0), (2, 1)), 2),
        ("c/tuning/2", ((3, 0),), 2),
    ]
    assert tasks.padded(split[2]) == [(3, 0), (3, 0)]


@pytest.mark.slow
def test_padded_runs_are_masked_out_of_the_sums(tuned_reference):
    """One chunk of 4 runs against two of 2 runs each padded to 4 (the same program): the
    same cost and gradient sums to rounding (1e-9 of the largest: the batch reductions
    run in another order; measured 1.3e-12), where one padded run counted would add a
    whole run's share (0.26-66 % of each sum here)."""
    study, base, train, _ = tuned_reference
    labels = tuple(train.labels[:4])
    whole = tasks.Task(base.name, "tuning", 0, labels, 4)
    halves = [tasks.Task(base.name, "tuning", i, labels[2 * i : 2 * i + 2], 4) for i in (0, 1)]
    jobs = tune.chunk_jobs(study, base, train, [whole, *halves], tune.initial_theta(base))
    a, *b = [tune.gradient_task(*args) for _, args in jobs]
    assert a.value == pytest.approx(b[0].value + b[1].value, rel=1e-9)
    for k, g in a.grad.items():
        scale = 1e-9 * float(np.max(np.abs(g)))
        assert np.allclose(g, b[0].grad[k] + b[1].grad[k], rtol=0.0, atol=scale), k
    assert b[0].value != b[1].value  # the halves differ: not a degenerate case


def _killing_mid_tuning(real, killed: list[int]):
    """``dask_executor`` whose first tuning step kills (SIGKILL, by PID) a worker still
    busy when the step's first chunk is back (its nanny starts a new one)."""

    def dask_executor(client):
        execute = real(client)

        def run(function, jobs):
            for task, outcome in execute(function, jobs):
                if not killed and function is tune.gradient_task:
                    pids = client.run(os.getpid)
                    busy = [w for w, keys in client.processing().items() if keys]
                    assert busy, "no worker was busy: nothing to kill mid-tuning"
                    os.kill(pids[busy[0]], signal.SIGKILL)
                    killed.append(pids[busy[0]])
                yield task, outcome

        return run

    return dask_executor


@pytest.mark.slow
def test_a_study_tuned_on_a_local_cluster_gives_the_in_process_numbers(
    tiny_tuned, tmp_path, capsys, monkeypatch, tuned_reference
):
    """On 2 local workers of which one is killed mid-tuning: the tuned parameters and the
    cost history of the in-process tuning (``tuned_reference``), bit for bit. (That the
    evaluation of a candidate is bit for bit the in-process one is tested above; the
    tuned candidate is one more candidate with these parameters.)"""
    _, _, _, (tuned, history) = tuned_reference
    killed: list[int] = []
    monkeypatch.setattr(
        cluster, "dask_executor", _killing_mid_tuning(cluster.dask_executor, killed)
    )
    out = tmp_path / "out"
    code = main(["run", str(tiny_tuned), "--out", str(out), "--json", "--cluster", "local:2"])
    remote = json.loads(capsys.readouterr().out)
    assert killed and code != EXIT_PARTIAL and remote["failed_tasks"] == []
    assert remote["tuning"]["cost_history"] == history and len(history) == 2
    assert remote["tuning"]["parameters"]["q_log"] == list(tuned.q_log)
    assert remote["tuning"]["parameters"]["r_log"] == tuned.r_log
    assert remote["tuning"]["parameters"]["jitter_amp"] == tuned.jitter_amp
    assert remote["tuning"]["parameters"]["tau_p"] == tuned.tau_p
    assert "paper-lqg-jitter-tuned" in {c["name"] for c in remote["candidates"]}


def _raising_at(step: int, index: int):
    """gradient_task raising ValueError for chunk ``index`` from step ``step`` on."""
    real, calls = tune.gradient_task, []

    def gradient_task(study, base, runs, task, theta):
        calls.append(task.index)
        if task.index == index and calls.count(index) >= step:
            raise ValueError("non-finite plant")
        return real(study, base, runs, task, theta)

    return gradient_task


@pytest.mark.slow
def test_a_tuning_task_that_raises_is_named_and_the_study_is_partial(
    tiny_tuned, tmp_path, capsys, monkeypatch, tuned_reference, reference
):
    monkeypatch.setattr(tune, "gradient_task", _raising_at(step=2, index=1))
    out = tmp_path / "out"
    code = main(["run", str(tiny_tuned), "--out", str(out), "--json"])
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert code == EXIT_PARTIAL and "Traceback" not in captured.err
    (failed,) = summary["failed_tasks"]
    assert failed["task"] == "paper-lqg-jitter/tuning/1"
    assert failed["error"] == "ValueError: non-finite plant"
    inputs = failed["inputs"]
    assert inputs["step"] == 2  # train runs (seed, plant) from (3, 0): chunk 1 is seeds 5, 6
    assert inputs["seeds"] == [5, 6] and inputs["plants"] == [0, 1] and inputs["runs"] == 4
    assert set(inputs["theta"]) == {"log_q", "log_r", "jitter_amp", "tau_p"}
    assert summary["tuning"]["tuned"] is None
    assert "tuning/1" in summary["tuning"]["tuned_reason"]
    assert {c["name"] for c in summary["candidates"]} == {"paper-lqg", "paper-lqg-jitter"}
    assert "not tuned" in (out / "report.html").read_text()
