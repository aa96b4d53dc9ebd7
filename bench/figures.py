"""Learning curves per table, one line per method (mean over seeds, band = min..max over seeds), one panel
per task, PNG: the metric of every online evaluation vs epoch (from the records' ``evaluations``), and the
behaviour-cloning loss of every epoch (``train.loss``), which shows training even where a profile
evaluates only once.
"""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pandas as pd

from bench.grids import Grid
from bench.io import write_bytes


def curves_frame(frame: pd.DataFrame) -> pd.DataFrame:
    """One row per (task, method, seed, epoch) of ok records: the evaluation's mean over episodes."""
    rows = []
    for r in frame[frame["status"] == "ok"].itertuples():
        for ev in r.record.get("evaluations", []):
            rows.append(dict(task=r.task, method=r.method, seed=r.seed, epoch=int(ev["epoch"]), value=float(ev["mean"]),
                             metric=r.record.get("metric", {}).get("name", "")))
    return pd.DataFrame(rows, columns=["task", "method", "seed", "epoch", "value", "metric"])


def loss_frame(frame: pd.DataFrame) -> pd.DataFrame:
    """One row per (task, method, seed, epoch) of ok records: that epoch's mean training loss."""
    rows = []
    for r in frame[frame["status"] == "ok"].itertuples():
        for epoch, loss in enumerate(r.record.get("train", {}).get("loss", []), start=1):
            rows.append(dict(task=r.task, method=r.method, seed=r.seed, epoch=epoch, value=float(loss),
                             metric="BC loss (MSE)"))
    return pd.DataFrame(rows, columns=["task", "method", "seed", "epoch", "value", "metric"])


def learning_curves_png(grid: Grid, frame: pd.DataFrame, profile: str, kind: str = "metric") -> bytes | None:
    """The figure as PNG bytes (``kind`` "metric" or "loss"); None when the grid has nothing to draw."""
    curves = curves_frame(frame) if kind == "metric" else loss_frame(frame)
    if curves.empty:
        return None
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    tasks = list(grid.tasks)
    ncols = min(5, len(tasks))
    nrows = math.ceil(len(tasks) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.2 * ncols, 2.6 * nrows + 0.6), squeeze=False)
    colors = plt.get_cmap("tab10")
    labels = {r.method: r.label for r in grid.rows}
    for i, task in enumerate(tasks):
        ax = axes[i // ncols][i % ncols]
        sub = curves[curves["task"] == task]
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("epoch", fontsize=8)
        ax.tick_params(labelsize=7)
        if not sub.empty:
            ax.set_ylabel(sub["metric"].iloc[0], fontsize=8)
        if sub.empty:
            ax.text(0.5, 0.5, "no records", ha="center", va="center", transform=ax.transAxes, fontsize=8)
            continue
        for j, method in enumerate(grid.methods):
            m = sub[sub["method"] == method]
            if m.empty:
                continue
            g = m.groupby("epoch")["value"]
            epochs = np.asarray(g.mean().index)
            ax.plot(epochs, g.mean().values, marker="o", ms=3, lw=1.2, color=colors(j % 10),
                    label=f"{labels[method]} (n={m['seed'].nunique()})")
            ax.fill_between(epochs, g.min().values, g.max().values, color=colors(j % 10), alpha=0.15, lw=0)
        if kind == "loss":
            ax.set_yscale("log")
        ax.legend(fontsize=6, loc="best")
    for k in range(len(tasks), nrows * ncols):
        axes[k // ncols][k % ncols].axis("off")
    what = "evaluation metric" if kind == "metric" else "behaviour-cloning loss"
    fig.suptitle(f"{grid.name} ({grid.paper_table}): {what} vs epoch, profile {profile}; "
                 "line = mean over seeds, band = min..max", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def write_learning_curves(grid: Grid, results_dir: str | Path = "results", profile: str = "tiny",
                          frame: pd.DataFrame | None = None) -> Path | None:
    """Write ``results/tables/<profile>/<grid>.png`` (metric) and ``<grid>_loss.png`` atomically; returns the
    metric figure's path, None (nothing written) without records."""
    from bench.tables import output_dir, records_frame

    frame = records_frame(results_dir, profile, grid) if frame is None else frame
    png = learning_curves_png(grid, frame, profile)
    if png is None:
        return None
    path = output_dir(results_dir, profile) / f"{grid.name}.png"
    write_bytes(path, png)
    loss_png = learning_curves_png(grid, frame, profile, kind="loss")
    if loss_png is not None:
        write_bytes(path.with_name(f"{grid.name}_loss.png"), loss_png)
    return path
