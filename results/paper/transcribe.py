"""Transcribe the paper's result tables from its LaTeX source into the CSV files of this folder.

    python results/paper/transcribe.py [PAPER.tex] [--check]

Each table environment is located by its ``\\label``; every body row is split on ``&`` and each score cell
``<mean> \\footnotesize{$\\pm$ <std>}`` is read as printed (``\\phantom`` padding and ``\\text``/``\\textbf``
wrappers dropped; the paper's decimal commas, e.g. ``2,3``, read as points).  Rows are matched to the grids
of ``bench/grids/__init__.py`` by position (the grids list rows in the paper's order), so method and task names are
the bench's.  ``--check`` compares with the committed CSVs instead of writing them.  These are
transcriptions of reported numbers, never measurements.
"""
from __future__ import annotations

import argparse
import csv
import io
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent))

from bench.grids import GRIDS, Grid  # noqa: E402

#: The paper's text beside the repository (../shared/paper/ on the project's machines); or give its path.
DEFAULT_PAPER = str(HERE.parent.parent.parent / "shared" / "paper" / "000_67a7f1b613789d97.txt")
FIELDS = ("table", "paper_table", "method", "row_label", "paper_row", "suite", "task", "column_label", "mean", "std", "bold",
          "as_printed")
PARAM_FIELDS = ("table", "paper_table", "method", "row_label", "paper_row", "quantity", "value", "unit", "as_printed")

_SCORE = re.compile(r"^(?:\\textbf\{|\\text\{)?\s*([0-9]+(?:\.[0-9]+)?)\s*\}?\s*(?:\\footnotesize)?\s*\{?\s*"
                    r"(?:\$\\pm\s*\$?|\$\\pm\s*\$)?\s*([0-9]+(?:[.,][0-9]+)?)?\s*\}?")


def table_source(text: str, label: str) -> str:
    """The LaTeX of the table environment holding ``\\label{label}``."""
    at = text.index("\\label{" + label + "}")
    start = text.rfind("\\begin{table", 0, at)
    end = text.index("\\end{table", at)
    return text[start:end]


def body_rows(src: str) -> list[list[str]]:
    body = re.split(r"\\midrule\s*\\midrule", src, maxsplit=1)[1]
    body = body.split("\\bottomrule")[0]
    rows = []
    for raw in re.split(r"\\\\", body):
        raw = re.sub(r"\\midrule", "", raw).strip()
        if "&" in raw:
            rows.append([c.strip() for c in raw.split("&")])
    return rows


def clean_label(cell: str) -> str:
    cell = re.sub(r"~?\\cite\{[^}]*\}", "", cell)
    cell = cell.replace("\\ours", "ORCA").replace("\\checkmark", "\u2713").replace("\\_", "_")
    cell = re.sub(r"\\(?:textbf|text|texttt)\{", "", cell)
    cell = re.sub(r"\\phantom\{0+\}", "", cell)
    return re.sub(r"\s+", " ", cell.replace("{", "").replace("}", "")).strip()


def parse_score(cell: str) -> tuple[float, float | None, bool]:
    plain = re.sub(r"\\phantom\{0+\}", "", cell).strip()
    m = _SCORE.match(plain)
    if not m:
        raise ValueError(f"not a score cell: {cell!r}")
    std = m.group(2)
    return float(m.group(1)), (float(std.replace(",", ".")) if std else None), "\\textbf{" in cell


def columns(grid: Grid) -> list[tuple[str, str, str]]:
    """(suite, task, column label) of the score cells in the paper's order; suite means as task 'mean'."""
    out = []
    for g in grid.groups:
        out += [(g.suite, t, f"{g.label} {lab}") for t, lab in zip(g.tasks, g.labels)]
        if g.mean:
            out.append((g.suite, "mean", f"{g.label} Mean"))
    return out


def score_rows(grid: Grid, text: str) -> list[dict]:
    rows = body_rows(table_source(text, grid.paper_label))
    if len(rows) != len(grid.rows):
        raise ValueError(f"{grid.name}: {len(rows)} rows in the paper, {len(grid.rows)} in the grid")
    cols = columns(grid)
    out = []
    for row, cells in zip(grid.rows, rows):
        lead, scores = cells[: len(cells) - len(cols)], cells[len(cells) - len(cols):]
        printed = " & ".join(clean_label(c) for c in lead)
        for (suite, task, col_label), cell in zip(cols, scores):
            mean, std, bold = parse_score(cell)
            out.append(dict(table=grid.name, paper_table=grid.paper_table, method=row.method, row_label=row.label,
                            paper_row=printed, suite=suite, task=task, column_label=col_label, mean=mean,
                            std="" if std is None else std, bold=int(bold), as_printed=cell))
    return out


def param_rows(text: str) -> list[dict]:
    """Parameter counts and latency: Table 3's '# learn. params.' column and Table F."""
    out = []
    t3 = GRIDS.get("table3")
    for row, cells in zip(t3.rows, body_rows(table_source(text, t3.paper_label))):
        printed = clean_label(cells[1])
        value = 0.0 if printed == "-" else float(printed.rstrip("M"))
        out.append(dict(table="table3", paper_table=t3.paper_table, method=row.method, row_label=row.label,
                        paper_row=clean_label(cells[0]), quantity="learnable_params", value=value, unit="M", as_printed=printed))
    eff = GRIDS.get("efficiency")
    for row, cells in zip(eff.rows, body_rows(table_source(text, eff.paper_label))):
        for quantity, cell in zip(("total_params", "learnable_params", "latency"), cells[1:]):
            printed = clean_label(cell)
            unit = "ms" if printed.endswith("ms") else "M"
            value = float(printed.removesuffix("ms").removesuffix("M"))
            out.append(dict(table="efficiency", paper_table=eff.paper_table, method=row.method,
                            row_label=row.label, paper_row=clean_label(cells[0]), quantity=quantity, value=value, unit=unit,
                            as_printed=printed))
    return out


def to_csv(rows: list[dict], fields: tuple[str, ...]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("paper", nargs="?", default=DEFAULT_PAPER)
    ap.add_argument("--check", action="store_true", help="compare with the committed CSVs, write nothing")
    args = ap.parse_args(argv)
    text = Path(args.paper).read_text()
    files = {f"{g.name}.csv": to_csv(score_rows(g, text), FIELDS) for g in GRIDS if g.kind == "score" and g.in_paper}
    files["params.csv"] = to_csv(param_rows(text), PARAM_FIELDS)
    differ = []
    for name, content in files.items():
        path = HERE / name
        if args.check:
            if not path.exists() or path.read_text() != content:
                differ.append(name)
        else:
            path.write_text(content)
    if differ:
        print("differs from the paper:", ", ".join(differ))
        return 1
    print(("checked " if args.check else "wrote ") + ", ".join(files))
    return 0


if __name__ == "__main__":
    sys.exit(main())
