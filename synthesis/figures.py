"""Figure studies (``[study] kind = "figure"``): compute numbers, then draw them.

The study file names a registered figure module and gives its settings in a ``[figure]``
table; ``synthesize run`` validates them before computing, then writes
``OUT/NAME.parquet`` (columns), ``OUT/NAME.json`` (summary) and ``OUT/NAME.png``.

Figure modules register themselves as Python entry points of the group
``softarm.figures`` (``[project.entry-points."softarm.figures"]`` in pyproject.toml:
``name = "package.module"``), so this runner finds them without importing the package
that holds them: synthesis never depends on the studies. A module has ``validate``,
``compute`` and ``plot``, and may have ``quick`` (see ``studies/figures/__init__.py``).
"""

from __future__ import annotations

import time
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

from runtime.errors import ConfigError
from runtime.fileio import write_json
from runtime.tables import write_parquet

ENTRY_POINT_GROUP = "softarm.figures"


def registered() -> dict[str, EntryPoint]:
    """The figure modules registered in ``softarm.figures``, by name."""
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available() -> list[str]:
    """The names of the registered figures, sorted."""
    return sorted(registered())


def prepare(data: dict):
    """Validate a figure study mapping; returns (module, name, settings, seed)."""
    st = data.get("study", {})
    extra = set(data) - {"study", "figure"}
    if extra:
        raise ConfigError(
            sorted(extra)[0], "unknown table; a figure study has [study] and [figure]"
        )
    unknown = set(st) - {"kind", "figure", "name", "seed"}
    if unknown:
        raise ConfigError(
            f"study.{sorted(unknown)[0]}", "unknown key; allowed: kind, figure, name, seed"
        )
    figure = st.get("figure")
    figures = registered()
    if not isinstance(figure, str) or figure not in figures:
        hint = "" if figures else f" (none registered in {ENTRY_POINT_GROUP}: pip install -e .)"
        raise ConfigError("study.figure", f"{figure!r} is not one of {sorted(figures)}{hint}")
    seed = st.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError("study.seed", f"{seed!r} is not a non-negative integer")
    module = figures[figure].load()
    settings = module.validate(data.get("figure", {}))
    return module, str(st.get("name", figure)), settings, seed


def run_figure(module, name: str, settings, *, seed: int, out: Path) -> dict:
    """Compute and plot into ``out`` (a staging directory); returns the summary."""
    t0 = time.perf_counter()
    columns, summary = module.compute(settings, seed=seed)
    t1 = time.perf_counter()
    write_parquet(columns, out / f"{name}.parquet")
    module.plot(columns, summary, out / f"{name}.png")
    summary = {**summary, "compute_s": t1 - t0, "total_s": time.perf_counter() - t0}
    write_json(out / f"{name}.json", summary)
    return summary
