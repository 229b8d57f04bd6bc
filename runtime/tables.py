"""Columnar output: dicts of equal-length numpy arrays to Parquet and back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def write_parquet(columns: dict[str, np.ndarray], path: Path) -> None:
    pq.write_table(pa.table({k: np.asarray(v) for k, v in columns.items()}), path)


def read_parquet(path: Path) -> dict[str, np.ndarray]:
    table = pq.read_table(path)
    return {name: table.column(name).to_numpy() for name in table.column_names}
