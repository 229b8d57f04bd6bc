"""A study's evaluation as tasks: one vmapped jax batch of (candidate, runs) each.

The runs of a set (``RunSet.labels`` order) are cut into consecutive chunks of
``runs_per_task``; a set of at most ``runs_per_task`` runs is one task, the whole set, as
one ``evaluate_candidate`` call. A shorter last chunk is padded to the task size by
repeating its last run (the padded results are dropped), so every task of a study has
the same batch shape and compiles once per law shape. The numbers depend on the batch
shape in their last bits (XLA vectorises reductions by shape), so the split is part of the
study: the in-process run and every cluster run evaluate the same tasks, each carrying its
runs' seeds (the PRNG keys) and plant indices, and give bit-for-bit identical metrics.

:func:`run_task` is what a worker executes; :func:`evaluate_tasks` runs a plan through an
executor (in-process or ``synthesis.cluster``), skips the tasks a ``TaskCache`` holds and
reassembles the per-(candidate, set) metrics in ``labels`` order.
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


def plan(
    candidates: Iterable[Candidate], sets: dict[str, RunSet], runs_per_task: int
) -> list[Task]:
    """Every task of the evaluation, candidate by candidate, set by set (``sets`` order)."""
    tasks = []
    for c in candidates:
        for which, runs in sets.items():
            labels = runs.labels
            size = min(runs_per_task, len(labels))
            for index, start in enumerate(range(0, len(labels), size)):
                chunk = tuple(labels[start : start + size])
                tasks.append(Task(c.name, which, index, chunk, size))
    return tasks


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
    padded = list(task.labels) + [task.labels[-1]] * (task.size - n)
    evaluation = evaluate_candidate(study, candidate, runs, padded)
    metrics = {k: v[:n] for k, v in evaluation.metrics.items()}
    trace = evaluation.trace if (task.which == "heldout" and task.index == 0) else None
    return TaskResult(metrics, trace, time.perf_counter() - t0)


Outcome = TaskResult | TaskFailure
Executor = Callable[[Study, dict[str, Candidate], dict[str, RunSet], list[Task]], Iterator]
"""Runs tasks, yielding ``(task, TaskResult | TaskFailure)`` as each ends, in any order."""


def in_process(
    study: Study, candidates: dict[str, Candidate], sets: dict[str, RunSet], tasks: list[Task]
) -> Iterator[tuple[Task, Outcome]]:
    """The default executor: the tasks one after another in this process."""
    for task in tasks:
        try:
            result = run_task(*task_inputs(study, candidates, sets, task))
        except Exception as exc:  # reported by name with its inputs; the rest goes on
            yield task, TaskFailure(task.name, task.inputs(), f"{type(exc).__name__}: {exc}")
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
    todo = [t for t in tasks if t not in done]
    for task, outcome in executor(study, by_name, sets, todo) if todo else ():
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
