"""The paper's Fig. 3(a): the null condition (SCR) against text conditions, task by task, from records.

The paper's point: text conditions help some tasks (Button-press, Reacher) and hurt others (Cheetah-run).
The figure has two panels over the same tasks: the score of each method (mean over seeds as a bar, each
seed as a dot, the sample std as an error bar), and each text condition's difference to SCR (mean over
seeds), which is where "disadvantageous in some tasks" shows.  Scores are the records' ``best`` (the
reported metric: DMC return / 10, MetaWorld and Adroit success %).  A task without an SCR record has no
difference bar; a missing (task, method) is left empty, never filled.
"""
from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Sequence

import pandas as pd

from bench.errors import UserError

#: SCR (the null condition) first: differences are taken against it.
METHODS = ("scr", "text-simple", "text-caption")
#: Tables 1 and 2's columns, in the paper's order.
DEFAULT_GRIDS = ("table1", "table2")


def default_tasks() -> tuple[str, ...]:
    from bench.grids import get_grid

    out: list[str] = []
    for name in DEFAULT_GRIDS:
        out += [t for t in get_grid(name).tasks if t not in out]
    return tuple(out)


def fig3a_frame(results_dir: str | Path = "results", profile: str = "tiny", tasks: Sequence[str] | None = None,
                methods: Sequence[str] = METHODS) -> pd.DataFrame:
    """One row per (task, method) with records: mean and std over seeds, the seeds' values, the difference
    to the first method (SCR) and the metric's name; in task order, tasks without any record dropped."""
    from bench.records import profile_records
    from bench.stats import mean_std

    tasks = tuple(tasks or default_tasks())
    values: dict[tuple[str, str], list[float]] = {}
    metric: dict[str, str] = {}
    # profile_records, as tables read them: an unreadable record is named and skipped, copies collapse
    for rec in profile_records(results_dir, profile, status="ok"):
        if rec["task"] in tasks and rec["method"] in methods:
            values.setdefault((rec["task"], rec["method"]), []).append(float(rec["best"]))
            metric[rec["task"]] = rec.get("metric", {}).get("name", "")
    rows = []
    for task in tasks:
        base = values.get((task, methods[0]))
        base_mean = mean_std(base)[0] if base else math.nan
        for method in methods:
            v = values.get((task, method))
            if not v:
                continue
            mean, std = mean_std(v)
            rows.append(dict(task=task, method=method, mean=mean, std=std, n=len(v), values=sorted(v),
                             diff=mean - base_mean if method != methods[0] else 0.0, metric=metric.get(task, "")))
    return pd.DataFrame(rows, columns=["task", "method", "mean", "std", "n", "values", "diff", "metric"])


def fig3a_png(frame: pd.DataFrame, profile: str, methods: Sequence[str] = METHODS) -> bytes:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    import numpy as np

    from bench.registry import METHODS as REGISTRY

    tasks = list(dict.fromkeys(frame["task"]))
    label = {m: (REGISTRY.get(m).label if m in REGISTRY else m) for m in methods}
    colors = {m: plt.get_cmap("tab10")(i) for i, m in enumerate(methods)}
    x = np.arange(len(tasks))
    width = 0.8 / len(methods)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(max(6.0, 0.9 * len(tasks) + 2), 6.2), sharex=True,
                                      gridspec_kw={"height_ratios": [3, 2]})
    for i, m in enumerate(methods):
        sub = frame[frame["method"] == m].set_index("task")
        xs = [x[tasks.index(t)] + (i - (len(methods) - 1) / 2) * width for t in sub.index]
        top.bar(xs, sub["mean"], width, yerr=sub["std"].fillna(0.0), capsize=2, color=colors[m],
                label=f"{label[m]}", alpha=0.85)
        for xi, vals in zip(xs, sub["values"]):
            top.scatter([xi] * len(vals), vals, s=8, color="black", zorder=3)
        if i:
            diffs = sub["diff"].dropna()
            dx = [x[tasks.index(t)] + (i - len(methods) / 2) * (0.8 / max(1, len(methods) - 1)) for t in diffs.index]
            bottom.bar(dx, diffs, 0.8 / max(1, len(methods) - 1), color=colors[m], label=f"{label[m]} - {label[methods[0]]}")
    top.set_ylabel("score (DMC: return / 10;\nMetaWorld, Adroit: success %)", fontsize=8)
    top.legend(fontsize=7, loc="best")
    bottom.axhline(0.0, color="black", lw=0.8)
    bottom.set_ylabel(f"text - {label[methods[0]]}", fontsize=8)
    bottom.legend(fontsize=7, loc="best")
    bottom.set_xticks(x)
    bottom.set_xticklabels(tasks, rotation=35, ha="right", fontsize=8)
    seeds = sorted(set(frame["n"]))
    fig.suptitle(f"Fig. 3(a): null condition (SCR) vs text conditions per task, profile {profile} "
                 f"(bars: mean over {'/'.join(map(str, seeds))} seeds, dots: seeds, whiskers: std)", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def write_fig3a(results_dir: str | Path = "results", profile: str = "tiny", tasks: Sequence[str] | None = None,
                out: str | Path | None = None) -> tuple[Path, pd.DataFrame]:
    """Write the PNG (default ``<results>/figures/<profile>/fig3a.png``) and its numbers beside it (.csv)."""
    from bench.io import write_bytes

    frame = fig3a_frame(results_dir, profile, tasks)
    if frame.empty or not (frame["method"] == METHODS[0]).any():
        raise UserError(f"no ok records of {', '.join(METHODS)} under {str(Path(results_dir) / 'runs' / profile)!r}"
                        + ("" if frame.empty else f" with {METHODS[0]}, the null condition the figure compares against"),
                        f"run them first: `bench sweep table1 --methods {','.join(METHODS)} --profile {profile}`")
    path = Path(out) if out else Path(results_dir) / "figures" / profile / "fig3a.png"
    write_bytes(path, fig3a_png(frame, profile))
    table = frame.assign(values=frame["values"].map(lambda v: " ".join(f"{x:g}" for x in v)))
    write_bytes(path.with_suffix(".csv"), table.to_csv(index=False).encode())
    return path, frame
