"""Learning-curve figures read right with one evaluation per run, a few, or many (the axis and marker
choice, not pixels), and the bar charts carry one bar and one CI per cell."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg", force=True)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402

from bench import figures, table_model  # noqa: E402
from bench.grids import GRIDS  # noqa: E402
from bench.records import record_path, write_record  # noqa: E402

GRID = GRIDS.get("table2")  # pen, relocate


def record(task: str, method: str, seed: int, epochs: list[int], losses: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    evals = []
    for e in epochs:
        eps = [float(x) for x in rng.choice([0.0, 100.0], size=5)]
        evals.append({"epoch": e, "mean": float(np.mean(eps)),
                      "episodes": [{"seed": 100_000 + i, "metric": m} for i, m in enumerate(eps)]})
    return {"schema": 1, "status": "ok", "task": task, "suite": "adroit", "method": method, "seed": seed,
            "profile": "tiny", "metric": {"name": "success rate (%)", "rule": "synthetic"},
            "protocol": {"demos": 2, "epochs": max(epochs), "eval_every": 1, "eval_episodes": 5, "metric_rule": "s",
                         "camera": "c", "image_size": 64, "history": 3},
            "evaluations": evals, "versions": {}, "git_commit": "synthetic",
            "best": max(e["mean"] for e in evals), "train": {"loss": [1.0 / (i + 1) for i in range(losses)]}}


def frame(n_evals: int, losses: int = 0) -> pd.DataFrame:
    epochs = list(range(10, 10 * n_evals + 1, 10))
    recs = [record(t, m, s, epochs, losses) for t in ("pen", "relocate") for m in ("scr", "orca") for s in range(3)]
    return pd.DataFrame([dict(task=r["task"], method=r["method"], seed=r["seed"], status="ok", record=r) for r in recs])


def _axes(fig):
    return [ax for ax in fig.axes if ax.get_visible() and ax.axison]


def _joined(ax) -> list:
    """Lines that join two or more points."""
    return [ln for ln in ax.get_lines() if ln.get_linestyle() not in ("None", "none", "") and len(ln.get_xdata()) > 1]


def test_style_thresholds():
    assert [figures.curve_style(n) for n in (1, 2, figures.FEW_POINTS, figures.FEW_POINTS + 1, 50)] == \
        ["points", "markers", "markers", "bands", "bands"]


def test_one_evaluation_per_run_is_a_point_plot_with_a_note():
    fig, style = figures.learning_curves_figure(GRID, frame(1), "tiny")
    assert style == "points"
    pen = _axes(fig)[0]
    assert [t.get_text() for t in pen.get_xticklabels()] == ["SCR", "ORCA (Ours)"]  # methods on x, not epochs
    assert pen.get_xlabel() == "" and not _joined(pen)  # no epoch axis, nothing drawn as a curve
    assert any(ln.get_marker() == "D" for ln in pen.get_lines())  # the mean with its CI
    assert any("evaluated once (epoch 10)" in t.get_text() for t in fig.texts)
    plt.close(fig)


def test_a_few_evaluations_are_markers_joined_by_lines():
    fig, style = figures.learning_curves_figure(GRID, frame(3), "tiny")
    assert style == "markers"
    pen = _axes(fig)[0]
    lines = _joined(pen)
    assert len(lines) == 2 and all(ln.get_marker() == "o" for ln in lines)
    assert list(lines[0].get_xdata()) == [10, 20, 30] and list(pen.get_xticks()) == [10, 20, 30]
    assert pen.get_xlabel() == "epoch"
    assert not [c for c in pen.collections if isinstance(c, PolyCollection)]  # no band between a few points
    plt.close(fig)


def test_many_evaluations_are_lines_with_ci_bands():
    fig, style = figures.learning_curves_figure(GRID, frame(8), "tiny")
    assert style == "bands"
    pen = _axes(fig)[0]
    lines = _joined(pen)
    assert len(lines) == 2 and all(ln.get_marker() in ("None", "none", "") for ln in lines)
    bands = [c for c in pen.collections if isinstance(c, PolyCollection)]
    assert len(bands) == 2
    assert "95% CI" in fig._suptitle.get_text()
    # The band is the CI of the mean: it holds the line at every epoch.
    verts = bands[0].get_paths()[0].vertices
    y = lines[0].get_ydata()
    assert verts[:, 1].min() <= y.min() and verts[:, 1].max() >= y.max()
    plt.close(fig)


def test_a_lone_point_among_many_stays_visible():
    df = frame(8)
    df = df[~((df["method"] == "orca") & (df["task"] == "pen"))]
    lone = record("pen", "orca", 0, [80])
    df = pd.concat([df, pd.DataFrame([dict(task="pen", method="orca", seed=0, status="ok", record=lone)])])
    fig, style = figures.learning_curves_figure(GRID, df, "tiny")
    assert style == "bands"
    orca = [ln for ln in _axes(fig)[0].get_lines() if len(ln.get_xdata()) == 1]
    assert len(orca) == 1 and orca[0].get_marker() == "o"
    plt.close(fig)


def test_loss_curves_follow_the_same_rule():
    fig, style = figures.learning_curves_figure(GRID, frame(1, losses=1), "tiny", kind="loss")
    assert style == "points"
    plt.close(fig)
    fig, style = figures.learning_curves_figure(GRID, frame(1, losses=10), "tiny", kind="loss")
    assert style == "bands" and _axes(fig)[0].get_yscale() == "log"
    assert "min..max over seeds" in fig._suptitle.get_text()
    plt.close(fig)
    assert figures.learning_curves_figure(GRID, frame(1, losses=0), "tiny", kind="loss") is None


def test_bar_chart_one_bar_and_ci_per_cell(tmp_path):
    for r in frame(2)["record"]:
        if not (r["method"] == "orca" and r["task"] == "relocate"):
            write_record(record_path(tmp_path, "tiny", "adroit", r["task"], r["method"], r["seed"]), r)
    t = table_model.build_table(GRID, tmp_path, "tiny", n_boot=100)
    fig = figures.bars_figure(t)
    pen, rel = _axes(fig)[:2]
    heights = [p.get_height() for p in pen.patches]
    assert heights == pytest.approx([t.cell("scr", "pen")["mean"], t.cell("orca", "pen")["mean"]])
    assert len(rel.patches) == 1 and any(x.get_text() == "\u2013" for x in rel.texts)  # missing cell: a dash
    assert pen.get_ylabel() == "success rate (%)"
    plt.close(fig)
    path = figures.write_bars(t, tmp_path / "bars.png")
    assert path.read_bytes()[:4] == b"\x89PNG"
