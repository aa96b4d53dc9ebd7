"""Records -> the data of a paper table: cells, per-method info, failures and paired comparisons, no text.

Every number comes from records (``results/runs``).  A cell is mean +- sample std over seeds of each run's
reported (best) evaluation, with a bootstrap 95% CI (see ``bench.stats``).  A cell without ok records has
no value and is never filled; failed runs are not counted in a cell, they are counted and listed.  A
per-suite mean is the mean of the row's task means, only when every task of the suite has a value.  Bold
marks a best that is unique at the printed precision (0.1); each method is paired with ``REFERENCE``
(SCR) by seed and episode.  Whether the numbers can stand beside the paper's is read from the records'
model size and weights, never from the profile's name.

Rendering is ``bench.table_render``; the comparison with the paper ``bench.table_compare``; writing files
``bench.tables``.  This module imports none of them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import pandas as pd

from bench import stats
from bench.grids import Grid
from bench.records import iter_records, profile_records

#: ``train.learnable_params`` groups that belong to the representation (not the policy or compression).
REPRESENTATION_GROUPS = ("encoder", "condition")
RECORD_COLUMNS = ("task", "suite", "method", "seed", "profile", "status", "best", "error", "path", "record")
#: The method every other row is compared with, paired by seed and episode (the paper's baseline).
REFERENCE = "scr"


def fmt_num(x: float) -> str:
    """A score as printed: one decimal.  Bold is decided on this text, so it lives with the data."""
    return f"{x:.1f}"


def output_dir(results_dir: str | Path, profile: str) -> Path:
    """Where a profile's rendered tables and figures live: ``results/tables/<profile>/``."""
    return Path(results_dir) / "tables" / profile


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
    #: How many ok records ran an encoder with the small weights pretrained here (a ``weights/`` path of
    #: this repository: `bench pretrain`), not the published ones.
    pretrained_here: int = 0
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
        return self.model_sizes == ("full",) and self.random_weights == 0 and self.pretrained_here == 0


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
        # Compared as printed: pandas' round(1) takes 0.35 to 0.4 where "%.1f" prints 0.3 (binary 0.35 is below).
        shown = sub["mean"].map(lambda x: x if math.isnan(x) else float(fmt_num(x)))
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
    from bench.runkey import result_overrides

    for rec in ok["record"]:
        given = result_overrides(rec.get("overrides") or {})
        if given:
            text = ", ".join(f"{k}={v}" for k, v in sorted(given.items()))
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
        pretrained_here=int(sum(_pretrained_here(rec) for rec in ok["record"])),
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


def _pretrained_here(record: dict[str, Any]) -> bool:
    """Whether the run's encoder, or an encoder its profile set up for it (ORCA's DINOv2), loaded the small
    weights made by `bench pretrain` (paths under this repository's ``weights/``)."""
    from bench.runkey import encoders_used

    config = record.get("config") or {}
    by_name = (config.get("profile") or {}).get("encoder_settings") or {}
    used = encoders_used(config)
    settings = [config.get("encoder") or {}] + [v for k, v in by_name.items() if k in used and isinstance(v, dict)]
    return any(_made_here(s) for s in settings)


def _made_here(encoder_settings: dict[str, Any]) -> bool:
    """Whether an encoder's settings load weights from this repository's ``weights/`` (`bench pretrain`)."""
    return str(encoder_settings.get("weights") or "").replace("\\", "/").startswith("weights/")


def _ran_backbone(record: dict[str, Any]) -> tuple[str, str] | None:
    """(backbone, arch) of the published model the run's encoder built; None when it loaded weights made here,
    whose architecture is the weights folder's own (the caption names them), not the config's ``arch``."""
    backbone = (record.get("method_spec") or {}).get("backbone")
    encoder = (record.get("config") or {}).get("encoder") or {}
    if not backbone or _made_here(encoder):
        return None
    arch = encoder.get("arch") or ""
    return str(backbone), str(arch)


def _median(values: list[float | None]) -> float:
    vals = sorted(v for v in values if v is not None)
    if not vals:
        return math.nan
    return float(pd.Series(vals).median())


def has_paired(table: Table) -> bool:
    """Whether the table has a paired comparison with ``REFERENCE`` to render (score grids with its row)."""
    return table.grid.kind == "score" and not table.paired.empty
