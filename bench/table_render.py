"""A table's model (``bench.table_model.Table``) -> text: Markdown, LaTeX in the paper's format, CSV, and
the paired comparison of each method with SCR in the same three formats.

What keeps a rendered table from misleading: ``DASH`` for a cell without ok records (never filled), ``FAILED`` on a
cell with failed runs (listed under the table), "(n=k)" on a cell with fewer seeds than the others, bold
only where the model marks a unique best, the Backbone column keeping the paper's label with a footnote
where the records say something else ran, and every caption saying whether the numbers may be read
beside the paper's.  No number is computed here beyond formatting.
"""
from __future__ import annotations

import io
import math
from typing import Any

import pandas as pd

from bench.grids import Grid
from bench.table_model import REFERENCE, Column, Table, fmt_num

DASH = "\u2013"
FAILED = "\u2020"
FORMATS = ("markdown", "latex", "csv")
#: Below this many seeds x episodes per cell a percentile bootstrap cannot show the spread the sample
#: lacks (identical outcomes give a zero-width interval); the paired caption says so.
FEW_OUTCOMES = 10
#: Info column whose paper labels are checked against the backbone the records name.
BACKBONE_COLUMN = "Backbone"
SUPERSCRIPTS = "\u00b9\u00b2\u00b3\u2074\u2075\u2076\u2077\u2078\u2079"


# --- footnotes of the Backbone column ---------------------------------------------------------------------
def backbone_footnotes(table: Table) -> dict[str, tuple[str, str]]:
    """method -> (mark, footnote) for rows whose paper Backbone label is not what their records ran."""
    grid = table.grid
    if BACKBONE_COLUMN not in grid.info_columns:
        return {}
    idx = grid.info_columns.index(BACKBONE_COLUMN)
    out: dict[str, tuple[str, str]] = {}
    texts: list[str] = []
    for row in grid.rows:
        ran = table.backbones.get(row.method, ())
        if not ran or all(b == row.info[idx] for b, _ in ran):
            continue
        what = ", ".join(b + (f" (encoder {_encoder_name(row.method)}, arch {a})" if a else "") for b, a in ran)
        text = (f"{row.label}: the paper prints {row.info[idx]}; the runs used {what}. The paper's label is "
                "kept for comparability." if grid.in_paper else
                f"{row.label}: the grid says {row.info[idx]}; the runs used {what}.")
        if table.model_sizes != ("full",):
            text += f" (At model size {'/'.join(table.model_sizes)}: a small config of that architecture's class.)"
        if text not in texts:
            texts.append(text)
        mark = SUPERSCRIPTS[texts.index(text) % len(SUPERSCRIPTS)]
        out[row.method] = (mark, text)
    return out


def _encoder_name(method: str) -> str:
    from bench.registry import METHODS

    return METHODS.get(method).encoder if method in METHODS else method


def _info_cells(table: Table, row) -> list[str]:
    """The row's descriptive cells, with the Backbone footnote mark where the records disagree."""
    cells = list(row.info)
    foot = backbone_footnotes(table).get(row.method)
    if foot:
        i = table.grid.info_columns.index(BACKBONE_COLUMN)
        cells[i] += foot[0]
    return cells


# --- text pieces -----------------------------------------------------------------------------------------

def fmt_params(x: float) -> str:
    """A parameter count as the paper prints it: "10.6M", "-" for none learnable, DASH when unknown."""
    if math.isnan(x):
        return DASH
    if x == 0:
        return "-"  # the paper's mark of a frozen representation
    return f"{x / 1e6:.1f}M"


def provenance_sentence(table: Table) -> str:
    """Whether the numbers may be read beside the paper's, from the records' model size and weights."""
    if table.paper_comparable:
        return (f"Profile {table.profile}: the published architectures with real weights, comparable in kind "
                "with the paper's numbers.")
    what = []
    if table.model_sizes != ("full",):
        what.append(f"model size {'/'.join(table.model_sizes)}: smaller models than the paper's")
    if table.random_weights:
        what.append(f"{table.random_weights} run(s) with random weights")
    if table.pretrained_here and not what:
        return (f"Profile {table.profile}: small models pretrained here on the tasks' frames (weights/, `bench "
                "pretrain`), not the published weights. These are not the paper's numbers: they compare the "
                "conditions at small scale.")
    if table.pretrained_here:
        what.append(f"{table.pretrained_here} run(s) with small models pretrained here")
    return (f"Profile {table.profile} ({'; '.join(what)}): these are not the paper's numbers and test nothing "
            "about its claims.")


def caption(table: Table) -> str:
    lo, hi = table.seeds_range()
    plural = "seed" if hi == 1 else "seeds"
    seeds = "no runs yet" if hi == 0 else (f"{hi} {plural} per cell" if lo == hi else f"{lo}-{hi} seeds per cell")
    bold = (" Bold: the best of a column, only when it is unique at the shown precision (ties: no bold)."
            if table.grid.kind == "score" else "")
    return (f"{table.grid.caption} Measured by orca-bench: profile {table.profile}, {seeds}, mean "
            f"\u00b1 sample std over seeds of each run's best evaluation"
            + (f" (mirrors the paper's {table.grid.paper_table})" if table.grid.in_paper else "")
            + f".{bold} {provenance_sentence(table)}")


def notes(table: Table) -> list[str]:
    out = []
    if table.grid.kind == "score":
        out.append(f"{DASH}: no ok record (never filled). "
                   "95% bootstrap CIs (seeds, then episodes) are in the CSV.")
    _, hi = table.seeds_range()
    few = table.cells[(table.cells["n"] > 0) & (table.cells["n"] < hi)]
    if len(few):
        out.append(f"(n=k): cell with fewer seeds than the others ({len(few)} cells).")
    seen = set()
    for mark, text in backbone_footnotes(table).values():
        if mark not in seen:
            seen.add(mark)
            out.append(f"{mark} {text}")
    if table.unregistered_methods:
        out.append("Not registered in this bench (rows stay missing): " + ", ".join(table.unregistered_methods) + ".")
    if table.unregistered_tasks:
        out.append("Not registered in this bench (columns stay missing): " + ", ".join(table.unregistered_tasks) + ".")
    if table.failures:
        out.append(f"{FAILED}: {len(table.failures)} failed run(s), not counted in the cells:")
        out += [f"  {t} / {m} / seed {s}: {_one_line(e)}" for t, m, s, e in table.failures]
    out += list(table.notes)
    if table.grid.notes:
        out.append(table.grid.notes)
    return out


def _one_line(text: str, limit: int = 160) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _cell_parts(table: Table, method: str, col: Column) -> tuple[str, str, bool, str]:
    """(mean text, std text, bold, suffix) of one cell; mean text is DASH when missing."""
    c = table.cell(method, col.key)
    suffix = ""
    if c["failed"]:
        suffix += FAILED
    _, hi = table.seeds_range()
    if not col.is_mean and 0 < c["n"] < hi:
        suffix += f" (n={int(c['n'])})"
    if math.isnan(c["mean"]):
        return DASH, "", False, suffix
    std = "" if math.isnan(c["std"]) else fmt_num(c["std"])
    return fmt_num(c["mean"]), std, bool(c["bold"]), suffix


# --- markdown --------------------------------------------------------------------------------------------
def to_markdown(table: Table) -> str:
    grid = table.grid
    if grid.kind == "efficiency":
        return _efficiency_markdown(table)
    cols = table.columns
    header = [grid.row_header, *grid.info_columns, *_measured_headers(grid)]
    header += [f"{c.group} mean" if c.is_mean else c.label for c in cols]
    lines = [f"**{grid.name}** ({grid.source}). {caption(table)}", "",
             "| " + " | ".join(header) + " |",
             "|" + "|".join([":--"] * (1 + len(grid.info_columns) + len(grid.measured_columns))
                            + ["--:"] * len(cols)) + "|"]
    for row in grid.rows:
        cells = [row.label, *_info_cells(table, row), *_measured_cells(table, row.method)]
        for col in cols:
            mean, std, bold, suffix = _cell_parts(table, row.method, col)
            text = f"**{mean}**" if bold else mean
            cells.append(text + (f" \u00b1 {std}" if std else "") + suffix)
        lines.append("| " + " | ".join(cells) + " |")
    lines += [""] + [f"- {n}" if not n.startswith("  ") else f"  - {n.strip()}" for n in notes(table)]
    return "\n".join(lines) + "\n"


def _measured_headers(grid: Grid) -> list[str]:
    return ["# learn. params." for c in grid.measured_columns if c == "learnable"]


def _measured_cells(table: Table, method: str) -> list[str]:
    return [fmt_params(table.info.loc[method, "learnable"]) for c in table.grid.measured_columns if c == "learnable"]


def _efficiency_values(table: Table, method: str) -> list[str]:
    info = table.info.loc[method]
    lat = info["latency_ms"]
    learn = info["learnable"]
    return [fmt_params(info["total_params"]) if not math.isnan(info["total_params"]) else DASH,
            DASH if math.isnan(learn) else ("0" if learn == 0 else fmt_params(learn)),
            DASH if math.isnan(lat) else f"{lat:.0f}ms"]


def _efficiency_markdown(table: Table) -> str:
    grid = table.grid
    lines = [f"**{grid.name}** ({grid.source}). {grid.caption} Measured by orca-bench: "
             f"profile {table.profile}, medians over the records of {', '.join(grid.tasks)}. "
             f"{provenance_sentence(table)}", "",
             "| Methods | #Params | #Learnable | Time |", "|:--|--:|--:|--:|"]
    for row in grid.rows:
        lines.append("| " + " | ".join([row.label, *_efficiency_values(table, row.method)]) + " |")
    lines += ["", f"- {DASH}: not measured (no record, or the record lacks train.frozen_params / "
                  "timings.ms_per_frame)."] + [f"- {n}" for n in notes(table)]
    return "\n".join(lines) + "\n"


# --- LaTeX -----------------------------------------------------------------------------------------------
_TEX_ESCAPES = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
                "\u2013": "--", "\u00b1": r"$\pm$", "\u2020": r"$^\dagger$", "\u2713": r"\checkmark",
                "\u2191": r"$\uparrow$", "\u2193": r"$\downarrow$", "\u2212": "$-$",
                **{ch: f"$^{{{i}}}$" for i, ch in enumerate(SUPERSCRIPTS, start=1)}}


def tex_escape(text: str) -> str:
    return "".join(_TEX_ESCAPES.get(ch, ch) for ch in str(text))


def to_latex(table: Table) -> str:
    """The paper's format: booktabs rules, ``mean \\footnotesize{$\\pm$ std}``, best per column in
    ``\\textbf``, suite groups as ``\\multicolumn`` headers, the whole tabular in a ``\\resizebox``.
    Needs ``booktabs``, ``graphicx`` and ``amssymb`` (for ``\\checkmark``)."""
    grid = table.grid
    if grid.kind == "efficiency":
        return _efficiency_latex(table)
    cols = table.columns
    lead = 1 + len(grid.info_columns) + len(grid.measured_columns)
    spec = ["l"] + ["c"] * (lead - 1)
    top = [""] * lead
    for g in grid.groups:
        spec.append("c" * len(g.tasks))
        spec += ["c"] if g.mean else []
        top.append(f"\\multicolumn{{{len(g.tasks)}}}{{c|}}{{{tex_escape(g.label)}}}")
        top += [""] if g.mean else []
    # The last group header takes no right rule when it closes the table (no mean column after it).
    if not grid.groups[-1].mean:
        top[-1] = top[-1].replace("{c|}", "{c}")
    second = [tex_escape(h) for h in (grid.row_header, *grid.info_columns, *_measured_headers(grid))]
    second += [tex_escape(c.label) for c in cols]
    env = "table*" if grid.wide else "table"
    out = [f"% Generated by `bench table {grid.name} --profile {table.profile}` from {table.n_records} records "
           "(results/runs); do not edit by hand.",
           "% Needs \\usepackage{booktabs}, \\usepackage{graphicx}, \\usepackage{amssymb}.",
           f"\\begin{{{env}}}[t]",
           f"  \\caption{{{tex_escape(caption(table))}}}",
           f"  \\label{{tab:bench-{grid.name}-{table.profile}}}",
           "  \\centering",
           "  \\resizebox{\\linewidth}{!}{",
           f"  \\begin{{tabular}}{{{'|'.join(spec)}}}",
           "    \\toprule",
           "    " + " & ".join(top) + " \\\\",
           "    " + " & ".join(second) + " \\\\",
           "    \\midrule",
           "    \\midrule"]
    for i, row in enumerate(grid.rows):
        if i in grid.rules_before:
            out.append("    \\midrule")
        cells = [row.latex or tex_escape(row.label), *map(tex_escape, _info_cells(table, row)),
                 *map(tex_escape, _measured_cells(table, row.method))]
        for col in cols:
            mean, std, bold, suffix = _cell_parts(table, row.method, col)
            text = "--" if mean == DASH else (f"\\textbf{{{mean}}}" if bold else mean)
            if std:
                text += f" \\footnotesize{{$\\pm$ {std}}}"
            cells.append(text + tex_escape(suffix))
        out.append("    " + " & ".join(cells) + " \\\\")
    out += ["    \\bottomrule", "  \\end{tabular}}", f"\\end{{{env}}}"]
    out += ["% " + line for line in notes(table)]
    return "\n".join(out) + "\n"


def _efficiency_latex(table: Table) -> str:
    grid = table.grid
    out = [f"% Generated by `bench table {grid.name} --profile {table.profile}`; do not edit by hand.",
           "% Needs \\usepackage{booktabs}, \\usepackage{graphicx}.",
           "\\begin{table}[h]",
           f"  \\caption{{{tex_escape(grid.caption + ' Measured by orca-bench: profile ' + table.profile + '. ' + provenance_sentence(table))}}}",
           f"  \\label{{tab:bench-{grid.name}-{table.profile}}}",
           "  \\centering",
           "  \\resizebox{0.7\\linewidth}{!}{",
           "  \\begin{tabular}{l|c|c|c}",
           "    \\toprule",
           "    Methods & \\#Params & \\#Learnable & Time \\\\",
           "    \\midrule",
           "    \\midrule"]
    for row in grid.rows:
        out.append("    " + " & ".join(tex_escape(v) for v in [row.label, *_efficiency_values(table, row.method)]) + " \\\\")
    out += ["    \\bottomrule", "  \\end{tabular}}", "\\end{table}"]
    return "\n".join(out) + "\n"


# --- CSV -------------------------------------------------------------------------------------------------
def to_frame(table: Table) -> pd.DataFrame:
    """Long format: one row per (method, column) with the numbers behind every printed cell."""
    grid = table.grid
    labels = {c.key: (c.group, c.label, c.suite) for c in table.columns}
    df = table.cells.copy()
    df.insert(0, "table", grid.name)
    df.insert(1, "profile", table.profile)
    df.insert(3, "row_label", [grid.row(m).label for m in df["method"]])
    df["group"] = [labels[k][0] for k in df["column"]]
    df["column_label"] = [labels[k][1] for k in df["column"]]
    df["suite"] = [labels[k][2] for k in df["column"]]
    df["registered"] = ~df["method"].isin(table.unregistered_methods) & \
        ~df["column"].isin(table.unregistered_tasks)
    info = table.info.reset_index()
    return df.merge(info, on="method", how="left")


def to_csv(table: Table) -> str:
    buf = io.StringIO()
    to_frame(table).to_csv(buf, index=False, float_format="%.4f", lineterminator="\n")
    return buf.getvalue()


RENDERERS = {"markdown": to_markdown, "latex": to_latex, "csv": to_csv}


# --- each method against the reference (SCR), paired ------------------------------------------------------
def _signed(x: float) -> str:
    text = f"{x:+.1f}"
    return "0.0" if text in ("+0.0", "-0.0") else text.replace("-", "\u2212")


def paired_cell(r) -> str:
    """"+3.2 [−1.0, +7.5]" with ↑ / ↓ when the CI lies above / below 0; DASH without pairs."""
    if not r["pairs"] or math.isnan(r["diff"]):
        return DASH
    arrow = "\u2191" if r["ci_low"] > 0 else ("\u2193" if r["ci_high"] < 0 else "")
    return f"{_signed(r['diff'])} [{_signed(r['ci_low'])}, {_signed(r['ci_high'])}]{arrow}"


def paired_caption(table: Table) -> str:
    ref = table.grid.row(REFERENCE).label
    pairs = table.paired.loc[table.paired["pairs"] > 0, "pairs"]
    seeds = f"{int(pairs.min())}-{int(pairs.max())}" if len(pairs) and pairs.min() != pairs.max() else \
        (str(int(pairs.max())) if len(pairs) else "no")
    unpaired = int((~table.paired.loc[table.paired["pairs"] > 0, "paired_episodes"].astype(bool)).sum())
    eps = " Episodes pair by start seed in every cell." if not unpaired else \
        f" Episodes pair by start seed except in {unpaired} cell(s), where each side's are resampled on its own."
    have = table.paired[table.paired["pairs"] > 0]
    outcomes = (have["pairs"] * have["episodes"]).min() if len(have) else 0
    if len(have) and outcomes < FEW_OUTCOMES:
        eps += (f" Some cells rest on {int(outcomes)} outcome(s) per method (seeds x episodes): so few that "
                "identical outcomes give a zero-width interval; read such a CI as a description of these runs, "
                "not as a test.")
    return (f"{table.grid.name}: each method minus {ref}, per task: the mean over the seeds both have ({seeds} "
            f"per cell) of the difference of their best-evaluation means, with a 95% paired bootstrap CI "
            f"(seeds, then episodes); \u2191 / \u2193: the CI lies above / below 0.{eps} "
            f"{provenance_sentence(table)}")


def _paired_lookup(table: Table) -> dict[tuple[str, str], Any]:
    return {(r["method"], r["column"]): r for _, r in table.paired.iterrows()}


def paired_markdown(table: Table) -> str:
    grid = table.grid
    look = _paired_lookup(table)
    tasks = [c for c in table.columns if not c.is_mean]
    lines = [f"**{grid.name} vs {grid.row(REFERENCE).label}**. {paired_caption(table)}", "",
             "| " + " | ".join([grid.row_header] + [c.label for c in tasks]) + " |",
             "|:--|" + "|".join(["--:"] * len(tasks)) + "|"]
    for row in grid.rows:
        if row.method == REFERENCE:
            continue
        lines.append("| " + " | ".join([row.label] + [paired_cell(look[(row.method, c.key)]) for c in tasks]) + " |")
    return "\n".join(lines) + "\n"


def paired_latex(table: Table) -> str:
    grid = table.grid
    look = _paired_lookup(table)
    tasks = [c for c in table.columns if not c.is_mean]
    out = [f"% Generated by `bench table {grid.name} --profile {table.profile}` from {table.n_records} records; "
           "do not edit by hand.",
           "\\begin{table*}[t]" if grid.wide else "\\begin{table}[t]",
           f"  \\caption{{{tex_escape(paired_caption(table))}}}",
           f"  \\label{{tab:bench-{grid.name}-vs-{REFERENCE}-{table.profile}}}",
           "  \\centering",
           "  \\resizebox{\\linewidth}{!}{",
           f"  \\begin{{tabular}}{{l|{'c' * len(tasks)}}}",
           "    \\toprule",
           "    " + " & ".join([tex_escape(grid.row_header)] + [tex_escape(c.label) for c in tasks]) + " \\\\",
           "    \\midrule"]
    for row in grid.rows:
        if row.method == REFERENCE:
            continue
        cells = [row.latex or tex_escape(row.label)] + [tex_escape(paired_cell(look[(row.method, c.key)])) for c in tasks]
        out.append("    " + " & ".join(cells) + " \\\\")
    out += ["    \\bottomrule", "  \\end{tabular}}", "\\end{table*}" if grid.wide else "\\end{table}"]
    return "\n".join(out) + "\n"


def paired_frame(table: Table) -> pd.DataFrame:
    df = table.paired.copy()
    df.insert(0, "table", table.grid.name)
    df.insert(1, "profile", table.profile)
    df.insert(2, "reference", REFERENCE)
    df["excludes_zero"] = (df["ci_low"] > 0) | (df["ci_high"] < 0)
    return df


def paired_csv(table: Table) -> str:
    buf = io.StringIO()
    paired_frame(table).to_csv(buf, index=False, float_format="%.4f", lineterminator="\n")
    return buf.getvalue()


PAIRED_RENDERERS = {"markdown": paired_markdown, "latex": paired_latex, "csv": paired_csv}
