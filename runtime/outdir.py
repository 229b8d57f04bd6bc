"""Output directories that never cost the user a file.

A command writes its outputs into a staging directory beside ``--out`` and moves it into
place only when everything succeeded; a failure or an interrupt leaves the previous
``--out`` as it was and removes the stage. A directory is replaced only if the workbench
made it: each output directory carries a manifest (:data:`MANIFEST`) listing every file
written, and a directory without one, or holding a file the manifest does not list, is
refused. So are the current directory (or one containing it), a directory that holds an
input of the command, a path that is a file, and system trees (/proc, /sys, /dev).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from runtime import interrupts
from runtime.errors import ConfigError

MANIFEST = ".workbench-output.json"
_STAGE_OWNER = ".stage-owner"  # the staging process's pid, to clear stages of dead runs
_SYSTEM_TREES = (Path("/proc"), Path("/sys"), Path("/dev"))


def _refuse(out: Path, why: str) -> ConfigError:
    return ConfigError("--out", f"{str(out)!r} {why}")


def _inside(path: Path, tree: Path) -> bool:
    return path == tree or tree in path.parents


def _files_below(directory: Path) -> set[str]:
    """Relative POSIX paths of every non-directory entry below ``directory``."""
    found = set()
    for root, dirs, files in os.walk(directory):
        rel = Path(root).relative_to(directory)
        found.update((rel / name).as_posix() for name in files)
        found.update((rel / d).as_posix() for d in dirs if (Path(root) / d).is_symlink())
    return found


def _manifest_files(directory: Path) -> set[str] | None:
    """The files a manifest in ``directory`` lists, or None if there is no valid one."""
    try:
        doc = json.loads((directory / MANIFEST).read_text(encoding="utf-8"))
        files = doc["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if doc.get("tool") != "softarm-workbench" or not isinstance(files, list):
        return None
    return {f for f in files if isinstance(f, str)}


def check_output_dir(out: str | Path, inputs: Iterable[str | Path] = ()) -> Path:
    """Refuse an ``--out`` the command may not replace; return it resolved.

    Raises:
        ConfigError: (key ``--out``) the directory is the current directory or contains
            it, holds one of ``inputs``, is a file, lies in a system tree, holds files
            the workbench did not write, or its parent cannot be written.
    """
    given = Path(out)
    target = given.resolve()
    if any(_inside(target, tree) for tree in _SYSTEM_TREES):
        raise _refuse(given, "is in a system directory: choose a directory of your own")
    if _inside(Path.cwd().resolve(), target):
        raise _refuse(given, "is the current directory or contains it: give a new subdirectory")
    for item in inputs:
        source = Path(item).resolve()
        if _inside(source, target):
            raise _refuse(given, f"holds the input {str(item)!r}: write the outputs elsewhere")
    if target.exists() or target.is_symlink():
        if not target.is_dir() or target.is_symlink():
            raise _refuse(given, "exists and is not a directory: give a directory path")
        present = _files_below(target)
        if present:
            listed = _manifest_files(target)
            if listed is None:
                raise _refuse(
                    given,
                    f"holds {len(present)} file(s) the workbench did not write (no {MANIFEST}):"
                    " choose a new or empty directory",
                )
            foreign = sorted(present - listed - {MANIFEST})
            if foreign:
                raise _refuse(
                    given,
                    f"holds {len(foreign)} file(s) the workbench did not write, e.g. "
                    f"{foreign[0]!r}: move them or choose another directory",
                )
    parent = target.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise _refuse(given, f"cannot be created: {str(parent)!r} is not writable")
    return target


def _clear_dead_stages(target: Path) -> None:
    """Remove staging directories of ``target`` left by runs that were killed (SIGKILL,
    power loss): each holds the pid of the process that made it."""
    for stage in target.parent.glob(f".{target.name}.stage-*"):
        try:
            pid = int((stage / _STAGE_OWNER).read_text())
        except (OSError, ValueError):
            continue  # not one of ours, or still being created
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(stage, ignore_errors=True)
        except PermissionError:
            pass  # alive, another user's


def _write_manifest(stage: Path, command: str) -> None:
    files = sorted(_files_below(stage) - {_STAGE_OWNER})
    doc = {"tool": "softarm-workbench", "command": command, "files": files}
    (stage / MANIFEST).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")


@contextlib.contextmanager
def staged_output(
    out: str | Path, *, inputs: Iterable[str | Path] = (), command: str = ""
) -> Iterator[Path]:
    """Yield an empty staging directory that replaces ``out`` only if the block succeeds.

    ``out`` is checked first (:func:`check_output_dir`). On success a manifest listing the
    stage's files is written and the stage takes the place of ``out`` (the previous
    contents, which the workbench wrote, are removed after the swap). On any exception,
    KeyboardInterrupt and SystemExit included, the stage is removed and ``out`` is left
    as it was.

    Raises:
        ConfigError: ``out`` is refused, or the stage cannot be created.
    """
    inputs = tuple(inputs)
    target = check_output_dir(out, inputs)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        _clear_dead_stages(target)
        stage = Path(tempfile.mkdtemp(prefix=f".{target.name}.stage-", dir=target.parent))
    except OSError as exc:
        raise _refuse(Path(out), f"cannot be created ({exc.strerror or exc})") from None
    try:
        (stage / _STAGE_OWNER).write_text(str(os.getpid()))
        yield stage
        (stage / _STAGE_OWNER).unlink()
        _write_manifest(stage, command)
        check_output_dir(out, inputs)  # again: files may have appeared during the run
        interrupts.raise_if_pending()  # a signal whose exception was swallowed on the way
        _swap_into_place(stage, target)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def _swap_into_place(stage: Path, target: Path) -> None:
    """Move ``stage`` to ``target``; a previous ``target`` (checked to be ours) is moved
    aside first and removed only once the new one is in place."""
    if not target.exists():
        stage.rename(target)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
    old.rmdir()
    target.rename(old)
    try:
        stage.rename(target)
    except BaseException:
        old.rename(target)
        raise
    shutil.rmtree(old, ignore_errors=True)
