"""Figures of a table, PNG: learning curves (one panel per task, one series per method) of the evaluation
metric (the records' ``evaluations``) and of the behaviour-cloning loss (``train.loss``), and per-task bar
charts of the table's cells with their 95% CIs.

A learning curve is drawn for what the records hold, so it reads right at any count of points per run:

* one evaluation per run: a point plot, methods along x (dots = seeds, diamond = mean with its 95% CI),
  with a note saying there is no curve; an epoch axis with a single tick would look broken;
* a few (2 .. ``FEW_POINTS``): markers joined by lines, nothing between the points suggested;
* many: lines with a band, the 95% CI over seeds then episodes (``bench.stats.bootstrap_ci``) for the
  metric, min..max over seeds for the loss (it has no episodes).
"""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pandas as pd

from bench import stats
from bench.grids import Grid
from bench.io import write_bytes
from bench.table_model import Table, output_dir, records_frame

#: Up to this many points per run a curve is markers and lines; above it, lines with CI bands.
FEW_POINTS = 5
#: Bootstrap replicates of a figure's CIs (a band's width, not a reported number).
FIGURE_BOOT = 500
CURVE_COLUMNS = ["task", "method", "seed", "epoch", "value", "metric", "episodes"]


def curves_frame(frame: pd.DataFrame) -> pd.DataFrame:
    """One row per (task, method, seed, epoch) of ok records: the evaluation's mean over episodes and its
    per-episode metrics."""
    rows = []
    for r in frame[frame["status"] == "ok"].itertuples():
        for ev in r.record.get("evaluations", []):
            eps = [float(e["metric"]) for e in ev.get("episodes", []) if "metric" in e] or [float(ev["mean"])]
            rows.append(dict(task=r.task, method=r.method, seed=r.seed, epoch=int(ev["epoch"]), value=float(ev["mean"]),
                             metric=r.record.get("metric", {}).get("name", ""), episodes=eps))
    return pd.DataFrame(rows, columns=CURVE_COLUMNS)


def loss_frame(frame: pd.DataFrame) -> pd.DataFrame:
    """One row per (task, method, seed, epoch) of ok records: that epoch's mean training loss."""
    rows = []
    for r in frame[frame["status"] == "ok"].itertuples():
        for epoch, loss in enumerate(r.record.get("train", {}).get("loss", []), start=1):
            rows.append(dict(task=r.task, method=r.method, seed=r.seed, epoch=epoch, value=float(loss),
                             metric="BC loss (MSE)", episodes=[float(loss)]))
    return pd.DataFrame(rows, columns=CURVE_COLUMNS)


def curve_style(points_per_run: int) -> str:
    """"points" (one point per run), "markers" (a few) or "bands" (many)."""
    if points_per_run <= 1:
        return "points"
    return "markers" if points_per_run <= FEW_POINTS else "bands"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _ci(groups: list[list[float]]) -> tuple[float, float]:
    return stats.bootstrap_ci(groups, n_boot=FIGURE_BOOT)


def _panels(plt, n: int, below: float = 0.45, footer: float = 0.0, width: float = 2.5, height: float = 1.9):
    """Up to 5 panels a row, laid out in inches (tight_layout measures every text and costs ~1 s a figure):
    ``width`` x ``height`` of each axes, ``below`` inches under each for its x labels, ``footer`` inches at the
    bottom for a legend or note."""
    ncols = min(5, n)
    nrows = math.ceil(n / ncols)
    left, right, top, gap_x, gap_y = 0.85, 0.15, 0.55, 0.9, below + 0.35
    fig_w = left + right + ncols * width + (ncols - 1) * gap_x
    fig_h = top + footer + below + nrows * height + (nrows - 1) * gap_y
    fig, axes = plt.subplots(nrows, ncols, figsize=(fig_w, fig_h), squeeze=False)
    fig.subplots_adjust(left=left / fig_w, right=1 - right / fig_w, top=1 - top / fig_h,
                        bottom=(footer + below) / fig_h, wspace=gap_x / width, hspace=gap_y / height)
    for k in range(n, nrows * ncols):
        axes[k // ncols][k % ncols].axis("off")
    return fig, [axes[i // ncols][i % ncols] for i in range(n)]


def learning_curves_figure(grid: Grid, frame: pd.DataFrame, profile: str, kind: str = "metric"):
    """(matplotlib figure, style) of ``kind`` "metric" or "loss"; None when the grid has nothing to draw."""
    curves = curves_frame(frame) if kind == "metric" else loss_frame(frame)
    if curves.empty:
        return None
    plt = _pyplot()
    style = curve_style(int(curves.groupby(["task", "method", "seed"])["epoch"].nunique().max()))
    labels = {r.method: r.label for r in grid.rows}
    colors = plt.get_cmap("tab10")
    fig, axes = _panels(plt, len(grid.tasks), below=0.85 if style == "points" else 0.45,
                        footer=0.3 if style == "points" else 0.55)
    for ax, task in zip(axes, grid.tasks):
        sub = curves[curves["task"] == task]
        ax.set_title(task, fontsize=9)
        ax.tick_params(labelsize=7)
        if sub.empty:
            ax.text(0.5, 0.5, "no records", ha="center", va="center", transform=ax.transAxes, fontsize=8)
            ax.set_xticks([])
            continue
        ax.set_ylabel(sub["metric"].iloc[0], fontsize=8)
        if style == "points":
            _point_panel(ax, sub, grid, labels, colors)
        else:
            _curve_panel(ax, sub, grid, labels, colors, style, kind)
        if kind == "loss":
            ax.set_yscale("log")
            ax.tick_params(which="both", labelsize=6)  # log axes label minor ticks too, at full size
    what = "evaluation metric" if kind == "metric" else "behaviour-cloning loss"
    how = {"points": "one point per run: dots = seeds, diamond = mean" + (" with 95% CI" if kind == "metric" else ""),
           "markers": "markers = mean over seeds at each point",
           "bands": "line = mean over seeds, band = " + ("95% CI (seeds, then episodes)" if kind == "metric"
                                                        else "min..max over seeds")}[style]
    fig.suptitle(f"{grid.title}: {what}, profile {profile}; {how}", fontsize=9)
    if style != "points":  # one legend for every panel (per-panel legends cover the curves)
        handles = {}
        for ax in axes:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                handles.setdefault(lab, h)
        order = [labels[m] for m in grid.methods if labels[m] in handles]
        seeds = curves.groupby("method")["seed"].nunique()
        fig.legend([handles[lab] for lab in order], order, loc="lower center", ncol=min(len(order), 8), fontsize=7,
                   frameon=False, title=f"seeds per method: {seeds.min()}" + (f"-{seeds.max()}" if seeds.max() != seeds.min() else ""),
                   title_fontsize=7)
    if style == "points":
        epochs = sorted(curves["epoch"].unique())
        fig.text(0.5, 0.005, f"Note: each run {'was evaluated' if kind == 'metric' else 'logged its loss'} once "
                             f"(epoch {', '.join(map(str, epochs))}), so there is no curve to draw.",
                 ha="center", va="bottom", fontsize=8, style="italic")
    return fig, style


def _point_panel(ax, sub: pd.DataFrame, grid: Grid, labels: dict, colors) -> None:
    present = [m for m in grid.methods if (sub["method"] == m).any()]
    for x, method in enumerate(present):
        m = sub[sub["method"] == method]
        color = colors(grid.methods.index(method) % 10)
        jitter = np.linspace(-0.15, 0.15, len(m)) if len(m) > 1 else np.zeros(1)
        ax.plot(x + jitter, m["value"].values, linestyle="none", marker="o", ms=3, alpha=0.6, color=color)
        mean = float(m["value"].mean())
        lo, hi = _ci(list(m["episodes"]))
        yerr = [[max(mean - lo, 0.0)], [max(hi - mean, 0.0)]] if not math.isnan(lo) else None
        ax.errorbar([x], [mean], yerr=yerr, linestyle="none", marker="D", ms=5, color=color, capsize=3, lw=1)
    ax.set_xticks(range(len(present)))
    ax.set_xticklabels([labels[m] for m in present], rotation=60, ha="right", fontsize=6)
    ax.set_xlim(-0.6, len(present) - 0.4)


def _curve_panel(ax, sub: pd.DataFrame, grid: Grid, labels: dict, colors, style: str, kind: str) -> None:
    ax.set_xlabel("epoch", fontsize=8)
    for j, method in enumerate(grid.methods):
        m = sub[sub["method"] == method]
        if m.empty:
            continue
        color = colors(j % 10)
        g = m.groupby("epoch")
        epochs = np.asarray(sorted(m["epoch"].unique()))
        means = g["value"].mean().loc[epochs].values
        label = labels[method]
        if style == "markers":
            ax.plot(epochs, means, marker="o", ms=4, lw=1.0, linestyle="-", color=color, label=label)
            ax.set_xticks(epochs)
            continue
        # A series of one point in a figure of many would be an invisible line: give it a marker.
        ax.plot(epochs, means, marker="o" if len(epochs) == 1 else "None", ms=4, lw=1.2, linestyle="-", color=color,
                label=label)
        if kind == "metric":
            lo, hi = zip(*(_ci(list(g.get_group(e)["episodes"])) for e in epochs))
        else:
            lo, hi = g["value"].min().loc[epochs].values, g["value"].max().loc[epochs].values
        ax.fill_between(epochs, lo, hi, color=color, alpha=0.15, lw=0)


def _png(fig) -> bytes:
    plt = _pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def learning_curves_png(grid: Grid, frame: pd.DataFrame, profile: str, kind: str = "metric") -> bytes | None:
    """The figure as PNG bytes (``kind`` "metric" or "loss"); None when the grid has nothing to draw."""
    out = learning_curves_figure(grid, frame, profile, kind)
    return None if out is None else _png(out[0])


def learning_curve_paths(grid: Grid, out_dir: str | Path) -> tuple[Path, Path]:
    """Where ``write_learning_curves`` writes a grid's metric and loss figures in ``out_dir``."""
    return Path(out_dir) / f"{grid.name}.png", Path(out_dir) / f"{grid.name}_loss.png"


def write_learning_curves(grid: Grid, results_dir: str | Path = "results", profile: str = "tiny",
                          frame: pd.DataFrame | None = None, out_dir: str | Path | None = None) -> Path | None:
    """Write ``<grid>.png`` (metric) and ``<grid>_loss.png`` atomically into ``out_dir`` (default
    ``results/tables/<profile>/``); returns the metric figure's path, None (nothing written) without records."""
    frame = records_frame(results_dir, profile, grid) if frame is None else frame
    png = learning_curves_png(grid, frame, profile)
    if png is None:
        return None
    path, loss_path = learning_curve_paths(grid, out_dir or output_dir(results_dir, profile))
    write_bytes(path, png)
    loss_png = learning_curves_png(grid, frame, profile, kind="loss")
    if loss_png is not None:
        write_bytes(loss_path, loss_png)
    return path


# --- bar charts of a table's cells --------------------------------------------------------------------------
def bars_figure(table: Table):
    """One panel per task: a bar per method (mean over seeds) with its 95% CI; None without any cell."""
    cells = table.cells[~table.cells["column"].str.startswith("mean:")]
    if table.grid.kind != "score" or cells["mean"].notna().sum() == 0:
        return None
    plt = _pyplot()
    colors = plt.get_cmap("tab10")
    grid = table.grid
    fig, axes = _panels(plt, len(grid.tasks), below=0.85)
    for ax, col in zip(axes, [c for c in table.columns if not c.is_mean]):
        ax.set_title(f"{col.group}: {col.label}", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.set_ylabel(table.metrics.get(col.key, ""), fontsize=8)
        top = 1.0
        for x, row in enumerate(grid.rows):
            c = table.cell(row.method, col.key)
            if math.isnan(c["mean"]):
                ax.text(x, 0, "\u2013", ha="center", va="bottom", fontsize=8)
                continue
            lo, hi = c["ci_low"], c["ci_high"]
            yerr = None if math.isnan(lo) else [[max(c["mean"] - lo, 0.0)], [max(hi - c["mean"], 0.0)]]
            ax.bar([x], [c["mean"]], yerr=yerr, color=colors(x % 10), capsize=3, width=0.7,
                   error_kw={"lw": 1})
            top = max(top, hi if not math.isnan(hi) else c["mean"])
        ax.set_ylim(0, top * 1.12)
        ax.set_xticks(range(len(grid.rows)))
        ax.set_xticklabels([r.label for r in grid.rows], rotation=60, ha="right", fontsize=6)
    fig.suptitle(f"{grid.title}, profile {table.profile}: mean over seeds of each run's best "
                 "evaluation; error bar = 95% CI (seeds, then episodes); \u2013 = no record", fontsize=9)
    return fig


def write_bars(table: Table, path: str | Path) -> Path | None:
    fig = bars_figure(table)
    if fig is None:
        return None
    write_bytes(path, _png(fig))
    return Path(path)
