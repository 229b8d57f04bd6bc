"""A study's evaluation as tasks: one vmapped jax batch of (candidate, runs) each.

The runs of a set (``RunSet.labels`` order) are cut into consecutive chunks of
``runs_per_task``; a set of at most ``runs_per_task`` runs is one task, the whole set, as
one ``evaluate_candidate`` call. A shorter last chunk is padded to the task size by
repeating its last run (the padded results are dropped), so every task of a study has
the same batch shape and compiles once per law shape. The numbers depend on the batch
shape in their last bits (XLA vectorises reductions by shape), so the split is part of the
study: the in-process run and every cluster run evaluate the same tasks, each carrying its
runs' seeds (the PRNG keys) and plant indices, and give bit-for-bit identical metrics.

An executor (:data:`Executor`: :func:`in_process` or ``synthesis.cluster``'s) maps tasks
through a function: :func:`run_task` here, where :func:`evaluate_tasks` runs a plan, skips
the tasks a ``TaskCache`` holds and reassembles the per-(candidate, set) metrics in
``labels`` order; ``synthesis.tune.gradient_task`` for the chunks of a tuning step (the
tuning batch split the same way, :func:`split`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synthesis.evaluate import RunSet, evaluate_candidate
from synthesis.study import Candidate, Study

DEFAULT_RUNS_PER_TASK = 64  # README "Studies on a cluster": the measured task size


@dataclass(frozen=True)
class Task:
    """One batch: ``candidate`` over runs ``labels`` (seed, plant index) of set ``which``;
    ``index``: its place among the set's tasks; ``size``: the batch size (>= len(labels))."""

    candidate: str
    which: str
    index: int
    labels: tuple[tuple[int, int], ...]
    size: int

    @property
    def name(self) -> str:
        return f"{self.candidate}/{self.which}/{self.index}"

    def inputs(self) -> dict:
        """What the task was given, for a failure report: seeds and plant indices."""
        return {
            "candidate": self.candidate,
            "set": self.which,
            "seeds": sorted({s for s, _ in self.labels}),
            "plants": sorted({p for _, p in self.labels}),
            "runs": len(self.labels),
        }


@dataclass(frozen=True)
class TaskResult:
    """Per-run metrics of a task (its ``labels`` order, padding removed), the trace of its
    first run (only for the first held-out task), and its wall time [s] where it ran."""

    metrics: dict[str, np.ndarray]
    trace: dict[str, np.ndarray] | None
    seconds: float


@dataclass(frozen=True)
class TaskFailure:
    """A task that raised: its name, inputs and the error's text."""

    name: str
    inputs: dict
    error: str


def study_key(study: Study, runs_per_task: int) -> str:
    """A hash of everything that determines a study's numbers: the validated study (the
    exact reprs of its floats), minus where its file lies, and the task size."""
    text = repr((dataclasses.replace(study, source=Path(".")), runs_per_task))
    return hashlib.sha256(text.encode()).hexdigest()


def split(candidate: str, which: str, labels, runs_per_task: int) -> list[Task]:
    """``labels`` (seed, plant index) cut into consecutive tasks of ``candidate`` on set
    ``which``, each of batch size ``min(runs_per_task, len(labels))`` (the last padded)."""
    size = min(runs_per_task, len(labels))
    return [
        Task(candidate, which, index, tuple(labels[start : start + size]), size)
        for index, start in enumerate(range(0, len(labels), size))
    ]


def plan(
    candidates: Iterable[Candidate], sets: dict[str, RunSet], runs_per_task: int
) -> list[Task]:
    """Every task of the evaluation, candidate by candidate, set by set (``sets`` order)."""
    return [
        task
        for c in candidates
        for which, runs in sets.items()
        for task in split(c.name, which, runs.labels, runs_per_task)
    ]


def padded(task: Task) -> list[tuple[int, int]]:
    """The task's labels, the last repeated up to its batch size."""
    return list(task.labels) + [task.labels[-1]] * (task.size - len(task.labels))


def task_inputs(
    study: Study, candidates: dict[str, Candidate], sets: dict[str, RunSet], task: Task
) -> tuple[Study, Candidate, RunSet, Task]:
    """The arguments of :func:`run_task` for ``task``, carrying only the plants it runs
    (its labels renumbered to them): what a worker is sent, whatever the set's size."""
    used = sorted({i for _, i in task.labels})
    index = {i: k for k, i in enumerate(used)}
    runs = RunSet(plants=[sets[task.which].plants[i] for i in used], seeds=[])
    own = dataclasses.replace(task, labels=tuple((s, index[i]) for s, i in task.labels))
    return study, candidates[task.candidate], runs, own


def run_task(study: Study, candidate: Candidate, runs: RunSet, task: Task) -> TaskResult:
    """Evaluate one task (the function a worker runs; float64 is switched on here)."""
    from synthesis.jaxsetup import enable_float64

    enable_float64()
    t0 = time.perf_counter()
    n = len(task.labels)
    evaluation = evaluate_candidate(study, candidate, runs, padded(task))
    metrics = {k: v[:n] for k, v in evaluation.metrics.items()}
    trace = evaluation.trace if (task.which == "heldout" and task.index == 0) else None
    return TaskResult(metrics, trace, time.perf_counter() - t0)


Outcome = TaskResult | TaskFailure
Executor = Callable[[Callable, list[tuple[Task, tuple]]], Iterator[tuple[Task, object]]]
"""Maps tasks through a function: given ``function`` and ``(task, args)`` pairs, runs
``function(*args)`` for each and yields ``(task, result | TaskFailure)`` as each ends, in
any order. ``function`` is a module-level function (a worker imports it by name):
:func:`run_task` for the evaluation, ``synthesis.tune.gradient_task`` for tuning."""


def failure(task: Task, exc: BaseException) -> TaskFailure:
    """The report of ``task`` raising ``exc``: its name, inputs and the error's text."""
    return TaskFailure(task.name, task.inputs(), f"{type(exc).__name__}: {exc}")


def in_process(function: Callable, jobs: list[tuple[Task, tuple]]) -> Iterator[tuple[Task, object]]:
    """The default executor: the tasks one after another in this process."""
    for task, args in jobs:
        try:
            result = function(*args)
        except Exception as exc:  # reported by name with its inputs; the rest goes on
            yield task, failure(task, exc)
        else:
            yield task, result


@dataclass(frozen=True)
class Evaluated:
    """The gathered evaluation: metrics[set][candidate] (``labels`` order), held-out
    traces per candidate, failed tasks, the first task's wall time per law design [s]
    (compilation included), and how many tasks came from the cache."""

    metrics: dict[str, dict[str, dict[str, np.ndarray]]]
    traces: dict[str, dict[str, np.ndarray]]
    failures: list[TaskFailure]
    first_task_per_design_s: dict[str, float]
    cached: int


def evaluate_tasks(
    study: Study,
    candidates: list[Candidate],
    sets: dict[str, RunSet],
    *,
    runs_per_task: int = DEFAULT_RUNS_PER_TASK,
    executor: Executor = in_process,
    cache=None,
    on_done: Callable[[Task, Outcome], None] = lambda task, outcome: None,
) -> Evaluated:
    """Evaluate every candidate on every set through ``executor``; tasks in ``cache``
    (a ``synthesis.taskcache.TaskCache``) are not run again, new results are stored in it
    as they arrive. A candidate with a failed task has no metrics in the result."""
    by_name = {c.name: c for c in candidates}
    tasks = plan(candidates, sets, runs_per_task)
    done: dict[Task, TaskResult] = {}
    if cache is not None:
        done = {t: r for t in tasks if (r := cache.load(t)) is not None}
    cached = len(done)
    for task in tasks:
        if task in done:
            on_done(task, done[task])
    failures: list[TaskFailure] = []
    failed: set[str] = set()  # candidates
    first: dict[str, float] = {}
    jobs = [(t, task_inputs(study, by_name, sets, t)) for t in tasks if t not in done]
    for task, outcome in executor(run_task, jobs) if jobs else ():
        if isinstance(outcome, TaskFailure):
            failures.append(outcome)
            failed.add(task.candidate)
        else:
            done[task] = outcome
            first.setdefault(by_name[task.candidate].design, outcome.seconds)
            if cache is not None:
                cache.store(task, outcome)
        on_done(task, outcome)
    metrics: dict[str, dict[str, dict[str, np.ndarray]]] = {w: {} for w in sets}
    traces: dict[str, dict[str, np.ndarray]] = {}
    for c in candidates:
        if c.name in failed:
            continue
        for which in sets:
            parts = [done[t] for t in tasks if t.candidate == c.name and t.which == which]
            metrics[which][c.name] = {
                k: np.concatenate([p.metrics[k] for p in parts]) for k in parts[0].metrics
            }
            trace = parts[0].trace
            if trace is not None:
                traces[c.name] = trace
    order = {t.name: i for i, t in enumerate(tasks)}
    failures.sort(key=lambda f: order[f.name])
    return Evaluated(metrics, traces, failures, first, cached)
