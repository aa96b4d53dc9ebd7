"""Tables from synthetic records: values, bold, missing cells, suite means, failures, LaTeX, the paper
comparison, the bootstrap CI, figures, the transcribed paper numbers and the ``bench table`` command."""
from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench import stats, table_compare, table_model, table_render
from bench.cli import main
from bench.grids import GRIDS, Grid, Group, Row
from bench.records import record_path, write_record
from bench.registry import METHODS

REPO = Path(__file__).resolve().parent.parent
PAPER = REPO / "results" / "paper"
#: The paper's LaTeX source, beside the repository on the project's machines (absent on CI).
PAPER_SOURCE_DIR = REPO.parent / "shared" / "paper"
SUITE = {"pen": "adroit", "relocate": "adroit", "walker-stand": "dmc", "assembly": "metaworld"}


def make_record(task: str, method: str, seed: int, evals: list[tuple[int, list[float]]] | None = None,
                status: str = "ok", profile: str = "tiny", suite: str | None = None, **extra) -> dict:
    """A record that passes ``bench.records.validate``: per-episode metrics for every evaluation."""
    rec = {
        "schema": 1, "status": status, "task": task, "suite": suite or SUITE[task], "method": method, "seed": seed,
        "profile": profile, "metric": {"name": "success rate (%)", "rule": "synthetic"},
        "protocol": {"demos": 2, "epochs": 20, "eval_every": 10, "eval_episodes": 5, "metric_rule": "synthetic",
                     "camera": "c", "image_size": 64, "history": 3},
        "evaluations": [], "versions": {}, "git_commit": "synthetic", "best": None,
    }
    if status == "ok":
        for epoch, eps in evals:
            rec["evaluations"].append({"epoch": epoch, "mean": float(np.mean(eps)),
                                       "episodes": [{"seed": 100_000 + i, "metric": float(m)} for i, m in enumerate(eps)]})
        rec["best"] = max(e["mean"] for e in rec["evaluations"])
    else:
        rec["error"] = {"type": "RuntimeError", "message": "simulator exploded", "traceback": ""}
    rec.update(extra)
    return rec


def put(root: Path, task: str, method: str, seed: int, best_episodes: list[float], **kw) -> dict:
    """An ok record whose best evaluation (epoch 20) has ``best_episodes``; epoch 10 is worse."""
    worse = [min(best_episodes)] * len(best_episodes)
    if np.mean(worse) == np.mean(best_episodes):
        worse = [max(x - 1, 0) for x in worse]  # metrics stay in [0, 100]; an all-0 best ties its worse
    rec = make_record(task, method, seed, [(10, worse), (20, best_episodes)], **kw)
    write_record(record_path(root, rec["profile"], rec["suite"], task, method, seed), rec)
    return rec


# Seeds' best means: scr pen 80, 88, 84 -> 84.0 +- 4.0;  orca pen 84, 88, 88 -> 86.7 +- 2.3;
# scr relocate 20, 40, 30 -> 30.0 +- 10.0;  orca relocate missing; coop pen one seed (n=1).
SCR_PEN = [[80, 80, 80, 80, 80], [100, 100, 80, 80, 80], [100, 80, 80, 80, 80]]
ORCA_PEN = [[100, 80, 80, 80, 80], [100, 100, 80, 80, 80], [100, 100, 80, 80, 80]]
SCR_REL = [[20, 20, 20, 20, 20], [40, 40, 40, 40, 40], [40, 40, 20, 20, 30]]


@pytest.fixture
def results(tmp_path):
    for seed, eps in enumerate(SCR_PEN):
        put(tmp_path, "pen", "scr", seed, eps)
    for seed, eps in enumerate(ORCA_PEN):
        put(tmp_path, "pen", "orca", seed, eps)
    for seed, eps in enumerate(SCR_REL):
        put(tmp_path, "relocate", "scr", seed, eps)
    put(tmp_path, "pen", "coop", 0, [60, 60, 60, 60, 60])
    failed = make_record("relocate", "orca", 0, status="failed")
    write_record(record_path(tmp_path, "tiny", "adroit", "relocate", "orca", 0), failed)
    # Other profiles and other grids' records must not leak in.
    put(tmp_path, "pen", "scr", 7, [0, 0, 0, 0, 0], profile="paper")
    put(tmp_path, "walker-stand", "scr", 0, [50, 50, 50, 50, 50])
    return tmp_path


def test_cell_values_bold_missing_and_suite_means(results):
    t = table_model.build_table(GRIDS.get("table2"), results, "tiny", n_boot=300)
    scr, orca = t.cell("scr", "pen"), t.cell("orca", "pen")
    assert (round(scr["mean"], 6), round(scr["std"], 6), scr["n"]) == (84.0, 4.0, 3)
    assert round(orca["mean"], 1) == 86.7 and round(orca["std"], 1) == 2.3
    assert orca["bold"] and not scr["bold"]
    assert not t.cell("scr", "relocate")["bold"]  # the column's only value: nothing to be best against
    assert math.isnan(t.cell("orca", "relocate")["mean"])  # failed only: missing, never filled
    assert t.cell("orca", "relocate")["failed"] == 1
    assert t.cell("scr", "mean:adroit")["mean"] == pytest.approx((84.0 + 30.0) / 2)
    assert math.isnan(t.cell("orca", "mean:adroit")["mean"])  # a mean needs every task of the suite
    coop = t.cell("coop", "pen")
    assert coop["n"] == 1 and math.isnan(coop["std"])
    md = table_render.to_markdown(t)
    row = {line.split("|")[1].strip(): line for line in md.splitlines() if line.startswith("| ")}
    assert "84.0 ± 4.0" in row["SCR"] and "**86.7** ± 2.3" in row["ORCA (Ours)"]
    assert "57.0" in row["SCR"]  # suite mean
    assert "60.0 (n=1)" in row["CoOp"]
    assert row["CLIP"].count("\u2013") == 3  # pen, relocate, mean: no records
    assert "\u2013\u2020" in row["ORCA (Ours)"]
    assert "1 failed run(s)" in md and "relocate / orca / seed 0: RuntimeError: simulator exploded" in md
    assert "profile tiny, 1-3 seeds per cell" in md


def test_bold_needs_a_unique_best_at_the_shown_precision(tmp_path):
    put(tmp_path, "pen", "scr", 0, [100] * 5)
    put(tmp_path, "pen", "orca", 0, [100] * 5)
    put(tmp_path, "pen", "coop", 0, [20] * 5)
    put(tmp_path, "relocate", "scr", 0, [40] * 5)
    put(tmp_path, "relocate", "orca", 0, [40.04] * 5)  # 40.0 as printed: a tie
    put(tmp_path, "relocate", "coop", 0, [10] * 5)
    t = table_model.build_table(GRIDS.get("table2"), tmp_path, "tiny", n_boot=100)
    assert not t.cells["bold"].any()  # two ties: nothing is bold
    put(tmp_path, "relocate", "tadp", 0, [40.06] * 5)  # 40.1 as printed: unique
    t = table_model.build_table(GRIDS.get("table2"), tmp_path, "tiny", n_boot=100)
    assert t.cells.loc[t.cells["bold"], ["method", "column"]].values.tolist() == [["tadp", "relocate"]]
    assert "only when it is unique at the shown precision (ties: no bold)" in table_render.caption(t)


def test_bold_is_decided_on_the_printed_text_not_on_a_rounding_that_prints_otherwise(tmp_path):
    put(tmp_path, "pen", "scr", 0, [0.35] * 5)  # prints 0.3 (binary 0.35 is just under); pandas rounds it to 0.4
    put(tmp_path, "pen", "orca", 0, [0.3] * 5)
    t = table_model.build_table(GRIDS.get("table2"), tmp_path, "tiny", n_boot=10)
    assert table_model.fmt_num(0.35) == table_model.fmt_num(0.3) == "0.3"
    assert not t.cells.loc[t.cells["column"] == "pen", "bold"].any()


CLIP_RAN = {"method_spec": {"encoder": "clip", "backbone": "ViT-L/14"},
            "config": {"encoder": {"name": "clip", "arch": "ViT-L-14"}, "profile": {"model_size": "tiny"}}}


def test_backbone_column_footnotes_what_ran(tmp_path):
    put(tmp_path, "pen", "clip", 0, [40] * 5, **CLIP_RAN)
    put(tmp_path, "pen", "vc1", 0, [40] * 5, method_spec={"encoder": "vc1", "backbone": "ViT-L/16"})
    put(tmp_path, "pen", "scr", 0, [40] * 5, method_spec={"encoder": "sd15", "backbone": "SD 1.5"})
    t = table_model.build_table(GRIDS.get("table2"), tmp_path, "tiny", n_boot=10)
    md = table_render.to_markdown(t)
    row = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in md.splitlines() if line.startswith("| ")}
    assert row["CLIP"] == "ViT-L/16\u00b9"  # the paper's label, marked
    assert row["VC-1"] == "ViT-L/16" and row["SCR"] == "SD 1.5"  # what ran is what the paper prints
    assert row["TADP"] == "SD 1.5"  # no records: the paper's label, nothing to check it against
    assert ("- \u00b9 CLIP: the paper prints ViT-L/16; the runs used ViT-L/14 (encoder clip, arch ViT-L-14). "
            "The paper's label is kept for comparability. (At model size tiny: a small config") in md
    assert "ViT-L/16$^{1}$" in table_render.to_latex(t)
    # Weights pretrained here: what ran is the weights folder's small model, not the config's ViT-L-14.
    small = {**CLIP_RAN, "config": {"encoder": {"name": "clip", "arch": "ViT-L-14", "weights": "weights/clip-small"},
                                    "profile": {"model_size": "full"}}}
    put(tmp_path, "pen", "clip", 0, [40] * 5, profile="small", **small)
    md = table_render.to_markdown(table_model.build_table(GRIDS.get("table2"), tmp_path, "small", n_boot=10))
    assert "the runs used" not in md and "\u00b9" not in md and "small models pretrained here" in md


def _sized(size: str, weights: str = "") -> dict:
    return {"config": {"profile": {"model_size": size}, "encoder": {"name": "sd15", "weights": weights}}}


def test_paper_comparability_comes_from_the_records_not_the_profile_name(tmp_path):
    put(tmp_path, "pen", "scr", 0, [40] * 5, profile="paper", **_sized("tiny"))
    t = table_model.build_table(GRIDS.get("table2"), tmp_path, "paper", n_boot=10)
    assert not t.paper_comparable and "not the paper's numbers" in table_render.caption(t)
    put(tmp_path, "pen", "scr", 0, [40] * 5, profile="mine", **_sized("full"))
    t = table_model.build_table(GRIDS.get("table2"), tmp_path, "mine", n_boot=10)
    assert t.paper_comparable and "comparable in kind with the paper's" in table_render.caption(t)
    put(tmp_path, "pen", "scr", 1, [40] * 5, profile="mine", **_sized("full", "random"))
    t = table_model.build_table(GRIDS.get("table2"), tmp_path, "mine", n_boot=10)
    assert not t.paper_comparable and "1 run(s) with random weights" in table_render.caption(t)
    assert "1 run(s) with random weights" in table_compare.compare_markdown(t)
    # The small profile: full-size loaders, weights pretrained here (a repo-relative weights/ path), never
    # presented as comparable; ORCA's DINOv2 slot set by the profile counts too.
    put(tmp_path, "pen", "scr", 0, [40] * 5, profile="ours", **_sized("full", "weights/sd15-small"))
    t = table_model.build_table(GRIDS.get("table2"), tmp_path, "ours", n_boot=10)
    assert not t.paper_comparable and t.pretrained_here == 1
    assert "small models pretrained here" in table_render.caption(t) and "not the paper's numbers" in table_render.caption(t)
    orca = _sized("full")
    orca["config"]["condition"] = {"visual_encoder": "dinov2-base"}
    orca["config"]["profile"]["encoder_settings"] = {"dinov2-base": {"weights": "weights/dinov2-small"},
                                                     "clip": {"weights": "weights/clip-small"}}
    put(tmp_path, "pen", "scr", 0, [40] * 5, profile="ours2", **orca)
    assert table_model.build_table(GRIDS.get("table2"), tmp_path, "ours2", n_boot=10).pretrained_here == 1
    orca["config"]["condition"] = {}
    put(tmp_path, "pen", "scr", 0, [40] * 5, profile="ours3", **orca)  # settings of encoders it never built
    assert table_model.build_table(GRIDS.get("table2"), tmp_path, "ours3", n_boot=10).paper_comparable
    # Records without a config: the profile's model_size field decides.
    put(tmp_path, "pen", "scr", 0, [40] * 5)
    t = table_model.build_table(GRIDS.get("table2"), tmp_path, "tiny", n_boot=10)
    assert t.model_sizes == ("tiny",)
    assert "model size tiny: smaller models than the paper's" in table_render.to_markdown(t)


def test_paired_difference_against_scr(results):
    t = table_model.build_table(GRIDS.get("table2"), results, "tiny", n_boot=500)
    p = t.paired.set_index(["method", "column"])
    orca = p.loc[("orca", "pen")]
    assert orca["diff"] == pytest.approx(86.6667 - 84.0, abs=1e-3) and orca["pairs"] == 3
    assert orca["paired_episodes"] and orca["ci_low"] <= orca["diff"] <= orca["ci_high"]
    assert p.loc[("coop", "pen"), "pairs"] == 1  # only seed 0 pairs
    assert p.loc[("coop", "pen"), "diff"] == pytest.approx(60.0 - 80.0)
    assert p.loc[("orca", "relocate"), "pairs"] == 0  # failed only: nothing to pair
    md = table_render.paired_markdown(t)
    row = {line.split("|")[1].strip(): line for line in md.splitlines() if line.startswith("| ")}
    assert "SCR" not in row and "\u2013" in row["CLIP"]
    assert "| CoOp | \u221220.0 [\u221220.0, \u221220.0]\u2193 |" in row["CoOp"]  # constant: the CI is a point
    assert "each method minus SCR" in md and "not the paper's numbers" in md


def test_paired_bootstrap_pairs_episodes_by_start_seed():
    ref = make_record("pen", "scr", 0, [(10, [0, 100, 0, 100, 0, 100])])
    better = make_record("pen", "orca", 0, [(10, [10, 100, 10, 100, 10, 100])])
    d = stats.paired_difference([better], [ref], n_boot=300)
    # Per-episode differences are 10 or 0: every paired replicate lies in [0, 10].
    assert d["diff"] == pytest.approx(5.0) and d["paired_episodes"] and 0.0 <= d["ci_low"] < 5.0 < d["ci_high"] <= 10.0
    # The same numbers from other start states: episodes cannot pair, the interval widens past 0.
    for i, ep in enumerate(better["evaluations"][0]["episodes"]):
        ep["seed"] = 200_000 + i
    d = stats.paired_difference([better], [ref], n_boot=300)
    assert not d["paired_episodes"] and d["ci_low"] < -20 and d["ci_high"] > 30
    assert stats.paired_difference([better], [], n_boot=10)["pairs"] == 0


def test_paper_in_ci_only_for_narrow_cis_with_a_width(tmp_path):
    for seed in range(3):
        put(tmp_path, "pen", "scr", seed, [80, 84, 88, 84, 84])  # narrow, around the paper's 84.0
        put(tmp_path, "relocate", "scr", seed, [0, 100, 0, 100, 0])  # wide
        put(tmp_path, "pen", "orca", seed, [100] * 5)  # every outcome the same: the bootstrap's CI has no width
    t = table_model.build_table(GRIDS.get("table2"), tmp_path, "tiny", n_boot=300)
    df = table_compare.compare_frame(t).set_index(["method", "column"])
    narrow = df.loc[("scr", "pen")]
    assert narrow["paper_in_ci"] == True and 0 < narrow["ci_width"] < table_compare.MAX_CI_WIDTH  # noqa: E712
    wide = df.loc[("scr", "relocate")]
    assert wide["ci_too_wide"] and wide["paper_in_ci"] is None and wide["ci_width"] > table_compare.MAX_CI_WIDTH
    flat = df.loc[("orca", "pen")]
    assert flat["ci_zero_width"] and flat["paper_in_ci"] is None
    md = table_compare.compare_markdown(t)

    def answer(row):
        return md.split(row)[1].splitlines()[0].rsplit("|", 2)[1].strip()

    assert answer("| SCR | Adroit Relocate |") == "CI too wide" and answer("| SCR | Adroit Pen |") == "yes"
    assert answer("| ORCA (Ours) | Adroit Pen |") == "all outcomes equal"
    assert f"narrower than {table_compare.MAX_CI_WIDTH:g} points" in md and "not of zero width" in md
    assert "CI too wide" in table_compare.compare_latex(t) and "all outcomes equal" in table_compare.compare_latex(t)


def test_runs_with_overrides_are_noted(tmp_path):
    put(tmp_path, "pen", "scr", 0, [80] * 5, overrides={"profile.epochs": 2})
    put(tmp_path, "pen", "scr", 1, [80] * 5)
    md = table_render.to_markdown(table_model.build_table(GRIDS.get("table2"), tmp_path, "tiny", n_boot=10))
    assert "1 run(s) used settings beyond profile tiny: profile.epochs=2." in md


def test_csv_is_long_and_complete(results):
    t = table_model.build_table(GRIDS.get("table2"), results, "tiny", n_boot=300)
    df = pd.read_csv(__import__("io").StringIO(table_render.to_csv(t)))
    grid = GRIDS.get("table2")
    assert len(df) == len(grid.methods) * 3  # pen, relocate, mean
    r = df[(df.method == "scr") & (df.column == "pen")].iloc[0]
    assert r["mean"] == pytest.approx(84.0) and r["n"] == 3 and r["ci_low"] <= 84.0 <= r["ci_high"]
    assert set(df.columns) >= {"table", "profile", "method", "row_label", "column", "mean", "std", "n",
                               "failed", "ci_low", "ci_high", "bold"}


def test_std_is_sample_std_like_the_paper():
    mean, std = stats.mean_std([96, 100, 100])
    assert (round(mean, 1), round(std, 1)) == (98.7, 2.3)
    mean, std = stats.mean_std([72, 88, 96])
    assert (round(mean, 1), round(std, 1)) == (85.3, 12.2)


def test_best_evaluation_is_the_reported_one():
    rec = make_record("pen", "scr", 0, [(10, [0, 100]), (20, [100, 100]), (30, [100, 100])])
    assert stats.best_evaluation(rec)["epoch"] == 20  # earliest on ties
    assert list(stats.best_episodes(rec)) == [100, 100]


def test_bootstrap_ci_contains_the_mean_and_is_deterministic():
    rng = np.random.default_rng(3)
    groups = [rng.choice([0.0, 100.0], size=25, p=[p, 1 - p]) for p in (0.2, 0.4, 0.3)]
    mean = float(np.mean([g.mean() for g in groups]))
    lo, hi = stats.bootstrap_ci(groups)
    assert lo < mean < hi and 0.0 <= lo and hi <= 100.0
    assert (lo, hi) == stats.bootstrap_ci(groups)
    # More episodes per seed of the same rate: a narrower interval.
    wide = stats.bootstrap_ci([[0, 100]] * 3)
    narrow = stats.bootstrap_ci([[0, 100] * 50] * 3)
    assert (narrow[1] - narrow[0]) < (wide[1] - wide[0])
    assert stats.bootstrap_ci([[50.0] * 4] * 3) == (50.0, 50.0)
    assert all(math.isnan(x) for x in stats.bootstrap_ci([]))


def test_latex_has_the_papers_structure(results):
    t = table_model.build_table(GRIDS.get("table2"), results, "tiny", n_boot=100)
    tex = table_render.to_latex(t)
    assert "\\begin{tabular}{l|c|cc|c}" in tex
    assert "\\resizebox{\\linewidth}{!}{" in tex and "\\end{tabular}}" in tex
    assert tex.index("\\toprule") < tex.index("\\midrule\n    \\midrule") < tex.index("\\bottomrule")
    assert "\\multicolumn{2}{c|}{Adroit}" in tex
    assert "84.0 \\footnotesize{$\\pm$ 4.0}" in tex and "\\textbf{86.7} \\footnotesize{$\\pm$ 2.3}" in tex
    body = tex.split("\\midrule\n    \\midrule")[1].split("\\bottomrule")[0]
    rows = [line for line in body.splitlines() if line.strip().endswith("\\\\")]
    assert len(rows) == len(GRIDS.get("table2").rows)
    assert all(r.count("&") == 4 for r in rows)  # label, backbone, pen, relocate, mean
    assert body.count("\\midrule") == 1  # before ORCA, as in the paper
    assert table_render.tex_escape("50% a_b & #1") == "50\\% a\\_b \\& \\#1"


def _compile(tex_body: str, tmp_path: Path) -> subprocess.CompletedProcess:
    doc = ("\\documentclass{article}\n\\usepackage{booktabs}\n\\usepackage{graphicx}\n\\usepackage{amssymb}\n"
           "\\begin{document}\n" + tex_body + "\n\\end{document}\n")
    (tmp_path / "t.tex").write_text(doc)
    return subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", "t.tex"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.skipif(shutil.which("pdflatex") is None,
                    reason="pdflatex not installed (apt-get install texlive-latex-base texlive-latex-recommended)")
def test_latex_compiles_for_every_grid(results, tmp_path):
    put(results, "pen", "clip", 0, [40] * 5, **CLIP_RAN)  # a Backbone footnote mark in the LaTeX too
    body = []
    for grid in GRIDS:
        t = table_model.build_table(grid, results, "tiny", n_boot=50)
        compared = (PAPER / f"{grid.name}.csv").exists() or grid.kind == "efficiency"
        body += [table_render.to_latex(t), table_compare.compare_latex(t) if compared else "",
                 table_render.paired_latex(t) if table_model.has_paired(t) else "", "\\clearpage"]
    out = _compile("\n".join(body), tmp_path / "")
    assert out.returncode == 0, out.stdout[-3000:]
    assert (tmp_path / "t.pdf").stat().st_size > 1000


def test_compare_with_paper(results):
    t = table_model.build_table(GRIDS.get("table2"), results, "tiny", n_boot=300)
    df = table_compare.compare_frame(t)
    r = df[(df.method == "scr") & (df.column == "pen")].iloc[0]
    assert (r.paper_mean, r.paper_std) == (84.0, 4.0)  # the paper's Table 2, SCR, Pen
    assert r.measured_mean == pytest.approx(84.0) and r["diff"] == pytest.approx(0.0)
    assert r.paper_in_ci
    r = df[(df.method == "orca") & (df.column == "pen")].iloc[0]
    assert r["diff"] == pytest.approx(86.6667 - 86.7, abs=1e-3)
    r = df[(df.method == "clip") & (df.column == "mean:adroit")].iloc[0]
    assert r.paper_mean == 51.4 and math.isnan(r.measured_mean) and math.isnan(r["diff"])
    md = table_compare.compare_markdown(t)
    assert "| SCR | Adroit Pen | 84.0 ± 4.0 | 84.0 ± 4.0 | +0.0 |" in md


def test_compare_parameter_counts(tmp_path):
    train = {"learnable_params": {"policy": 5, "compression": 5, "condition": 10_600_000, "encoder": 0},
             "frozen_params": 469_500_000}
    for task in ("pen", "relocate"):
        put(tmp_path, task, "orca", 0, [80] * 5, train=train, timings={"ms_per_frame": 47.6})
    t3 = table_model.build_table(GRIDS.get("table3"), tmp_path, "tiny", n_boot=50)
    assert "| ORCA (Ours) | 10.6M |" in table_render.to_markdown(t3)
    df = table_compare.compare_frame(t3)
    r = df[(df.method == "orca") & (df.column == "learnable")].iloc[0]
    assert r.paper_mean == pytest.approx(10.6e6) and r.measured_mean == pytest.approx(10.6e6)
    eff = table_model.build_table(GRIDS.get("efficiency"), tmp_path, "tiny", n_boot=50)
    md = table_render.to_markdown(eff)
    assert "| Ours | 480.1M | 10.6M | 48ms |" in md and "| VC-1 | \u2013 | \u2013 | \u2013 |" in md


def test_a_grid_of_ones_own_renders_as_its_own_and_is_not_compared_with_the_paper(tmp_path, monkeypatch):
    """What README's Extending says: Table 1's rows plus one's own, in one file, with no paper_table."""
    from bench import cli
    from bench.errors import UserError
    from bench.table_compare import check_comparable

    t1 = GRIDS.get("table1")
    mine = Grid(name="mine", caption="Mine.", rows=(*t1.rows[:2], Row("scr", "SCR again", ("SD 1.5",))),
                groups=(Group("adroit", "Adroit", ("pen",), ("Pen",)),), info_columns=t1.info_columns)
    put(tmp_path, "pen", "scr", 0, [80] * 5)
    md = table_render.to_markdown(table_model.build_table(mine, tmp_path, "tiny", n_boot=10))
    assert md.startswith("**mine** (a table of its own, not in the paper). Mine. Measured by orca-bench")
    assert "mirrors the paper" not in md and mine.title == "mine (not in the paper)"
    with pytest.raises(UserError) as e:
        check_comparable(mine)
    assert "'mine' is not a table of the paper" in e.value.problem
    monkeypatch.setitem(GRIDS._entries, "mine", mine)
    assert cli.main(["table", "mine", "--compare", "paper", "--results-dir", str(tmp_path)]) == 2
    assert not (tmp_path / "tables").exists()  # refused before any table is written
    assert cli.main(["table", "mine", "--results-dir", str(tmp_path)]) == 0
    # `all` compares the paper's grids and leaves one's own uncompared rather than refusing them all
    assert cli.main(["table", "table2", "all", "--compare", "paper", "--results-dir", str(tmp_path), "--quiet"]) == 0
    assert (tmp_path / "tables" / "tiny" / "table2-vs-paper.md").exists()
    assert not (tmp_path / "tables" / "tiny" / "mine-vs-paper.md").exists()
    assert (tmp_path / "tables" / "tiny" / "mine.md").read_text().startswith("**mine** (a table of its own")


def test_a_table_with_no_records_names_the_override_labels_that_have_some(tmp_path, capsys):
    from bench import cli

    put(tmp_path, "pen", "scr", 0, [80] * 5, profile="tiny-1a2b3c4d")  # made with a result-changing --set
    assert cli.main(["table", "table2", "--results-dir", str(tmp_path), "--quiet"]) == 0
    assert ("note: no records of table2 under profile 'tiny'; runs made with result-changing --set settings are "
            "under their own labels: tiny-1a2b3c4d (e.g. `bench table table2 --profile tiny-1a2b3c4d`)"
            in capsys.readouterr().err)
    assert cli.main(["table", "table2", "--results-dir", str(tmp_path), "--profile", "tiny-1a2b3c4d", "--quiet"]) == 0
    assert "note:" not in capsys.readouterr().err


def test_unregistered_rows_are_named_never_filled(tmp_path):
    grid = Grid("ghost", "Ghosts.", rows=(Row("scr", "SCR"), Row("no-such-method", "Ghost")),
                groups=(Group("adroit", "Adroit", ("pen", "no-such-task"), ("Pen", "Nowhere")),),
                paper_table="Table Z", paper_label="tab:z")
    put(tmp_path, "pen", "scr", 0, [80] * 5)
    t = table_model.build_table(grid, tmp_path, "tiny", n_boot=10)
    md = table_render.to_markdown(t)
    assert "columns stay missing): no-such-task." in md and "rows stay missing): no-such-method." in md
    assert t.cell("scr", "pen")["mean"] == 80 and math.isnan(t.cell("scr", "no-such-task")["mean"])
    assert t.cells[t.cells["method"] == "no-such-method"]["mean"].isna().all()
    missing = [m for m in GRIDS.get("table3").methods if m not in METHODS]
    md3 = table_render.to_markdown(table_model.build_table(GRIDS.get("table3"), tmp_path, "tiny", n_boot=10))
    for m in missing:
        assert m in md3


def test_figure_png(results):
    from bench.figures import write_learning_curves

    path = write_learning_curves(GRIDS.get("table2"), results, "tiny")
    assert path == results / "tables" / "tiny" / "table2.png"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The synthetic records carry no per-epoch losses: no loss figure.
    assert not (results / "tables" / "tiny" / "table2_loss.png").exists()
    assert write_learning_curves(GRIDS.get("libero"), results, "tiny") is None  # nothing to draw


def test_loss_curves_come_from_every_epoch(tmp_path):
    from bench.figures import loss_frame, write_learning_curves
    from bench.table_model import records_frame

    grid = GRIDS.get("table2")
    for seed, scale in enumerate((1.0, 2.0)):
        rec = make_record("pen", "scr", seed, [(3, [50.0])], train={"loss": [scale * 0.5, scale * 0.25, scale * 0.1]})
        write_record(record_path(tmp_path, "tiny", "adroit", "pen", "scr", seed), rec)
    losses = loss_frame(records_frame(tmp_path, "tiny", grid))
    assert sorted(losses["epoch"].unique()) == [1, 2, 3]
    assert losses[losses["epoch"] == 2]["value"].tolist() == [0.25, 0.5]
    write_learning_curves(grid, tmp_path, "tiny")
    assert (tmp_path / "tables" / "tiny" / "table2_loss.png").read_bytes()[:4] == b"\x89PNG"


def test_cli_writes_every_format(results, capsys):
    rc = main(["table", "table2", "--results-dir", str(results), "--format", "all", "--compare", "paper"])
    assert rc == 0
    out_dir = results / "tables" / "tiny"
    for name in ("table2.md", "table2.tex", "table2.csv", "table2.png", "table2-vs-paper.md",
                 "table2-vs-paper.tex", "table2-vs-paper.csv", "table2-vs-scr.md", "table2-vs-scr.tex",
                 "table2-vs-scr.csv", "table2_bars.png"):
        assert (out_dir / name).stat().st_size > 0, name
    assert not list(out_dir.glob(".*.tmp*"))  # atomic writes leave no temporaries
    assert "84.0 ± 4.0" in capsys.readouterr().out


def test_cli_errors(results, capsys):
    assert main(["table", "tabel1", "--results-dir", str(results)]) == 2
    err = capsys.readouterr().err
    assert "unknown table 'tabel1'" in err and "did you mean 'table1'" in err
    assert main(["table", "table1", "--format", "pdf"]) == 2
    assert main(["table", "table1", "--compare", "arxiv"]) == 2


# --- grids and the paper's numbers ------------------------------------------------------------------------
def test_every_score_grid_has_paper_numbers_matching_its_rows_and_columns():
    for grid in GRIDS:
        if grid.kind != "score" or not grid.in_paper:  # a grid of one's own has no paper numbers
            continue
        df = pd.read_csv(PAPER / f"{grid.name}.csv")
        assert set(df["table"]) == {grid.name}
        assert list(dict.fromkeys(df["method"])) == list(grid.methods), grid.name
        cols = [c.key for c in table_model.columns(grid)]
        got = [f"mean:{s}" if t == "mean" else t for s, t in zip(df["suite"], df["task"])]
        assert got == cols * len(grid.methods), grid.name
        assert df["mean"].notna().all()


def test_paper_suite_means_match_their_cells():
    """A transcription check: each printed suite mean is the mean of the printed cells, within the
    rounding of the paper's unrounded values -- except one inconsistency printed in the paper itself."""
    known = {("table1", "tadp", "metaworld"): (93.1, 92.54)}
    for path in sorted(PAPER.glob("*.csv")):
        if path.name == "params.csv":
            continue
        df = pd.read_csv(path)
        for (method, suite), g in df.groupby(["method", "suite"], sort=False):
            printed = g[g.task == "mean"]["mean"]
            if printed.empty:
                continue
            cells = g[g.task != "mean"]["mean"].mean()
            key = (path.stem, method, suite)
            if key in known:
                assert (printed.iloc[0], round(cells, 2)) == known[key]
            else:
                assert abs(cells - printed.iloc[0]) <= 0.15, (key, cells, printed.iloc[0])


def test_paper_numbers_spot_checks():
    t1 = pd.read_csv(PAPER / "table1.csv").set_index(["method", "task"])
    assert tuple(t1.loc[("text-simple", "bin-picking"), ["mean", "std"]]) == (85.3, 2.3)  # printed "2,3"
    assert tuple(t1.loc[("orca", "cheetah-run"), ["mean", "std"]]) == (50.0, 8.4)
    assert t1.loc[("clip", "drawer-open"), "bold"] == 1
    t3 = pd.read_csv(PAPER / "table3.csv").set_index(["method", "task"])
    assert tuple(t3.loc[("scr-finetune", "relocate"), ["mean", "std"]]) == (1.3, 1.9)
    params = pd.read_csv(PAPER / "params.csv")
    assert set(params[params.table == "efficiency"]["method"]) == {"vc1", "scr", "orca"}
    assert params[(params.method == "orca") & (params.quantity == "total_params")]["value"].item() == 480.1


@pytest.mark.skipif(not PAPER_SOURCE_DIR.is_dir(),
                    reason=f"no paper folder at {PAPER_SOURCE_DIR} (../shared/paper beside the repository): "
                           "results/paper cannot be cross-checked against the paper's source here")
def test_transcription_matches_the_paper_source():
    sources = [p for p in sorted(PAPER_SOURCE_DIR.iterdir())
               if p.is_file() and "\\label{tab:combined_results}" in p.read_text(errors="replace")]
    assert len(sources) == 1, f"expected one LaTeX source with Table 1 in {PAPER_SOURCE_DIR}, found {sources}"
    out = subprocess.run([sys.executable, str(PAPER / "transcribe.py"), str(sources[0]), "--check"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr


#: The table modules from the bottom up: each may import only the ones before it.
LAYERS = ("paper", "table_model", "table_render", "table_compare", "figures", "tables")


def _bench_imports(path: Path) -> set[str]:
    """Every ``bench.<module>`` a file imports, at the top or inside a function."""
    import ast

    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[1] for a in node.names if a.name.startswith("bench.")}
        elif isinstance(node, ast.ImportFrom) and node.module == "bench":
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("bench."):
            found.add(node.module.split(".")[1])
    return found


def test_table_modules_import_only_downward():
    for i, name in enumerate(LAYERS):
        above = set(LAYERS[i:])
        wrong = _bench_imports(REPO / "bench" / f"{name}.py") & above
        assert not wrong, f"bench/{name}.py imports {sorted(wrong)}, which sit at or above it in {LAYERS}"
    # The model is data: it renders nothing and reads no paper number.
    assert not _bench_imports(REPO / "bench" / "table_model.py") & {"paper", "io", "figures"}


def test_grids_are_consistent():
    assert GRIDS.names()[:5] == ["table1", "table2", "table3", "table4", "table5"]
    t1 = GRIDS.get("table1")
    assert t1.methods == ("clip", "vc1", "scr", "text-simple", "text-caption", "coop", "tadp", "orca")
    assert len(t1.tasks) == 10 and [g.suite for g in t1.groups] == ["dmc", "metaworld"]
    assert GRIDS.get("table3").methods == ("vc1", "vc1-finetune", "vc1-roboadapter", "scr", "scr-finetune",
                                           "scr-lora", "orca")
    for grid in GRIDS:
        assert len(set(grid.methods)) == len(grid.methods), grid.name
        assert all(i < len(grid.rows) for i in grid.rules_before)
    with pytest.raises(ValueError):
        Grid("bad", "c", rows=(Row("x", "X", ("a",)),), groups=(Group("s", "S", ("t",), ("T",)),))


def test_metric_values_are_never_typed_into_tables():
    """Numbers in a rendered table come from records: an empty results folder renders only dashes."""
    t = table_model.build_table(GRIDS.get("table1"), Path("/nonexistent-results"), "tiny", n_boot=10)
    md = table_render.to_markdown(t)
    body = [line for line in md.splitlines() if line.startswith("| ") and "Methods" not in line]
    assert body and all(not re.search(r"\d+\.\d", line.split("|", 3)[3]) for line in body)
