"""``synthesize bench cluster``: one study in-process and on local Dask clusters, one run.

The study (default ``studies/robustness_quick.toml``: 3 candidates x 272 runs, 51 tasks of
16 runs) is evaluated, every candidate on both run sets, three ways: in this process, on a
``LocalCluster`` of 1 worker and of 2 workers (single-threaded processes). Each way is
timed warm: before the clock starts, every worker (or this process) runs the first task
of each law design, so compilation (or its load from the jax persistent cache) is not
timed. Reported: the wall times, ``speedup_2_workers`` (1-worker over 2-worker wall time),
``overhead_per_task_ms`` (the 1-worker wall time less the tasks' own time on the worker,
per task: submission, scheduling, transfer and the client's gathering),
``scheduler_ms_per_task`` (the 2-worker cluster's round trip of empty tasks),
``bytes_per_task`` (a task's pickled inputs) and ``bytes_per_result``, and
``identical_results``: whether the three ways gave the same metrics, bit for bit, and the
machine's 1-minute load average before and after (a speedup needs idle cores). Target
(issue 15): speedup >= 1.6 with 2 workers on 2 cores.

``--tuning STUDY`` adds the gradient tuning of STUDY (``synthesis.tune``: each Adam step's
batch cut into tasks of its ``runs_per_task``), warm likewise, in this process and on
clusters of 1 and ``--workers`` workers: the wall times, ``tuning_speedup_2_workers``
(1-worker over 2-worker wall time, as ``speedup_2_workers``), ``tuning_speedup_vs_in_process``,
the tasks per step, the tasks' own seconds on the workers, summed, and ``tuning_identical``
(the same tuned candidate and cost history, bit for bit, all three ways).
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import time
from pathlib import Path

import numpy as np

from runtime.cliutil import add_json_flag, integer, print_json, seed
from runtime.errors import ConfigError
from synthesis.cluster import ClusterSpec, cluster_table, connect, dask_executor, worker_task
from synthesis.tasks import Evaluated, evaluate_tasks, in_process, plan, run_task, task_inputs

DEFAULT_STUDY = Path(__file__).resolve().parents[2] / "studies" / "robustness_quick.toml"
TARGET_SPEEDUP = 1.6
EMPTY_TASKS = 200


def add_arguments(parser) -> None:
    parser.add_argument(
        "--study", type=Path, default=DEFAULT_STUDY, help="comparison study TOML (a [cluster] "
        "runs_per_task sets the task size)",
    )  # fmt: skip
    parser.add_argument(
        "--workers", type=integer(2, 64), default=2, help="workers of the second cluster"
    )
    parser.add_argument(
        "--tuning", type=Path, default=None, metavar="STUDY", help="also time the gradient "
        "tuning of STUDY (e.g. studies/paper.toml; its [cluster] runs_per_task cuts each "
        "step's batch into tasks), warm, in-process and on clusters of 1 and --workers workers",
    )  # fmt: skip
    parser.add_argument("--seed", type=seed, default=None, help="study seed (overrides the file)")
    add_json_flag(parser)


def _first_tasks(study, candidates, sets, size):
    """The first task of each law design (what compiles)."""
    seen, first = set(), []
    for task in plan(candidates, sets, size):
        design = next(c.design for c in candidates if c.name == task.candidate)
        if (design, task.size) not in seen:
            seen.add((design, task.size))
            first.append(task)
    return first


def _warm_workers(client, function, argses) -> None:
    """``function(*args)`` for each of ``argses`` on every worker (what compiles there)."""
    for worker in client.scheduler_info()["workers"]:
        futures = [
            client.submit(
                worker_task, function, *args, workers=[worker], allow_other_workers=False,
                pure=False,
            )
            for args in argses
        ]  # fmt: skip
        client.gather(futures)


def _timed(study, candidates, sets, size, executor) -> tuple[float, Evaluated]:
    t0 = time.perf_counter()
    evaluated = evaluate_tasks(study, candidates, sets, runs_per_task=size, executor=executor)
    return time.perf_counter() - t0, evaluated


def _same(a: Evaluated, b: Evaluated) -> bool:
    return (
        not a.failures
        and not b.failures
        and all(
            np.array_equal(a.metrics[w][c][k], b.metrics[w][c][k], equal_nan=True)
            for w in a.metrics
            for c in a.metrics[w]
            for k in a.metrics[w][c]
        )
    )


def _recording(client, seconds: list[float]):
    """``client``'s executor, appending each finished task's own wall time to ``seconds``."""
    execute = dask_executor(client)

    def recording(function, jobs):
        for task, outcome in execute(function, jobs):
            seconds.append(getattr(outcome, "seconds", 0.0))
            yield task, outcome

    return recording


def _on_cluster(spec, study, candidates, sets, size, warm):
    """Warm wall time, Σ task seconds, evaluation; and the empty-task round trip [s]."""
    by_name = {c.name: c for c in candidates}
    with connect(spec) as client:
        _warm_workers(client, run_task, [task_inputs(study, by_name, sets, t) for t in warm])
        seconds: list[float] = []
        wall, evaluated = _timed(study, candidates, sets, size, _recording(client, seconds))
        t0 = time.perf_counter()
        client.gather(client.map(int, range(EMPTY_TASKS), pure=False))
        round_trip = (time.perf_counter() - t0) / EMPTY_TASKS
    return wall, sum(seconds), evaluated, round_trip


def _load(path: Path, seed: int | None):
    """The study at ``path`` (``seed`` overriding its own) and its task size."""
    from synthesis.study import read_toml, study_from_mapping

    data = read_toml(path)
    size = cluster_table(data).runs_per_task
    study = study_from_mapping(
        {k: v for k, v in data.items() if k != "cluster"}, base_dir=path.parent
    )
    return (study if seed is None else dataclasses.replace(study, seed=seed)), size


def _tuning_study(path: Path, seed: int | None):
    """The study of ``--tuning`` and its task size; ConfigError unless it tunes."""
    study, size = _load(path, seed)
    if not study.tuning.enabled:
        raise ConfigError("--tuning", f"{str(path)!r} does not tune: give a study with [tuning] "
                          "enabled = true, e.g. studies/paper.toml")  # fmt: skip
    return study, size


def _tune_on(spec, study, base, train, size, warm):
    """Warm wall time [s], the tasks' own seconds summed and the result of the tuning on
    the cluster ``spec``."""
    from synthesis.tune import gradient_task, tune

    with connect(spec) as client:
        _warm_workers(client, gradient_task, warm)
        seconds: list[float] = []
        t0 = time.perf_counter()
        tuned = tune(study, base, train, runs_per_task=size, executor=_recording(client, seconds))
        return time.perf_counter() - t0, sum(seconds), tuned


def _tuning(study, size: int, workers: int) -> dict:
    """The study's gradient tuning, warm: in this process, then on 1 and ``workers`` local
    workers (each step's chunks as tasks, ``synthesis.tune``); wall seconds of the tuning."""
    from synthesis.evaluate import run_set
    from synthesis.tune import chunk_jobs, gradient_task, initial_theta, tune, tuning_tasks

    base = next(c for c in study.candidates if c.name == study.tuning.base)
    train = run_set(study, "train")
    chunks = tuning_tasks(study, base, train, size)
    warm = [args for _, args in chunk_jobs(study, base, train, chunks[:1], initial_theta(base))]
    gradient_task(*warm[0])
    t0 = time.perf_counter()
    local = tune(study, base, train, runs_per_task=size)
    local_s = time.perf_counter() - t0
    one_s, _, one = _tune_on(ClusterSpec(workers=1), study, base, train, size, warm)
    many_s, busy_s, many = _tune_on(ClusterSpec(workers=workers), study, base, train, size, warm)
    return {
        "tuning_study": study.name,
        "tuning_steps": study.tuning.iterations,
        "tuning_tasks_per_step": len(chunks),
        "tuning_runs_per_task": chunks[0].size,
        "tuning_in_process_s": local_s,
        "tuning_cluster_1_worker_s": one_s,
        f"tuning_cluster_{workers}_workers_s": many_s,
        f"tuning_speedup_{workers}_workers": one_s / many_s,
        "tuning_speedup_vs_in_process": local_s / many_s,
        f"tuning_task_seconds_on_{workers}_workers": busy_s,  # their own time, summed
        "tuning_identical": local == one == many,
    }


def run(args) -> int:
    from synthesis.evaluate import run_set
    from synthesis.jaxsetup import compilation_cache_dir, enable_compilation_cache

    enable_compilation_cache(compilation_cache_dir())
    tuning = None if args.tuning is None else _tuning_study(args.tuning, args.seed)
    study, size = _load(args.study, args.seed)
    sets = {w: run_set(study, w) for w in ("train", "heldout")}
    candidates = list(study.candidates)
    load_before = os.getloadavg()[0]
    tasks = plan(candidates, sets, size)
    warm = _first_tasks(study, candidates, sets, size)
    by_name = {c.name: c for c in candidates}
    t0 = time.perf_counter()
    for t in warm:
        run_task(*task_inputs(study, by_name, sets, t))
    compile_s = time.perf_counter() - t0
    local_s, local = _timed(study, candidates, sets, size, in_process)
    one_s, busy_s, one, _ = _on_cluster(ClusterSpec(workers=1), study, candidates, sets, size, warm)
    many = _on_cluster(ClusterSpec(workers=args.workers), study, candidates, sets, size, warm)
    inputs = task_inputs(study, by_name, sets, tasks[-1])
    result = run_task(*inputs)
    speedup = one_s / many[0]
    summary = {
        "study": study.name,
        "tasks": len(tasks),
        "runs": sum(len(t.labels) for t in tasks),
        "runs_per_task": size,
        "first_tasks_in_process_s": compile_s,  # compilation (or its cache load) included
        "in_process_s": local_s,
        "cluster_1_worker_s": one_s,
        f"cluster_{args.workers}_workers_s": many[0],
        "task_seconds_on_1_worker": busy_s,
        f"speedup_{args.workers}_workers": speedup,
        "speedup_vs_in_process": local_s / many[0],
        "overhead_per_task_ms": 1e3 * (one_s - busy_s) / len(tasks),
        "scheduler_ms_per_task": 1e3 * many[3],
        "bytes_per_task": len(pickle.dumps(inputs)),
        "bytes_per_result": len(pickle.dumps(result)),
        "identical_results": _same(local, one) and _same(local, many[2]),
        "target_speedup": TARGET_SPEEDUP,
        "cpu_cores": os.cpu_count(),
        "load_average_1min": [load_before, os.getloadavg()[0]],  # before, after: other work
    }
    summary["meets_target"] = speedup >= TARGET_SPEEDUP
    if tuning is not None:
        summary.update(_tuning(*tuning, args.workers))
    if args.workers != 2:
        for key in ("speedup_2_workers", *(("tuning_speedup_2_workers",) if tuning else ())):
            summary[key] = None
            summary[f"{key}_reason"] = f"--workers {args.workers}"
    if args.json:
        print_json(summary)
    else:
        for key, value in summary.items():
            print(f"{key:32s} {value}")
    return 0
