"""Fig. 3(a) from given records: SCR vs the text conditions per task, bars and differences, PNG + CSV."""
import csv

import pytest

from bench.records import record_path, write_record

# (task, suite, method) -> the seeds' best scores
GIVEN = {
    ("reacher-easy", "dmc", "scr"): [10.0, 20.0, 30.0],
    ("reacher-easy", "dmc", "text-simple"): [40.0, 50.0, 60.0],
    ("reacher-easy", "dmc", "text-caption"): [0.0, 10.0, 20.0],
    ("cheetah-run", "dmc", "scr"): [5.0, 7.0, 9.0],
    ("cheetah-run", "dmc", "text-simple"): [1.0, 2.0, 3.0],
    ("button-press-topdown", "metaworld", "scr"): [0.0, 100.0, 100.0],
    ("button-press-topdown", "metaworld", "orca"): [100.0, 100.0, 100.0],  # not in the figure
}


def _record(task, suite, method, seed, best, status="ok"):
    rec = {"schema": 1, "status": status, "best": best if status == "ok" else None,
           "metric": {"name": "score", "rule": "test"}, "task": task, "suite": suite, "method": method, "seed": seed,
           "profile": "tiny", "protocol": {k: 1 for k in ("demos", "epochs", "eval_every", "eval_episodes",
                                                          "metric_rule", "camera", "image_size", "history")},
           "evaluations": [{"epoch": 1, "mean": best, "episodes": [{"seed": 0, "metric": best}]}] if status == "ok" else [],
           "versions": {}, "git_commit": "test"}
    if status == "failed":
        rec["error"] = {"type": "RuntimeError", "message": "boom"}
    return rec


@pytest.fixture()
def results(tmp_path):
    for (task, suite, method), bests in GIVEN.items():
        for seed, best in enumerate(bests):
            write_record(record_path(tmp_path, "tiny", suite, task, method, seed), _record(task, suite, method, seed, best))
    # a failed run never enters the figure
    write_record(record_path(tmp_path, "tiny", "dmc", "cheetah-run", "text-caption", 0),
                 _record("cheetah-run", "dmc", "text-caption", 0, None, status="failed"))
    return tmp_path


def test_frame_holds_means_stds_and_differences_to_scr(results):
    from bench.fig3a import fig3a_frame

    f = fig3a_frame(results, "tiny").set_index(["task", "method"])
    assert list(dict.fromkeys(t for t, _ in f.index)) == ["reacher-easy", "cheetah-run", "button-press-topdown"]
    assert f.loc[("reacher-easy", "scr"), "mean"] == pytest.approx(20.0)
    assert f.loc[("reacher-easy", "scr"), "std"] == pytest.approx(10.0)  # sample std over 3 seeds
    assert f.loc[("reacher-easy", "text-simple"), "diff"] == pytest.approx(30.0)
    assert f.loc[("reacher-easy", "text-caption"), "diff"] == pytest.approx(-10.0)
    assert f.loc[("cheetah-run", "text-simple"), "diff"] == pytest.approx(-5.0)
    assert ("cheetah-run", "text-caption") not in f.index  # only a failed record: left empty
    assert ("button-press-topdown", "orca") not in f.index
    assert f.loc[("button-press-topdown", "scr"), "values"] == [0.0, 100.0, 100.0]


def test_command_writes_the_png_and_its_numbers(results, capsys):
    from bench.cli import main

    assert main(["figure", "fig3a", "--results-dir", str(results)]) == 0
    png = results / "figures" / "tiny" / "fig3a.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image

    assert Image.open(png).size[0] > 400
    rows = list(csv.DictReader((png.with_suffix(".csv")).open()))
    got = {(r["task"], r["method"]): float(r["mean"]) for r in rows}
    assert got == {("reacher-easy", "scr"): 20.0, ("reacher-easy", "text-simple"): 50.0,
                   ("reacher-easy", "text-caption"): 10.0, ("cheetah-run", "scr"): 7.0,
                   ("cheetah-run", "text-simple"): 2.0, ("button-press-topdown", "scr"): 200.0 / 3}
    assert "3 tasks" in capsys.readouterr().out
    out = results / "only-reacher.png"
    assert main(["figure", "fig3a", "--results-dir", str(results), "--tasks", "reacher-easy", "--out", str(out)]) == 0
    assert {r["task"] for r in csv.DictReader(out.with_suffix(".csv").open())} == {"reacher-easy"}


def test_without_scr_records_the_command_says_what_to_run(tmp_path, capsys):
    from bench.cli import main

    write_record(record_path(tmp_path, "tiny", "dmc", "reacher-easy", "text-simple", 0),
                 _record("reacher-easy", "dmc", "text-simple", 0, 5.0))
    assert main(["figure", "fig3a", "--results-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "null condition" in err and "bench sweep table1 --methods scr,text-simple,text-caption" in err
    assert main(["figure", "fig9"]) == 2


def test_an_unreadable_record_is_named_and_skipped_as_tables_do(results, capsys):
    from bench.fig3a import fig3a_frame

    broken = record_path(results, "tiny", "dmc", "reacher-easy", "scr", 7)
    broken.write_text("{not json")
    f = fig3a_frame(results, "tiny").set_index(["task", "method"])
    assert f.loc[("reacher-easy", "scr"), "values"] == [10.0, 20.0, 30.0]
    err = capsys.readouterr().err
    assert "skipping an unreadable record" in err and str(broken) in err
