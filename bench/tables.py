"""Records -> DataFrame -> a paper table: Markdown, LaTeX in the paper's format, CSV, and the comparison
with the paper's reported numbers.

Every number comes from records (``results/runs``); the paper's numbers only from ``results/paper``.  A
cell is mean +- sample std over seeds of each run's reported (best) evaluation, with a bootstrap 95% CI
(see ``bench.stats``).  A cell without ok records shows "–" and is never filled; failed runs are not
counted in a cell, they are counted and listed under the table and the cell is marked "†".  Per-suite
means are means of the row's task means, shown only when every task of the suite has a value.

What keeps a table from misleading: bold only on a best that is unique at the printed precision; each
method beside SCR as a paired difference with its CI (``<grid>-vs-scr``); "paper in CI" judged only where
our CI is narrower than ``MAX_CI_WIDTH``; whether the numbers can be set beside the paper's is read from
the records' model size and weights (never from the profile's name); the Backbone column keeps the paper's
label and footnotes what the records say ran when the two differ.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import pandas as pd

from bench import stats
from bench.errors import UserError
from bench.grids import Grid
from bench.io import write_text
from bench.records import iter_records, profile_records

DASH = "\u2013"
FAILED = "\u2020"
#: ``train.learnable_params`` groups that belong to the representation (not the policy or compression).
REPRESENTATION_GROUPS = ("encoder", "condition")
FORMATS = ("markdown", "latex", "csv")
SUFFIX = {"markdown": "md", "latex": "tex", "csv": "csv"}
RECORD_COLUMNS = ("task", "suite", "method", "seed", "profile", "status", "best", "error", "path", "record")
#: The method every other row is compared with, paired by seed and episode (the paper's baseline).
REFERENCE = "scr"
#: "paper in CI" is answered only where our 95% CI is at most this wide (metric points, on 0..100):
#: a wider interval contains almost anything and the answer would say nothing.
MAX_CI_WIDTH = 20.0
#: Below this many seeds x episodes per cell a percentile bootstrap cannot show the spread the sample
#: lacks (identical outcomes give a zero-width interval); the paired caption says so.
FEW_OUTCOMES = 10
#: Info column whose paper labels are checked against the backbone the records name.
BACKBONE_COLUMN = "Backbone"
SUPERSCRIPTS = "\u00b9\u00b2\u00b3\u2074\u2075\u2076\u2077\u2078\u2079"


def paper_dir() -> Path:
    from bench.provenance import REPO_ROOT

    return REPO_ROOT / "results" / "paper"


# --- records ---------------------------------------------------------------------------------------------
def records_frame(results_dir: str | Path = "results", profile: str | None = None,
                  grid: Grid | None = None) -> pd.DataFrame:
    """One row per record (ok and failed) of ``profile``, restricted to ``grid``'s methods and tasks."""
    rows = []
    for rec in (profile_records(results_dir, profile) if profile else iter_records(results_dir, None, status=None)):
        if grid is not None and (rec["method"] not in grid.methods or rec["task"] not in grid.tasks):
            continue
        err = rec.get("error") or {}
        rows.append(dict(task=rec["task"], suite=rec["suite"], method=rec["method"], seed=rec["seed"],
                         profile=rec["profile"], status=rec["status"], best=rec.get("best"),
                         error=f"{err.get('type', 'Error')}: {err.get('message', '')}" if err else "",
                         path=rec.get("_path", ""), record=rec))
    return pd.DataFrame(rows, columns=list(RECORD_COLUMNS))


def learnable_params(record: dict[str, Any]) -> float | None:
    """Learnable parameters of the representation (encoder + condition), from ``train.learnable_params``."""
    groups = (record.get("train") or {}).get("learnable_params")
    if not isinstance(groups, dict):
        return None
    return float(sum(groups.get(g, 0) for g in REPRESENTATION_GROUPS))


def total_params(record: dict[str, Any]) -> float | None:
    """Table F's count, ``train.counted_params.total``: the modules that run on a frame (text encoder
    excluded, bench/params.py).  Older records without it: frozen parameters plus the representation's
    learnable ones (the whole pipeline, up blocks and VAE decoder included)."""
    train = record.get("train") or {}
    counted = train.get("counted_params")
    if isinstance(counted, dict) and "total" in counted:
        return float(counted["total"])
    learn = learnable_params(record)
    if "frozen_params" not in train or learn is None:
        return None
    return float(train["frozen_params"]) + learn


def latency_ms(record: dict[str, Any]) -> float | None:
    """Representation latency per frame at batch 1 (``timings.ms_per_frame_batch1``), else the evaluation's
    batched model time per frame (``timings.ms_per_frame``, older records)."""
    timings = record.get("timings") or {}
    value = timings.get("ms_per_frame_batch1", timings.get("ms_per_frame"))
    return float(value) if isinstance(value, (int, float)) else None


# --- the table -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Column:
    key: str  # task name, or "mean:<suite>"
    label: str
    suite: str
    group: str
    tasks: tuple[str, ...]  # the task, or the tasks a mean averages

    @property
    def is_mean(self) -> bool:
        return self.key.startswith("mean:")


def columns(grid: Grid) -> list[Column]:
    out = []
    for g in grid.groups:
        out += [Column(t, lab, g.suite, g.label, (t,)) for t, lab in zip(g.tasks, g.labels)]
        if g.mean:
            out.append(Column(f"mean:{g.suite}", "Mean", g.suite, g.label, g.tasks))
    return out


@dataclass(frozen=True, eq=False)
class Table:
    grid: Grid
    profile: str
    #: One row per (method, column): method, column, mean, std, n, failed, ci_low, ci_high, bold.
    cells: pd.DataFrame
    #: One row per method: learnable, total_params, latency_ms (medians over its records; NaN if absent).
    info: pd.DataFrame
    #: (task, method, seed, error) of every failed run in the grid.
    failures: tuple[tuple[str, str, int, str], ...] = ()
    unregistered_methods: tuple[str, ...] = ()
    unregistered_tasks: tuple[str, ...] = ()
    n_records: int = 0
    notes: tuple[str, ...] = field(default_factory=tuple)
    #: One row per (method, task column) other than the reference: diff, ci_low, ci_high, pairs,
    #: paired_episodes, episodes (``bench.stats.paired_difference``); empty when the grid has no reference row.
    paired: pd.DataFrame = field(default_factory=pd.DataFrame)
    #: Per method, the (backbone, arch) pairs its ok records say ran (``method_spec.backbone``, the
    #: encoder config's ``arch`` when it has one).
    backbones: dict[str, tuple[tuple[str, str], ...]] = field(default_factory=dict)
    #: Model sizes of the ok records (``config.profile.model_size``; the profile's field when a record
    #: lacks it), and how many ok records ran an encoder with random weights.
    model_sizes: tuple[str, ...] = ()
    random_weights: int = 0
    #: Per task, the metric's name as its records state it (``metric.name``).
    metrics: dict[str, str] = field(default_factory=dict)

    @property
    def columns(self) -> list[Column]:
        return columns(self.grid)

    def cell(self, method: str, column: str) -> dict[str, Any]:
        hit = self.cells[(self.cells["method"] == method) & (self.cells["column"] == column)]
        return hit.iloc[0].to_dict()

    def seeds_range(self) -> tuple[int, int]:
        n = self.cells.loc[(self.cells["n"] > 0) & ~self.cells["column"].str.startswith("mean:"), "n"]
        return (int(n.min()), int(n.max())) if len(n) else (0, 0)

    @property
    def paper_comparable(self) -> bool:
        """Whether these numbers may stand beside the paper's: every run used the published architectures
        with real weights (model size "full")."""
        return self.model_sizes == ("full",) and self.random_weights == 0


def _registered(names: Iterable[str], registry) -> set[str]:
    return {n for n in names if n in registry}


def build_table(grid: Grid, results_dir: str | Path = "results", profile: str = "tiny",
                n_boot: int = stats.N_BOOT, frame: pd.DataFrame | None = None) -> Table:
    from bench.registry import METHODS, TASKS

    df = records_frame(results_dir, profile, grid) if frame is None else frame
    ok = df[df["status"] == "ok"]
    rows = []
    for method in grid.methods:
        task_means: dict[str, float] = {}
        for col in columns(grid):
            if col.is_mean:
                vals = [task_means.get(t, math.nan) for t in col.tasks]
                complete = all(not math.isnan(v) for v in vals)
                rows.append(dict(method=method, column=col.key, mean=sum(vals) / len(vals) if complete else math.nan,
                                 std=math.nan, n=0, failed=0, ci_low=math.nan, ci_high=math.nan))
                continue
            recs = list(ok.loc[(ok["method"] == method) & (ok["task"] == col.key), "record"])
            failed = int(((df["method"] == method) & (df["task"] == col.key) & (df["status"] == "failed")).sum())
            st = stats.cell_stats(recs, n_boot=n_boot)
            task_means[col.key] = st["mean"]
            rows.append(dict(method=method, column=col.key, failed=failed, **st))
    cells = pd.DataFrame(rows)
    cells["bold"] = False
    for key, sub in cells.groupby("column", sort=False):
        shown = sub["mean"].round(1)
        # Bold only a best that is unique as printed: best of one value is no comparison, and a tie
        # (a column of 0.0) would mark the column, not a method.
        if shown.notna().sum() >= 2 and (shown == shown.max()).sum() == 1:
            cells.loc[sub.index, "bold"] = shown == shown.max()

    info_rows = []
    for method in grid.methods:
        recs = list(ok.loc[ok["method"] == method, "record"])
        info_rows.append(dict(method=method, **{
            name: _median([fn(r) for r in recs]) for name, fn in
            (("learnable", learnable_params), ("total_params", total_params), ("latency_ms", latency_ms))}))
    failures = tuple((r.task, r.method, int(r.seed), r.error) for r in df[df["status"] == "failed"].itertuples())
    # Record paths do not name overrides: say which runs of a cell used settings beyond the profile's.
    changed: dict[str, int] = {}
    for rec in ok["record"]:
        if rec.get("overrides"):
            text = ", ".join(f"{k}={v}" for k, v in sorted(rec["overrides"].items()))
            changed[text] = changed.get(text, 0) + 1
    extra = tuple(f"{n} run(s) used settings beyond profile {profile}: {text}." for text, n in changed.items())
    sizes = sorted({_model_size(rec, profile) for rec in ok["record"]}) or [_model_size({}, profile)]
    return Table(
        grid=grid, profile=profile, cells=cells, info=pd.DataFrame(info_rows).set_index("method"),
        failures=tuple(sorted(failures)),
        unregistered_methods=tuple(m for m in grid.methods if m not in _registered(grid.methods, METHODS)),
        unregistered_tasks=tuple(t for t in grid.tasks if t not in _registered(grid.tasks, TASKS)),
        n_records=len(df), notes=extra, paired=_paired(grid, ok, n_boot),
        backbones={m: tuple(sorted({b for b in map(_ran_backbone, ok.loc[ok["method"] == m, "record"]) if b}))
                   for m in grid.methods},
        model_sizes=tuple(sizes), random_weights=int(sum(_random_weights(rec) for rec in ok["record"])),
        metrics={rec["task"]: (rec.get("metric") or {}).get("name", "") for rec in ok["record"]},
    )


def _paired(grid: Grid, ok: pd.DataFrame, n_boot: int) -> pd.DataFrame:
    """Each method against ``REFERENCE`` per task column (nothing when the grid has no reference row)."""
    cols = ["method", "column", "diff", "ci_low", "ci_high", "pairs", "paired_episodes", "episodes"]
    if REFERENCE not in grid.methods:
        return pd.DataFrame(columns=cols)
    rows = []
    for method in grid.methods:
        if method == REFERENCE:
            continue
        for task in grid.tasks:
            recs = list(ok.loc[(ok["method"] == method) & (ok["task"] == task), "record"])
            ref = list(ok.loc[(ok["method"] == REFERENCE) & (ok["task"] == task), "record"])
            rows.append(dict(method=method, column=task, **stats.paired_difference(recs, ref, n_boot=n_boot)))
    return pd.DataFrame(rows, columns=cols)


def _model_size(record: dict[str, Any], profile: str) -> str:
    """The record's model size; for records without a config, the profile's ``model_size`` field."""
    size = ((record.get("config") or {}).get("profile") or {}).get("model_size")
    if size:
        return str(size)
    from bench.profiles import PROFILES

    return PROFILES[profile].model_size if profile in PROFILES else "unknown"


def _random_weights(record: dict[str, Any]) -> bool:
    weights = ((record.get("config") or {}).get("encoder") or {}).get("weights") or ""
    return str(weights).strip().lower() == "random"


def _ran_backbone(record: dict[str, Any]) -> tuple[str, str] | None:
    backbone = (record.get("method_spec") or {}).get("backbone")
    if not backbone:
        return None
    arch = ((record.get("config") or {}).get("encoder") or {}).get("arch") or ""
    return str(backbone), str(arch)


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
                "kept for comparability.")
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


def _median(values: list[float | None]) -> float:
    vals = sorted(v for v in values if v is not None)
    if not vals:
        return math.nan
    return float(pd.Series(vals).median())


# --- text pieces -----------------------------------------------------------------------------------------
def _num(x: float) -> str:
    return f"{x:.1f}"


def _params(x: float) -> str:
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
    return (f"Profile {table.profile} ({'; '.join(what)}): these are not the paper's numbers and test nothing "
            "about its claims.")


def caption(table: Table) -> str:
    lo, hi = table.seeds_range()
    plural = "seed" if hi == 1 else "seeds"
    seeds = "no runs yet" if hi == 0 else (f"{hi} {plural} per cell" if lo == hi else f"{lo}-{hi} seeds per cell")
    bold = (" Bold: the best of a column, only when it is unique at the shown precision (ties: no bold)."
            if table.grid.kind == "score" else "")
    return (f"{table.grid.caption} Measured by orca-bench: profile {table.profile}, {seeds}, mean "
            f"\u00b1 sample std over seeds of each run's best evaluation (mirrors the paper's "
            f"{table.grid.paper_table}).{bold} {provenance_sentence(table)}")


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
    std = "" if math.isnan(c["std"]) else _num(c["std"])
    return _num(c["mean"]), std, bool(c["bold"]), suffix


# --- markdown --------------------------------------------------------------------------------------------
def to_markdown(table: Table) -> str:
    grid = table.grid
    if grid.kind == "efficiency":
        return _efficiency_markdown(table)
    cols = table.columns
    header = [grid.row_header, *grid.info_columns, *_measured_headers(grid)]
    header += [f"{c.group} mean" if c.is_mean else c.label for c in cols]
    lines = [f"**{grid.name}** ({grid.paper_table} of the paper). {caption(table)}", "",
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
    return [_params(table.info.loc[method, "learnable"]) for c in table.grid.measured_columns if c == "learnable"]


def _efficiency_values(table: Table, method: str) -> list[str]:
    info = table.info.loc[method]
    lat = info["latency_ms"]
    learn = info["learnable"]
    return [_params(info["total_params"]) if not math.isnan(info["total_params"]) else DASH,
            DASH if math.isnan(learn) else ("0" if learn == 0 else _params(learn)),
            DASH if math.isnan(lat) else f"{lat:.0f}ms"]


def _efficiency_markdown(table: Table) -> str:
    grid = table.grid
    lines = [f"**{grid.name}** ({grid.paper_table} of the paper). {grid.caption} Measured by orca-bench: "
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


# --- comparison with the paper ---------------------------------------------------------------------------
def paper_numbers(grid: Grid, directory: str | Path | None = None) -> pd.DataFrame:
    """The paper's numbers for ``grid``: method, column (task or mean:<suite>), paper_mean, paper_std."""
    directory = Path(directory) if directory else paper_dir()
    rows: list[dict] = []
    path = directory / f"{grid.name}.csv"
    if path.exists():
        df = pd.read_csv(path)
        for r in df.itertuples():
            rows.append(dict(method=r.method, column=f"mean:{r.suite}" if r.task == "mean" else r.task,
                             paper_mean=float(r.mean), paper_std=float(r.std) if pd.notna(r.std) else math.nan))
    params = directory / "params.csv"
    if params.exists():
        df = pd.read_csv(params)
        for r in df[df["table"] == grid.name].itertuples():
            scale = 1e6 if r.unit == "M" else 1.0
            key = {"learnable_params": "learnable", "total_params": "total_params", "latency": "latency_ms"}[r.quantity]
            rows.append(dict(method=r.method, column=key, paper_mean=float(r.value) * scale, paper_std=math.nan))
    if not rows:
        raise UserError(f"no paper numbers for table {grid.name!r} in {directory}",
                        "see results/paper/README.md; regenerate with results/paper/transcribe.py")
    return pd.DataFrame(rows)


def compare_frame(table: Table, directory: str | Path | None = None,
                  max_ci_width: float = MAX_CI_WIDTH) -> pd.DataFrame:
    """Measured vs paper per (method, column), with measured - paper and whether the paper's mean lies in
    the measured 95% CI (only where that CI is at most ``max_ci_width`` wide).  Parameter columns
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
    df["ci_too_wide"] = df["ci_width"] > max_ci_width
    # Answered only where the CI is narrow enough to say something (None: no CI, or too wide).
    df["paper_in_ci"] = [(lo <= p <= hi) if not (math.isnan(lo) or math.isnan(hi) or wide) else None
                         for p, lo, hi, wide in zip(df["paper_mean"], df["ci_low"], df["ci_high"], df["ci_too_wide"])]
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
        return _params(mean)
    text = _num(mean)
    return text + (f" \u00b1 {_num(std)}" if std is not None and not math.isnan(std) else "")


def compare_markdown(table: Table, directory: str | Path | None = None) -> str:
    df = compare_frame(table, directory)
    lines = [f"**{table.grid.name} vs the paper's {table.grid.paper_table}**: measured by orca-bench (profile "
             f"{table.profile}) beside the numbers the paper reports (results/paper, transcribed). "
             f"diff = measured - paper. {_ci_rule()} {provenance_sentence(table)}", "",
             "| Method | Column | measured | paper | diff | measured 95% CI | paper in CI |",
             "|:--|:--|--:|--:|--:|--:|:-:|"]
    for r in df.itertuples():
        diff = DASH if math.isnan(r.diff) else (_params(r.diff) if r.column in ("learnable", "total_params")
                                                else f"{r.diff:+.1f}")
        ci = DASH if math.isnan(r.ci_low) else f"[{_num(r.ci_low)}, {_num(r.ci_high)}]"
        inside = _inside(r.paper_in_ci, r.ci_too_wide)
        lines.append(f"| {r.row_label} | {r.column_label} | {_fmt(r.measured_mean, r.measured_std, r.column)} | "
                     f"{_fmt(r.paper_mean, r.paper_std, r.column)} | {diff} | {ci} | {inside} |")
    return "\n".join(lines) + "\n"


def _ci_rule() -> str:
    return (f"paper in CI: whether the paper's mean lies inside our 95% CI, answered only where that CI is at "
            f"most {MAX_CI_WIDTH:g} points wide (else \"CI too wide\").")


def _inside(paper_in_ci, too_wide) -> str:
    if too_wide is not None and bool(too_wide):
        return "CI too wide"
    return DASH if paper_in_ci is None else ("yes" if paper_in_ci else "no")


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
        diff = "--" if math.isnan(r.diff) else (_params(r.diff) if r.column in ("learnable", "total_params")
                                                else f"{r.diff:+.1f}")
        ci = "--" if math.isnan(r.ci_low) else f"[{_num(r.ci_low)}, {_num(r.ci_high)}]"
        out.append("    " + " & ".join(tex_escape(x) for x in (
            r.row_label, r.column_label, _fmt(r.measured_mean, r.measured_std, r.column),
            _fmt(r.paper_mean, r.paper_std, r.column), diff, ci, _inside(r.paper_in_ci, r.ci_too_wide)))
                   + " \\\\")
    out += ["    \\bottomrule", "  \\end{tabular}}", "\\end{table}"]
    return "\n".join(out) + "\n"


def compare_csv(table: Table, directory: str | Path | None = None) -> str:
    buf = io.StringIO()
    compare_frame(table, directory).to_csv(buf, index=False, float_format="%.4f", lineterminator="\n")
    return buf.getvalue()


COMPARE_RENDERERS = {"markdown": compare_markdown, "latex": compare_latex, "csv": compare_csv}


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


def has_paired(table: Table) -> bool:
    return table.grid.kind == "score" and not table.paired.empty


# --- files -----------------------------------------------------------------------------------------------
def output_dir(results_dir: str | Path, profile: str) -> Path:
    return Path(results_dir) / "tables" / profile


def write_outputs(table: Table, formats: Iterable[str], results_dir: str | Path = "results",
                  compare: str | None = None, figure: bool = False) -> list[Path]:
    """Render ``formats`` (and the comparisons with the paper and with SCR, and the learning-curve and
    bar figures) atomically under ``results/tables/<profile>/``; returns the paths written."""
    out_dir = output_dir(results_dir, table.profile)
    written = []
    for fmt in formats:
        path = out_dir / f"{table.grid.name}.{SUFFIX[fmt]}"
        write_text(path, RENDERERS[fmt](table))
        written.append(path)
        if compare == "paper":
            path = out_dir / f"{table.grid.name}-vs-paper.{SUFFIX[fmt]}"
            write_text(path, COMPARE_RENDERERS[fmt](table))
            written.append(path)
        if has_paired(table):
            path = out_dir / f"{table.grid.name}-vs-{REFERENCE}.{SUFFIX[fmt]}"
            write_text(path, PAIRED_RENDERERS[fmt](table))
            written.append(path)
    if figure:
        from bench.figures import write_bars, write_learning_curves

        path = write_learning_curves(table.grid, results_dir, table.profile)
        if path is not None:
            written.append(path)
        path = write_bars(table, out_dir / f"{table.grid.name}_bars.png")
        if path is not None:
            written.append(path)
    return written
