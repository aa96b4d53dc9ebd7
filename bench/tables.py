"""``bench table``'s entry point: build a table's model from records and write every rendering of it into
``results/tables/<profile>/``.

The work is done below, each module importing only the ones above it in this list:

* ``bench.table_model``: records -> ``Table`` (cells: mean, std, n, CI, bold; per-method info; failures;
  each method paired with SCR) -- data, no text;
* ``bench.table_render``: ``Table`` -> Markdown, LaTeX, CSV, and the paired ``-vs-scr`` tables;
* ``bench.table_compare``: ``Table`` beside the paper's numbers (``-vs-paper``), read only from
  ``results/paper`` through ``bench.paper``;
* ``bench.figures``: learning curves and bar charts (PNG) of a grid's records and a ``Table``;
* this module: the files.

The names the CLI and the HTML report call are importable from here.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

from bench.io import write_text
from bench.table_compare import COMPARE_RENDERERS, compare_markdown
from bench.table_model import REFERENCE, Table, build_table, has_paired, output_dir, records_frame
from bench.table_render import FORMATS, PAIRED_RENDERERS, RENDERERS, paired_markdown, to_markdown

__all__ = ["FORMATS", "RENDERERS", "SUFFIX", "build_table", "compare_markdown", "has_paired", "output_dir",
           "paired_markdown", "records_frame", "to_markdown", "write_outputs"]

SUFFIX = {"markdown": "md", "latex": "tex", "csv": "csv"}


def write_outputs(table: Table, formats: Iterable[str], results_dir: str | Path = "results",
                  compare: str | None = None, figure: bool = False) -> list[Path]:
    """Render ``formats`` (and the comparisons with the paper and with SCR, and the learning-curve and
    bar figures) atomically under ``results/tables/<profile>/``; returns the paths written.  Every path is
    checked before the first is written (UserError), so a blocked one leaves no table half rendered."""
    from bench.errors import UserError
    from bench.io import blocking_file, check_writable_dir

    out_dir = output_dir(results_dir, table.profile)
    blocker = blocking_file(out_dir)
    if blocker is not None:
        raise UserError(f"the tables go in {str(out_dir)!r}, but {str(blocker)!r} is a file",
                        "move or remove that file (bench table writes results-dir/tables/<profile>/)")
    check_writable_dir(out_dir, "the tables folder")
    texts = []
    for fmt in formats:
        texts.append((out_dir / f"{table.grid.name}.{SUFFIX[fmt]}", RENDERERS[fmt]))
        if compare == "paper":
            texts.append((out_dir / f"{table.grid.name}-vs-paper.{SUFFIX[fmt]}", COMPARE_RENDERERS[fmt]))
        if has_paired(table):
            texts.append((out_dir / f"{table.grid.name}-vs-{REFERENCE}.{SUFFIX[fmt]}", PAIRED_RENDERERS[fmt]))
    pngs = []
    if figure:  # matplotlib only when figures are asked for
        from bench.figures import learning_curve_paths, write_bars, write_learning_curves

        pngs = [*learning_curve_paths(table.grid, out_dir), out_dir / f"{table.grid.name}_bars.png"]
    for path in [p for p, _ in texts] + pngs:
        if path.is_dir():
            raise UserError(f"{str(path)!r}, where a table file goes, is a folder", "move or remove that folder")
    written = []
    for path, render in texts:
        write_text(path, render(table))
        written.append(path)
    if figure:
        path = write_learning_curves(table.grid, results_dir, table.profile)
        if path is not None:
            written.append(path)
        path = write_bars(table, pngs[-1])
        if path is not None:
            written.append(path)
    return written
