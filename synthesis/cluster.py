"""Studies on a Dask cluster: the spec, the connection and the executor of tasks.

A spec is ``local:N`` (a ``distributed.LocalCluster`` of N single-threaded worker
processes on this machine) or ``tcp://HOST:PORT`` (a running ``dask scheduler``); it
comes from ``--cluster`` or the study's ``[cluster]`` table (``address``, and
``runs_per_task``, the task size of :mod:`synthesis.tasks`, which is part of the study:
it fixes the batch shapes and so the numbers' last bits). At connect, every worker's
versions of this project, jax, jaxlib and numpy are checked against the client's (other
versions could give other numbers). Each task is one call of the function the executor
maps: :func:`synthesis.tasks.run_task` (evaluation), or ``synthesis.tune.gradient_task``
(a chunk of a tuning step's batch; the Adam step stays on the client). A worker that dies
takes its tasks to the others (the scheduler retries each up to
``distributed.scheduler.allowed-failures`` times); a task that raises is reported by
name and the rest go on.
"""

from __future__ import annotations

import contextlib
import re
import uuid
from collections.abc import Iterator
from dataclasses import dataclass

from runtime.errors import ConfigError
from synthesis.tasks import DEFAULT_RUNS_PER_TASK, Task, failure

CONNECT_TIMEOUT_S = 10.0
MAX_LOCAL_WORKERS = 256
MAX_RUNS_PER_TASK = 4096
_TCP = re.compile(r"tcp://(?P<host>[A-Za-z0-9.\-]+|\[[0-9A-Fa-f:]+\]):(?P<port>[0-9]{1,5})")
_LOCAL = re.compile(r"local:(?P<n>[0-9]{1,4})")
SPEC_HELP = "local:N (N worker processes here) or tcp://HOST:PORT (a running dask scheduler)"


@dataclass(frozen=True)
class ClusterSpec:
    """Where tasks run: ``workers`` local processes, or the scheduler at ``address``."""

    workers: int | None = None
    address: str | None = None

    def __str__(self) -> str:
        return self.address if self.address is not None else f"local:{self.workers}"


def parse_spec(text: object, key: str = "--cluster") -> ClusterSpec:
    """``local:N`` or ``tcp://HOST:PORT``; anything else is a ConfigError naming ``key``."""
    shown = repr(text)[:40]
    if not isinstance(text, str):
        raise ConfigError(key, f"{shown} is not a cluster spec: give {SPEC_HELP}")
    if m := _LOCAL.fullmatch(text):
        n = int(m["n"])
        if not 1 <= n <= MAX_LOCAL_WORKERS:
            raise ConfigError(
                key, f"{shown}: N must be in [1, {MAX_LOCAL_WORKERS}]; give {SPEC_HELP}"
            )
        return ClusterSpec(workers=n)
    if m := _TCP.fullmatch(text):
        if not 1 <= int(m["port"]) <= 65535:
            raise ConfigError(key, f"{shown}: the port must be in [1, 65535]; give {SPEC_HELP}")
        return ClusterSpec(address=text)
    raise ConfigError(key, f"{shown} is not a cluster spec: give {SPEC_HELP}")


@dataclass(frozen=True)
class ClusterTable:
    """The study's ``[cluster]`` table: a spec (or None: in-process) and the task size."""

    spec: ClusterSpec | None
    runs_per_task: int


def cluster_table(data: dict) -> ClusterTable:
    """Validate ``data["cluster"]`` (a parsed study file); absent: in-process, default size."""
    table = data.get("cluster", {})
    if not isinstance(table, dict):
        raise ConfigError("cluster", f"expected a table [cluster], got {repr(table)[:40]}")
    extra = set(table) - {"address", "runs_per_task"}
    if extra:
        raise ConfigError(
            f"cluster.{sorted(extra)[0]}", "unknown key; allowed: ['address', 'runs_per_task']"
        )
    spec = parse_spec(table["address"], "cluster.address") if "address" in table else None
    size = table.get("runs_per_task", DEFAULT_RUNS_PER_TASK)
    if not isinstance(size, int) or isinstance(size, bool) or not 1 <= size <= MAX_RUNS_PER_TASK:
        raise ConfigError(
            "cluster.runs_per_task", f"{size!r} is not an integer in [1, {MAX_RUNS_PER_TASK}]"
        )
    return ClusterTable(spec, size)


def versions() -> dict[str, str]:
    """This process's versions of what fixes the numbers (run on the client and workers)."""
    from importlib.metadata import version

    return {p: version(p) for p in ("softarm-workbench", "jax", "jaxlib", "numpy")}


def _worker_versions() -> dict[str, str]:
    return versions()  # looked up where it runs: the worker's own


def check_versions(client, expected: dict[str, str]) -> int:
    """Raise ConfigError unless every worker reports ``expected``; the worker count."""
    found = client.run(_worker_versions)
    if not found:
        raise ConfigError("--cluster", "the scheduler has no workers: start `dask worker ADDRESS`")
    for worker, theirs in sorted(found.items()):
        if theirs != expected:
            diff = {k: (v, theirs.get(k)) for k, v in expected.items() if theirs.get(k) != v}
            raise ConfigError(
                "--cluster",
                f"worker {worker} runs other versions than this client (client, worker): "
                f"{diff}; install the same versions on every worker",
            )
    return len(found)


@contextlib.contextmanager
def connect(spec: ClusterSpec, *, timeout: float | None = None) -> Iterator:
    """A ``distributed.Client`` on ``spec``, versions checked; closed (and a local cluster
    stopped) on exit; ``timeout`` [s], default :data:`CONNECT_TIMEOUT_S`.

    Raises:
        ConfigError: (``--cluster``) no scheduler answers at the address within
            ``timeout`` s, it has no workers, or a worker runs other versions.
    """
    import distributed

    timeout = CONNECT_TIMEOUT_S if timeout is None else timeout
    with contextlib.ExitStack() as stack:
        if spec.workers is not None:
            cluster = stack.enter_context(
                distributed.LocalCluster(
                    n_workers=spec.workers,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,  # no dashboard, and its HTTP routes on any free port:
                    scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                    silence_logs=50,  # logging.CRITICAL: a restarted worker is expected
                )
            )
            client = stack.enter_context(distributed.Client(cluster))
        else:
            try:
                client = stack.enter_context(
                    distributed.Client(spec.address, timeout=f"{timeout}s")
                )
            except (OSError, TimeoutError) as exc:
                raise ConfigError(
                    "--cluster",
                    f"no scheduler answers at {spec.address!r} within {timeout:g} s "
                    f"({type(exc).__name__}): start one (`dask scheduler`) or fix the address",
                ) from None
        check_versions(client, versions())
        yield client


def worker_task(function, *args):
    """``function(*args)`` on a worker, its jax set up first: float64 and the worker's own
    compilation cache (its ``SOFTARM_JAX_CACHE`` or user cache), idempotent."""
    import jax

    from synthesis.jaxsetup import compilation_cache_dir, enable_compilation_cache, enable_float64

    enable_float64()
    if jax.config.jax_compilation_cache_dir is None:
        enable_compilation_cache(compilation_cache_dir())
    return function(*args)


def dask_executor(client):
    """A :data:`synthesis.tasks.Executor` submitting each task to ``client``."""

    def execute(function, jobs: list[tuple[Task, tuple]]):
        import distributed

        futures = {}
        token = uuid.uuid4().hex  # one per call: keys never collide across runs and steps
        for task, args in jobs:
            future = client.submit(worker_task, function, *args, key=f"task-{task.name}-{token}")
            futures[future] = task
        try:
            for future in distributed.as_completed(futures):
                task = futures[future]
                if future.status == "error":
                    yield task, failure(task, future.exception())
                else:
                    yield task, future.result()
        finally:
            client.cancel(list(futures))

    return execute
