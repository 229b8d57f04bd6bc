"""Finished task results of a study, kept where an interrupted run cannot lose them.

A run writes its outputs into a stage that replaces ``--out`` only on success
(``runtime.outdir``), so the cache cannot live in the stage: it lives beside ``OUT``, in
``.OUT.tasks/`` (as the stages do, ``.OUT.stage-*``), one ``.npz`` per finished task, named
by a hash of (study key, task name, its runs), written atomically (a temporary file, then
a rename), and ``study.json`` saying which study (:func:`synthesis.tasks.study_key`) it
holds; it is made when the first task finishes (an interrupt before that leaves nothing).
When the run succeeds the cache is copied into ``OUT/tasks/`` (part of the output, listed
in its manifest) and the side directory is removed.

``--resume`` reads the side directory an interrupted run left or else ``OUT/tasks/`` of a
finished one, and refuses (exit 2) a cache of another study. Without ``--resume`` a side
directory of an earlier run is removed first, and only if every file in it is the
workbench's (its ``study.json`` and task files).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from runtime.errors import ConfigError
from synthesis.tasks import Task, TaskResult

MARK = "study.json"
TOOL = "softarm-workbench"


def side_directory(out: Path) -> Path:
    """Where the cache of ``out`` lives while a run is in progress."""
    out = Path(out).resolve()
    return out.parent / f".{out.name}.tasks"


def _mark(directory: Path) -> dict | None:
    try:
        doc = json.loads((directory / MARK).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("tool") != TOOL or "key" not in doc:
        return None
    return doc


def _ours(directory: Path) -> bool:
    """Whether every entry of ``directory`` is a file the cache writes."""
    return _mark(directory) is not None and all(
        p.is_file() and (p.name == MARK or p.suffix in (".npz", ".tmp"))
        for p in directory.iterdir()
    )


class TaskCache:
    """The task results of one study (``key``) under ``--out`` (see the module doc)."""

    def __init__(self, directory: Path, key: str, study_name: str):
        self.directory = directory
        self.key = key
        self.study_name = study_name

    @classmethod
    def open(cls, out: Path, key: str, study_name: str, *, resume: bool) -> TaskCache:
        """The cache for a run of study ``key`` writing ``out``.

        Raises:
            ConfigError: (``--resume``) the cache found is another study's, or ``out``
                exists but holds no task cache; (``--out``) the side directory holds
                files the workbench did not write.
        """
        out = Path(out).resolve()
        side = side_directory(out)
        finished = out / "tasks"
        source = side if side.exists() else finished if finished.is_dir() else None
        if resume and source is None and out.exists():
            raise ConfigError(
                "--resume",
                f"{str(out)!r} holds no task cache (made before task caching, or by a "
                "figure study): run without --resume",
            )
        if resume and source is not None:
            mark = _mark(source)
            if mark is None:
                raise ConfigError("--resume", f"{str(source)!r} is not a task cache: drop --resume")
            if mark["key"] != key:
                raise ConfigError(
                    "--resume",
                    f"{str(out)!r} was made by study {mark.get('study')!r} with other "
                    f"contents (key {mark['key'][:12]}, this study {key[:12]}): drop --resume "
                    "to start over, or choose another --out",
                )
        if side.exists() and not (resume and source == side):
            if not _ours(side):
                raise ConfigError(
                    "--out",
                    f"{str(side)!r} holds files the workbench did not write: move it away",
                )
            shutil.rmtree(side)
        cache = cls(side, key, study_name)
        if resume and source == finished:
            cache._create(finished.glob("*.npz"))
        return cache

    def _create(self, files=()) -> None:
        """Make the side directory (with its mark and ``files``) in one rename."""
        tmp = Path(tempfile.mkdtemp(prefix=f"{self.directory.name}.", dir=self.directory.parent))
        for p in files:
            shutil.copy2(p, tmp / p.name)
        doc = {"tool": TOOL, "study": self.study_name, "key": self.key}
        (tmp / MARK).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        tmp.rename(self.directory)

    def _path(self, task: Task) -> Path:
        text = repr((self.key, task.name, task.labels, task.size))
        return self.directory / f"{hashlib.sha256(text.encode()).hexdigest()[:32]}.npz"

    def load(self, task: Task) -> TaskResult | None:
        """The stored result of ``task``, or None (not run, or its file unreadable)."""
        path = self._path(task)
        try:
            with np.load(path, allow_pickle=False) as data:
                if str(data["name"]) != task.name:
                    return None
                metrics = {k[2:]: data[k] for k in data.files if k.startswith("m.")}
                trace = {k[2:]: data[k] for k in data.files if k.startswith("t.")}
                seconds = float(data["seconds"])
        except (OSError, ValueError, KeyError):
            return None
        return TaskResult(metrics, trace or None, seconds)

    def store(self, task: Task, result: TaskResult) -> None:
        """Write ``result`` atomically (an interrupt leaves no half-written task)."""
        arrays = {f"m.{k}": v for k, v in result.metrics.items()}
        arrays.update({f"t.{k}": v for k, v in (result.trace or {}).items()})
        if not self.directory.exists():
            self._create()
        path = self._path(task)
        fd, tmp = tempfile.mkstemp(suffix=".tmp", dir=self.directory)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, name=np.asarray(task.name), seconds=result.seconds, **arrays)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def copy_into(self, stage: Path) -> None:
        """Copy the finished tasks and the mark into ``stage/tasks`` (the output)."""
        target = stage / "tasks"
        if not self.directory.exists():
            self._create()  # nothing finished (every task failed): the mark alone
        target.mkdir()
        for p in self.directory.iterdir():
            if p.name == MARK or p.suffix == ".npz":
                shutil.copy2(p, target / p.name)

    def discard(self) -> None:
        """Remove the side directory (after the output holding its copy is in place)."""
        shutil.rmtree(self.directory, ignore_errors=True)
