"""A table's model beside the paper's reported numbers: measured - paper, and whether the paper's mean lies
in the measured 95% CI, as Markdown, LaTeX and CSV (``<grid>-vs-paper``).

The paper's numbers come only from ``results/paper`` (``bench.paper``).  "Paper in CI" is answered only
where the CI is narrower than ``MAX_CI_WIDTH``: a wider interval contains almost anything.  Nor where it has
no width: every outcome was the same (ten successes out of ten), and a bootstrap shows no uncertainty there.
"""
from __future__ import annotations

import io
import math
from pathlib import Path

import pandas as pd

from bench.errors import UserError
from bench.grids import Grid
from bench.paper import paper_dir, read_rows
from bench.table_model import Table
from bench.table_render import DASH, fmt_num, fmt_params, provenance_sentence, tex_escape

#: "paper in CI" is answered only where our 95% CI is at most this wide (metric points, on 0..100):
#: a wider interval contains almost anything and the answer would say nothing.
MAX_CI_WIDTH = 20.0
#: ``params.csv`` quantities -> the model's per-method info columns they are compared with.
PARAM_COLUMNS = {"learnable_params": "learnable", "total_params": "total_params", "latency": "latency_ms"}


def check_comparable(grid: Grid) -> None:
    """UserError for a grid of one's own: it mirrors no table of the paper, so there is nothing to compare."""
    if not grid.in_paper:
        raise UserError(f"table {grid.name!r} is not a table of the paper (its Grid names no paper_table), so it "
                        "has no paper numbers to compare with", "drop --compare paper for it")


def paper_numbers(grid: Grid, directory: str | Path | None = None) -> pd.DataFrame:
    """The paper's numbers for ``grid``: method, column (task or mean:<suite>), paper_mean, paper_std."""
    check_comparable(grid)
    rows: list[dict] = []
    for r in read_rows(grid.name, directory):
        rows.append(dict(method=r["method"], column=f"mean:{r['suite']}" if r["task"] == "mean" else r["task"],
                         paper_mean=float(r["mean"]), paper_std=float(r["std"]) if r["std"] != "" else math.nan))
    for r in read_rows("params", directory):
        if r["table"] != grid.name:
            continue
        scale = 1e6 if r["unit"] == "M" else 1.0
        rows.append(dict(method=r["method"], column=PARAM_COLUMNS[r["quantity"]],
                         paper_mean=float(r["value"]) * scale, paper_std=math.nan))
    if not rows:
        raise UserError(f"no paper numbers for table {grid.name!r} in {Path(directory) if directory else paper_dir()}",
                        "see results/paper/README.md; regenerate with results/paper/transcribe.py")
    return pd.DataFrame(rows)


def compare_frame(table: Table, directory: str | Path | None = None,
                  max_ci_width: float = MAX_CI_WIDTH) -> pd.DataFrame:
    """Measured vs paper per (method, column), with measured - paper and whether the paper's mean lies in
    the measured 95% CI (only where that CI is narrower than ``max_ci_width`` and not of zero width).  Parameter columns
    (learnable, total_params, latency_ms) compare medians."""
    paper = paper_numbers(table.grid, directory)
    measured = table.cells[["method", "column", "mean", "std", "n", "ci_low", "ci_high"]].copy()
    extra = []
    for method, info in table.info.iterrows():
        for key in ("learnable", "total_params", "latency_ms"):
            extra.append(dict(method=method, column=key, mean=info[key], std=math.nan, n=0,
                              ci_low=math.nan, ci_high=math.nan))
    measured = pd.concat([measured, pd.DataFrame(extra)], ignore_index=True)
    df = paper.merge(measured, on=["method", "column"], how="left")
    df["diff"] = df["mean"] - df["paper_mean"]
    df["ci_width"] = df["ci_high"] - df["ci_low"]
    df["ci_too_wide"] = df["ci_width"] >= max_ci_width
    df["ci_zero_width"] = df["ci_width"] == 0
    # Answered only where the CI is narrow enough to say something and has a width at all (None otherwise).
    df["paper_in_ci"] = [(lo <= p <= hi) if not (math.isnan(lo) or math.isnan(hi) or wide or flat) else None
                         for p, lo, hi, wide, flat in zip(df["paper_mean"], df["ci_low"], df["ci_high"],
                                                          df["ci_too_wide"], df["ci_zero_width"])]
    labels = {c.key: f"{c.group} {'mean' if c.is_mean else c.label}" for c in table.columns}
    labels.update(learnable="# learnable params", total_params="# params", latency_ms="latency (ms)")
    df.insert(1, "row_label", [table.grid.row(m).label for m in df["method"]])
    df.insert(3, "column_label", [labels.get(k, k) for k in df["column"]])
    df.insert(0, "profile", table.profile)
    df.insert(0, "table", table.grid.name)
    return df.rename(columns={"mean": "measured_mean", "std": "measured_std", "n": "seeds"})


def _fmt(mean: float, std: float, column: str) -> str:
    if mean is None or math.isnan(mean):
        return DASH
    if column in ("learnable", "total_params"):
        return fmt_params(mean)
    text = fmt_num(mean)
    return text + (f" \u00b1 {fmt_num(std)}" if std is not None and not math.isnan(std) else "")


def _diff_ci(r, missing: str) -> tuple[str, str]:
    """(measured - paper, measured 95% CI) of one compared row as text; ``missing`` where there is none."""
    diff = missing if math.isnan(r.diff) else (fmt_params(r.diff) if r.column in ("learnable", "total_params")
                                               else f"{r.diff:+.1f}")
    ci = missing if math.isnan(r.ci_low) else f"[{fmt_num(r.ci_low)}, {fmt_num(r.ci_high)}]"
    return diff, ci


def compare_markdown(table: Table, directory: str | Path | None = None) -> str:
    df = compare_frame(table, directory)
    lines = [f"**{table.grid.name} vs the paper's {table.grid.paper_table}**: measured by orca-bench (profile "
             f"{table.profile}) beside the numbers the paper reports (results/paper, transcribed). "
             f"diff = measured - paper. {_ci_rule()} {provenance_sentence(table)}", "",
             "| Method | Column | measured | paper | diff | measured 95% CI | paper in CI |",
             "|:--|:--|--:|--:|--:|--:|:-:|"]
    for r in df.itertuples():
        diff, ci = _diff_ci(r, DASH)
        inside = _inside(r)
        lines.append(f"| {r.row_label} | {r.column_label} | {_fmt(r.measured_mean, r.measured_std, r.column)} | "
                     f"{_fmt(r.paper_mean, r.paper_std, r.column)} | {diff} | {ci} | {inside} |")
    return "\n".join(lines) + "\n"


def _ci_rule() -> str:
    return (f"paper in CI: whether the paper's mean lies inside our 95% CI, answered only where that CI is "
            f"narrower than {MAX_CI_WIDTH:g} points (else \"CI too wide\") and not of zero width (\"all "
            f"outcomes equal\": every episode of every seed scored the same, so the bootstrap shows no uncertainty).")


def _inside(r) -> str:
    if bool(r.ci_too_wide):
        return "CI too wide"
    if bool(r.ci_zero_width):
        return "all outcomes equal"
    return DASH if r.paper_in_ci is None else ("yes" if r.paper_in_ci else "no")


def compare_latex(table: Table, directory: str | Path | None = None) -> str:
    md_rows = compare_frame(table, directory)
    out = [f"% Generated by `bench table {table.grid.name} --profile {table.profile} --compare paper`.",
           "\\begin{table}[h]",
           f"  \\caption{{{tex_escape(f'{table.grid.name}: measured by orca-bench (profile {table.profile}) vs the paper ({table.grid.paper_table}); diff = measured - paper; ' + _ci_rule() + ' ' + provenance_sentence(table))}}}",
           "  \\centering",
           "  \\resizebox{\\linewidth}{!}{",
           "  \\begin{tabular}{l|l|c|c|c|c|c}",
           "    \\toprule",
           "    Method & Column & Measured & Paper & Diff & Measured 95\\% CI & Paper in CI \\\\",
           "    \\midrule"]
    for r in md_rows.itertuples():
        diff, ci = _diff_ci(r, "--")
        out.append("    " + " & ".join(tex_escape(x) for x in (
            r.row_label, r.column_label, _fmt(r.measured_mean, r.measured_std, r.column),
            _fmt(r.paper_mean, r.paper_std, r.column), diff, ci, _inside(r)))
                   + " \\\\")
    out += ["    \\bottomrule", "  \\end{tabular}}", "\\end{table}"]
    return "\n".join(out) + "\n"


def compare_csv(table: Table, directory: str | Path | None = None) -> str:
    buf = io.StringIO()
    compare_frame(table, directory).to_csv(buf, index=False, float_format="%.4f", lineterminator="\n")
    return buf.getvalue()


COMPARE_RENDERERS = {"markdown": compare_markdown, "latex": compare_latex, "csv": compare_csv}
