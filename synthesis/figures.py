"""Figure studies (``[study] kind = "figure"``): compute numbers, then draw them.

The study file names a module of ``studies.figures`` and gives its settings in a
``[figure]`` table; ``synthesize run`` validates them before computing, then writes
``OUT/NAME.parquet`` (columns), ``OUT/NAME.json`` (summary) and ``OUT/NAME.png``.
"""

from __future__ import annotations

import importlib
import pkgutil
import time
from pathlib import Path

import studies.figures
from runtime.errors import ConfigError
from runtime.fileio import write_json
from runtime.tables import write_parquet


def available() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(studies.figures.__path__))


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
    if figure not in available():
        raise ConfigError("study.figure", f"{figure!r} is not one of {available()}")
    seed = st.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError("study.seed", f"{seed!r} is not a non-negative integer")
    module = importlib.import_module(f"studies.figures.{figure}")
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
