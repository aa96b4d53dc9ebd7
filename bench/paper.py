"""The paper's reported numbers, read from ``results/paper`` and nowhere else.

``results/paper`` holds transcriptions of what the paper prints (see its README): one CSV per score table
and ``params.csv`` for Table 3's learnable counts and Table F's counts and latencies.  Code that needs a
paper number (the paper comparison of a table, ``bench params``, ``bench perf``) asks this module, so a
number has one home and a second copy cannot drift from it.
"""
from __future__ import annotations

import csv
import functools
from pathlib import Path

from bench.errors import UserError


def paper_dir() -> Path:
    from bench.provenance import REPO_ROOT

    return REPO_ROOT / "results" / "paper"


def read_rows(name: str, directory: str | Path | None = None) -> tuple[dict[str, str], ...]:
    """The rows of ``results/paper/<name>.csv`` as strings; () when the file does not exist."""
    return _read(str(Path(directory) if directory else paper_dir()), name)


@functools.lru_cache(maxsize=32)
def _read(directory: str, name: str) -> tuple[dict[str, str], ...]:
    path = Path(directory) / f"{name}.csv"
    if not path.exists():
        return ()
    with open(path, newline="") as f:
        return tuple(csv.DictReader(f))


def params_rows(directory: str | Path | None = None) -> tuple[dict[str, str], ...]:
    """``params.csv``: table, method, quantity (total_params, learnable_params, latency), value, unit, ..."""
    rows = read_rows("params", directory)
    if not rows:
        where = Path(directory) if directory else paper_dir()
        raise UserError(f"no paper parameter counts: {where / 'params.csv'} is missing",
                        "restore it from git (results/paper is committed; see results/paper/README.md)")
    return rows


def paper_value(table: str, method: str, quantity: str, directory: str | Path | None = None) -> float | None:
    """The paper's number (M for parameters, ms for latency) from ``params.csv``, else None.
    ``table``: "efficiency" (Table F) or "table3"; ``quantity``: total_params, learnable_params, latency."""
    for r in params_rows(directory):
        if (r["table"], r["method"], r["quantity"]) == (table, method, quantity):
            return float(r["value"])
    return None


def paper_latency_ms(directory: str | Path | None = None) -> dict[str, float]:
    """Table F's latency per method (ms per frame; the paper does not name its GPU)."""
    return {r["method"]: float(r["value"]) for r in params_rows(directory)
            if r["table"] == "efficiency" and r["quantity"] == "latency"}
