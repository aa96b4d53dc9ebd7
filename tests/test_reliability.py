"""Fault injection on the real runner: one run identity end to end, storage that heals (truncated cache
entries, corrupt or foreign resume points, a failed redo), bad values found before any work, and a real
SIGKILL in the middle of a run."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import bench.train
from bench import sweep as sw
from bench.cli import main
from bench.grids import Grid, Group, Row
from bench.records import read_record
from bench.runkey import RunKey
from bench.runner import run_one

REPO = Path(__file__).resolve().parents[1]
# Two epochs, one evaluation of one short episode, one demo, no pixels: a real run in ~2 s.
FAST = {"profile.epochs": 2, "profile.eval_every": 1, "profile.eval_episodes": {"dmc": 1},
        "profile.demos": {"dmc": 1}, "profile.eval_horizon": {"dmc": 20}, "profile.steps_per_epoch": 2}
TASK = "walker-stand"  # a DMC score is never 0 by chance, so equal numbers mean the same run
GRID = Grid(name="test-reliability", paper_table="-", paper_label="-", caption="reliability grid",
            rows=(Row("state-oracle", "State"),),
            groups=(Group("dmc", "DMC", (TASK,), ("Stand",)),))


@pytest.fixture
def cache(tmp_path, monkeypatch):
    root = tmp_path / "cache"
    monkeypatch.setenv("ORCA_CACHE", str(root))
    return root


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}


# --- one run identity -----------------------------------------------------------------------------------
def test_real_runner_sweep_with_set_skips_the_second_time_and_the_table_shows_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in sys.path if p))  # for the spawned worker
    first = sw.sweep([GRID], "local", seeds=(0, 1), jobs=1, results_dir=tmp_path, overrides=FAST, log=lambda _: None)
    assert first.ok and [o.status for o in first.outcomes] == ["done", "done"], first.format()
    key = RunKey.resolve(TASK, "state-oracle", 0, "tiny", FAST, tmp_path)
    assert key.label.startswith("tiny-") and key.record.exists() and key.checkpoint.exists()
    assert read_record(key.record)["profile"] == key.label

    lines: list[str] = []
    dry = sw.sweep([GRID], "local", seeds=(0, 1), results_dir=tmp_path, overrides=FAST, log=lines.append, dry_run=True)
    assert f"(profile {key.label}, seeds 0,1): 0 would run, 2 skipped" in dry.format()
    assert lines == [f"skip {TASK}/state-oracle/seed0 (ok record exists)",
                     f"skip {TASK}/state-oracle/seed1 (ok record exists)"]
    second = sw.sweep([GRID], "local", seeds=(0, 1), jobs=1, results_dir=tmp_path, overrides=FAST, log=lambda _: None)
    assert [o.status for o in second.outcomes] == ["skipped", "skipped"]
    # The same settings written differently (a string, a value equal to the default) are the same run.
    same = sw.plan([GRID], "tiny", (0,), tmp_path, overrides={**FAST, "profile.epochs": "2", "profile.lr": 1e-3})
    assert not same.runs and len(same.skipped) == 1

    from bench.tables import build_table

    table = build_table(GRID, tmp_path, key.label)
    assert table.n_records == 2
    assert main(["table", "table1", "--profile", key.label, "--results-dir", str(tmp_path), "--quiet"]) == 0
    assert main(["table", "table1", "--profile", "tiny-00000000", "--results-dir", str(tmp_path)]) == 2
    assert "unknown profile 'tiny-00000000'" in capsys.readouterr().err

    # bench eval finds the checkpoint through the record's run key and reproduces its last evaluation.
    capsys.readouterr()
    assert main(["eval", "--run", str(key.record)]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    last = read_record(key.record)["evaluations"][-1]
    assert out["profile"] == key.label and out["mean"] == last["mean"] > 0
    # A copy of the record under the profile's own label is not that run's: refused, not evaluated.
    stray = RunKey(key.results_dir, "tiny", key.suite, key.task, key.method, key.seed).record
    stray.parent.mkdir(parents=True)
    stray.write_text(key.record.read_text())
    assert main(["eval", "--run", str(stray)]) == 2
    assert "is not where its run's record goes" in capsys.readouterr().err


# --- self-healing storage -------------------------------------------------------------------------------
def test_a_truncated_feature_cache_entry_is_set_aside_and_recomputed(tmp_path, cache, capsys):
    first = run_one(TASK, "state-oracle", 0, "tiny", FAST, tmp_path)
    assert first["status"] == "ok"
    entries = list((cache / "features").glob("*.pt"))
    assert len(entries) == 1
    entry = entries[0]
    whole = entry.stat().st_size
    entry.write_bytes(entry.read_bytes()[: whole // 2])  # a truncated copy, a full disk
    capsys.readouterr()
    again = run_one(TASK, "state-oracle", 0, "tiny", FAST, tmp_path / "again")
    assert again["status"] == "ok", again.get("error")
    assert again["timings"]["feature_cache_healed"] == 1 and again["timings"]["feature_cache_misses"] == 1
    assert again["evaluations"] == first["evaluations"]
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(err) == 1 and str(entry) in err[0] and "unreadable cache entry" in err[0]
    aside = list((cache / "features").glob("*.pt.corrupt-*"))
    assert len(aside) == 1 and aside[0].stat().st_size == whole // 2  # kept as it was, for inspection
    assert entry.stat().st_size == whole  # recomputed in full


def test_an_unreadable_record_is_set_aside_and_the_run_redone(tmp_path, cache, capsys):
    good = run_one(TASK, "state-oracle", 0, "tiny", FAST, tmp_path)
    path = Path(good["_path"])
    path.write_text(path.read_text()[:200])
    capsys.readouterr()
    again = run_one(TASK, "state-oracle", 0, "tiny", FAST, tmp_path)
    assert again["status"] == "ok" and not again.get("_skipped") and again["best"] == good["best"]
    assert "unreadable record" in capsys.readouterr().err
    assert [p.stat().st_size for p in path.parent.glob("seed0.json.corrupt-*")] == [200]


def _killed_at_epoch(monkeypatch, epoch: int):
    real = bench.train.train_epoch

    def killed(agent, data, opt, bs, seed, e, steps=0):
        if e == epoch:
            raise KeyboardInterrupt
        return real(agent, data, opt, bs, seed, e, steps)

    monkeypatch.setattr(bench.train, "train_epoch", killed)
    return real


@pytest.mark.parametrize("damage,reason", [("truncate", "corrupt"), ("other-config", "stale"), ("optimizer", "stale"),
                                           ("reordered", "stale")])
def test_a_bad_resume_point_is_set_aside_and_the_run_starts_over(tmp_path, cache, monkeypatch, capsys, damage, reason):
    from bench.io import load_torch, save_torch

    settings = {**FAST, "profile.epochs": 3}
    reference = run_one(TASK, "state-oracle", 0, "tiny", settings, tmp_path / "reference")
    real = _killed_at_epoch(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        run_one(TASK, "state-oracle", 0, "tiny", settings, tmp_path)
    monkeypatch.setattr(bench.train, "train_epoch", real)
    partial = RunKey.resolve(TASK, "state-oracle", 0, "tiny", settings, tmp_path).partial
    assert partial.exists()
    if damage == "truncate":
        partial.write_bytes(partial.read_bytes()[:100])
    elif damage == "other-config":  # written under settings that differ (a profile default changed since)
        ck = load_torch(partial)
        ck["config"]["profile"]["lr"] = 0.5
        save_torch(partial, ck)
    elif damage == "optimizer":  # an optimizer of other parameter groups (code that changed them): no block
        ck = load_torch(partial)
        ck["optimizer"] = {"state": {}, "param_groups": []}
        save_torch(partial, ck)
    else:  # written by code that listed the same parameters in another order: the moments would be misplaced
        ck = load_torch(partial)
        assert len(ck["param_order"]) > 1
        ck["param_order"] = ck["param_order"][::-1]
        save_torch(partial, ck)
    capsys.readouterr()
    rec = run_one(TASK, "state-oracle", 0, "tiny", settings, tmp_path)
    assert rec["status"] == "ok" and "resumed_from_epoch" not in rec
    assert rec["evaluations"] == reference["evaluations"]
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(err) == 1 and str(partial) in err[0] and "starting from epoch 0" in err[0]
    assert len(list(partial.parent.glob(f"{partial.name}.{reason}-*"))) == 1 and not partial.exists()


def test_a_failed_force_redo_keeps_the_good_record_beside_it(tmp_path, cache, monkeypatch, capsys):
    good = run_one(TASK, "state-oracle", 0, "tiny", FAST, tmp_path)

    def crash(*a, **k):
        raise RuntimeError("simulated crash in the redo")

    monkeypatch.setattr(bench.train, "train_epoch", crash)
    redo = run_one(TASK, "state-oracle", 0, "tiny", FAST, tmp_path, force=True)
    assert redo["status"] == "failed"
    path = Path(good["_path"])
    assert read_record(path)["status"] == "failed"
    kept = list(path.parent.glob("seed0.json.previous-ok-*"))
    assert len(kept) == 1 and json.loads(kept[0].read_text())["best"] == good["best"]
    assert "previous-ok" in capsys.readouterr().err
    from bench.records import profile_records

    assert [r["status"] for r in profile_records(tmp_path, good["profile"])] == ["failed"]  # not a second record


def test_a_real_sigkill_mid_run_resumes_to_the_same_record(tmp_path, cache):
    import random

    # Long enough evaluations (~0.3 s each) that the kill lands between two of them, at a random point.
    settings = {**FAST, "profile.epochs": 8, "profile.eval_horizon": {"dmc": 300}}
    sets = [a for k, v in settings.items() for a in ("--set", f"{k}={json.dumps(v) if isinstance(v, dict) else v}")]
    cmd = [sys.executable, "-m", "bench.cli", "run", "--task", TASK, "--method", "state-oracle", "--seeds", "0",
           "--results-dir", str(tmp_path), "--quiet", *sets]
    key = RunKey.resolve(TASK, "state-oracle", 0, "tiny", settings, tmp_path)
    proc = subprocess.Popen(cmd, env=_env(), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while not key.partial.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    time.sleep(random.uniform(0.0, 0.3))
    assert proc.poll() is None, "the run ended before it could be killed: " + proc.stderr.read().decode()[-500:]
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not key.record.exists(), "a killed run leaves no record"
    resumed = run_one(TASK, "state-oracle", 0, "tiny", settings, tmp_path)
    assert resumed["status"] == "ok" and resumed.get("resumed_from_epoch", 0) >= 1
    fresh = run_one(TASK, "state-oracle", 0, "tiny", settings, tmp_path / "fresh")
    assert resumed["evaluations"] == fresh["evaluations"] and resumed["train"]["loss"] == fresh["train"]["loss"]
    assert not key.partial.exists()


# --- bad values and files are found before any work -----------------------------------------------------
@pytest.mark.parametrize("setting,expect", [
    ("profile.eval_every=0", "profile.eval_every"), ("profile.epochs=0", "profile.epochs"),
    ("profile.epochs=-1", "profile.epochs"), ("profile.batch_size=0", "profile.batch_size"),
    ('profile.demos={"metaworld": 0}', "profile.demos['metaworld']"),
    ('profile.eval_episodes={"metaworld": 0}', "profile.eval_episodes['metaworld']"),
    ("profile.history=0", "profile.history"), ("profile.lr=-0.001", "profile.lr"),
    ("profile.image_size=-64", "profile.image_size"), ('profile.demos={"metawrold": 2}', "unknown suite 'metawrold'"),
])
def test_bad_profile_values_fail_in_one_line_before_any_work(tmp_path, capsys, setting, expect):
    rc = main(["run", "--task", "drawer-open", "--method", "state-oracle", "--seeds", "0", "--results-dir",
               str(tmp_path), "--set", setting])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and expect in err[0] and err[1].startswith("  fix:") and len(err) == 2
    assert not list(tmp_path.rglob("*.json")), "nothing was run, not even a failed record"


def test_an_unwritable_results_dir_fails_before_the_run(tmp_path, cache, monkeypatch):
    from bench.errors import UserError
    import bench.runner

    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setattr(bench.runner, "execute", lambda *a, **k: pytest.fail("the run started"))
    with pytest.raises(UserError, match="--results-dir .* is not writable"):
        run_one(TASK, "state-oracle", 0, "tiny", FAST, blocker / "results")
    with pytest.raises(UserError, match="is not writable"):
        sw.sweep([GRID], "local", seeds=(0,), results_dir=blocker / "results", overrides=FAST, log=lambda _: None)


def test_a_run_whose_result_is_not_finite_is_a_failed_record(tmp_path, cache, monkeypatch):
    import math

    import bench.runner

    real = bench.runner.execute

    def nan_result(*a, **k):  # the real run, with its evaluation's mean turned NaN (a diverged policy)
        rec = real(*a, **k)
        rec["evaluations"][-1]["mean"] = rec["best"] = math.nan
        return rec

    monkeypatch.setattr(bench.runner, "execute", nan_result)
    rec = run_one(TASK, "state-oracle", 0, "tiny", FAST, tmp_path)
    assert rec["status"] == "failed" and "finite numeric 'best'" in rec["error"]["message"]
    assert read_record(rec["_path"])["status"] == "failed"


def test_unwritable_outputs_are_refused_before_any_work(tmp_path, capsys, monkeypatch):
    """Every command that writes a file or folder checks it first: exit 2 naming the flag, the work never starts."""
    import bench.attention
    import bench.fig3a
    import bench.perf
    import bench.probe
    import bench.report
    from bench.registry import RECIPES

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    never = lambda *a, **k: pytest.fail("the work started")  # noqa: E731
    for module, name in ((bench.probe, "run_probes"), (bench.perf, "run_perf"), (bench.attention, "run_figure"),
                         (bench.report, "build_report"), (bench.fig3a, "write_fig3a")):
        monkeypatch.setattr(module, name, never)
    monkeypatch.setattr(type(RECIPES.get("clip-small")), "run", never)
    cases = [
        (["pretrain", "clip-small", "--out", str(blocker)], "--out"),
        (["probe", "--rows", "vc1", "--task", "reacher-easy", "--out", str(blocker / "p")], "--out"),
        (["perf", "--sizes", "tiny", "--encoders", "cnn", "--json", str(blocker / "p.json")], "--json's folder"),
        (["attention", "--task", "relocate", "--method", "scr", "--out", str(blocker / "a.png")], "--out's folder"),
        (["report", "--out", str(blocker / "index.html")], "--out's folder"),
        (["report", "--out", str(tmp_path)], "is a folder, not a file"),
        (["figure", "fig3a", "--out", str(blocker / "f.png")], "--out's folder"),
        (["table", "table1", "--results-dir", str(tmp_path / "no-such-results")], "no results folder"),
        (["perf", "--sizes", "tiny", "--encoders", "cnn", "--json", str(tmp_path / "perfdir") + "/"],
         "is a folder, not a file"),
        (["figure", "fig3a", "--out", str(tmp_path / "f.csv")], "does not end in .png"),
        (["report", "--out", str(tmp_path / "r.txt")], "does not end in .html"),
        (["attention", "--task", "relocate", "--method", "scr", "--resolution", "0"], "bad --resolution 0"),
        (["sweep", "table1", "--launcher", "slurm", "--submitit-cluster", "local", "--slurm-folder",
          str(blocker / "slurm"), "--dry-run"], "--slurm-folder"),
    ]
    for argv, expect in cases:
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and expect in err and "Traceback" not in err, (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"], "nothing written"


def test_bad_numbers_and_settings_give_one_line_before_any_work(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("ORCA_DEMOS_DIR", str(tmp_path))
    cases = [(["demos", "--task", "reacher-easy", "--start-seed", "-5"], "bad --start-seed -5"),
             (["demos", "--verify", "--task", "pen", "--episodes", "0"], "bad --episodes 0"),
             (["demos", "--task", "pen", "--workers", "0"], "bad --workers 0"),
             (["demos", "--task", "pen", "--action-noise", "-1"], "is not a noise scale"),
             (["probe", "--seeds=-1"], "bad --seeds '-1'"),
             (["probe", "--seeds", "0,0"], "bad --seeds '0,0'"),
             (["probe", "--seeds", str(2**64 - 1)], "a seed is outside 0..2147483647"),
             (["demos", "--task", "reacher-easy", "--start-seed", str(2**32)], f"--start-seed={2**32} is not a seed"),
             (["run", "--task", "pen", "--method", "state-oracle", "--set", f"profile.eval_seed={2**32}"],
              "eval_seed"),
             (["run", "--task", "pen", "--method", "scr", "--set", f"encoder.noise_seed={2**64}"], "noise_seed=1844"),
             (["run", "--task", "pen", "--method", "tadp", "--set", "condition.inversion_seed=-1"],
              "inversion_seed=-1"),
             (["sweep", "table2", "--launcher", "ray", "--ray-cpus-per-run", "-1"], "bad --ray-cpus-per-run -1"),
             (["sweep", "table2", "--ray-timeout", "-5"], "bad --ray-timeout -5"),
             (["sweep", "table2", "--tasks", ""], "--tasks '' names no task"),
             (["run", "--task", "pen", "--method", "state-oracle", "--results-dir", ""], "--results-dir is empty"),
             (["figure", "fig3a", "--profile", "nonsense"], "unknown profile 'nonsense'"),
             (["perf", "--batch", "0"], "bad --batch 0"), (["perf", "--repeats", "0"], "bad --repeats 0"),
             (["perf", "--image-size", "-1"], "bad --image-size -1"),
             (["perf", "--device", "nonsense"], "unknown device 'nonsense'"),
             (["perf", "--encoders", "state"], "reads the true state, not frames"),
             (["run", "--task", "pen", "--method", "vc1", "--set", "encoder.weights=/x"],
              "encoder.weights is not read by profile 'tiny'"),
             (["perf", "--encoders", "vc1,sd15"], "needs a condition's context"),
             (["perf", "--encoders", ","], "--encoders ',' names no encoder"),
             (["perf", "--sizes", ","], "--sizes ',' names no size"),
             (["pretrain", "sd15-small", "--out", str(tmp_path / "weights")], "sd15-small needs clip-small's weights"),
             (["pretrain", "corpus", "--out", str(tmp_path / "weights")], "--out does not apply to the corpus"),
             (["sweep", "table2", "--slurm-partition", "gpu"], "--slurm-partition is a slurm setting"),
             (["attention", "--run", "x.pt", "--seed", "3"], "--seed with --run"),
             (["run", "--task", "pen", "--method", "state-oracle", "--set", "profile.seeds="],
              "bad profile.seeds '': no seed given"),
             (["sweep", "table2", "--set", "profile.seeds=0,0"], "bad profile.seeds '0,0': a seed is named twice"),
             (["run", "--task", "pen", "--method", "state-oracle", "--video", "4"],
              "--video 4 but pen is evaluated on 3 episodes"),
             (["figure", "fig3a", "--tasks", ","], "--tasks ',' names no task"),
             (["demos", "--verify"], "no demonstrations to verify"),
             (["attention", "--task", "hammer", "--method", "orca", "--visual-tokens", "0"], "bad --visual-tokens '0'"),
             (["eval", "--run", "x.json", "--episodes", "1", "--video", "3"], "--video 3 with --episodes 1"),
             (["demos", "--verify", "--task", "reacher-easy"], "no demonstrations to verify for reacher-easy"),
             (["run", "--task", "pen", "--method", "scr", "--cond", "orca"], "--method scr with --cond/--encoder"),
             (["demos", "--verify", "--task", "pen"], "MUJOCO_GL='nonsense' is not a rendering backend"),
             (["run", "--task", "pen", "--method", "scr", "--results-dir", str(tmp_path)], "MUJOCO_GL='nonsense'")]
    for argv, expect in cases:
        if "MUJOCO_GL" in expect:
            monkeypatch.setenv("MUJOCO_GL", "nonsense")
        rc = main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and expect in err[0] and len(err) == 2, (argv, err)
    assert not list(tmp_path.iterdir()), "nothing generated"


def test_bad_environment_variables_are_refused_before_any_work(tmp_path, capsys, monkeypatch):
    results = tmp_path / "results"
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    argv = ["run", "--task", "reacher-easy", "--method", "state-oracle", "--seeds", "0", "--results-dir", str(results)]
    for var, value, expect in (("ORCA_PROGRESS_SECONDS", "abc", "is not a number of seconds"),
                               ("ORCA_PROGRESS_SECONDS", "-5", "is not a number of seconds"),
                               ("ORCA_CACHE", str(a_file), "is a file, not a folder"),
                               ("ORCA_CACHE", "", "ORCA_CACHE is set but empty"),
                               ("ORCA_DEMOS_DIR", " ", "ORCA_DEMOS_DIR is set but empty"),
                               ("ORCA_CACHE", str(a_file / "sub"), "cannot be created: "),
                               ("ORCA_DEMOS_DIR", "/proc/orca-demos", "no folder can be made in '/proc'")):
        with monkeypatch.context() as m:
            m.setenv(var, value)
            rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and expect in err and "Traceback" not in err, (var, value, err)
    assert not results.exists(), "nothing written"


@pytest.mark.parametrize("blocker", ["runs", "checkpoints", "runs/tiny", "checkpoints/tiny/dmc"])
def test_a_file_where_a_runs_folders_go_is_refused_before_any_work(tmp_path, capsys, blocker):
    results = tmp_path / "results"
    (results / blocker).parent.mkdir(parents=True, exist_ok=True)
    (results / blocker).write_text("x")
    before = sorted(results.rglob("*"))
    for argv in (["run", "--task", "reacher-easy", "--method", "state-oracle", "--seeds", "0"],
                 ["sweep", "table1", "--tasks", "reacher-easy", "--methods", "scr", "--seeds", "0"]):
        rc = main([*argv, "--results-dir", str(results)])
        err = capsys.readouterr().err
        assert rc == 2 and f"{str(results / blocker)!r} is a file where run" in err, err
    assert sorted(results.rglob("*")) == before, "nothing written"


def test_missing_or_too_few_demos_are_found_before_any_run(tmp_path, capsys, monkeypatch):
    results = tmp_path / "results"
    run = ["run", "--task", "reacher-easy", "--method", "state-oracle", "--seeds", "0,1", "--results-dir", str(results)]
    assert main([*run, "--set", 'profile.demos={"dmc": 50, "metaworld": 1, "adroit": 1, "libero": 1}']) == 2
    assert "50 were asked for" in capsys.readouterr().err
    monkeypatch.setenv("ORCA_DEMOS_DIR", str(tmp_path / "no-demos"))
    assert main(run) == 2
    assert "no demonstrations at" in capsys.readouterr().err
    rc = main(["sweep", "table1", "--tasks", "reacher-easy", "--methods", "scr", "--seeds", "0", "--results-dir", str(results)])
    err = capsys.readouterr().err
    assert rc == 2 and "no run of this sweep can start" in err and "no demonstrations at" in err, err
    assert not results.exists(), "no record, failed or ok, was written"


def test_attention_episode_out_of_range_is_refused_before_a_model_is_built(capsys, monkeypatch):
    import bench.build

    monkeypatch.setattr(bench.build, "build_encoder", lambda *a, **k: pytest.fail("a model was built"))
    rc = main(["attention", "--task", "relocate", "--method", "scr", "--episode", "99"])
    err = capsys.readouterr().err
    assert rc == 2 and "episode 99 of 2 demos" in err and "--episode 0..1" in err and "Traceback" not in err, err


def test_bad_files_and_flags_give_one_line(tmp_path, capsys, monkeypatch):
    cases = [
        (["run", "--task", "drawer-open", "--method", "state-oracle", "--config", str(tmp_path)], "is a folder"),
        (["eval", "--run", str(tmp_path / "nothing.json")], "no run at"),
        (["eval", "--run", str(tmp_path / "seed0.pt"), "--episodes", "-1"], "bad --episodes -1"),
    ]
    for flag in ("--video", "--eval-workers"):
        cases.append((["run", "--task", "drawer-open", "--method", "state-oracle", flag, "-1"], f"bad {flag} -1"))
    truncated = tmp_path / "seed0.pt"
    truncated.write_bytes(b"PK\x03\x04 not a whole checkpoint")
    cases.append((["eval", "--run", str(truncated)], f"cannot read checkpoint '{truncated}'"))
    record_dir = tmp_path / "results" / "runs" / "tiny" / "metaworld" / "hammer" / "scr"
    record_dir.mkdir(parents=True)
    (record_dir / "seed0.json").write_text('{"schema": 1, "sta')
    cases.append((["eval", "--run", str(record_dir / "seed0.json")], "cannot read record"))
    (record_dir / "seed1.json").write_text("[1]")
    cases.append((["eval", "--run", str(record_dir / "seed1.json")], "a record is a JSON object, not list"))
    for argv, expect in cases:
        rc = main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and expect in err[0] and len(err) == 2, (argv, err)


def test_demos_verify_reports_a_truncated_file_in_one_line(tmp_path, monkeypatch, capsys):
    import shutil

    from suites.demos import demo_path

    src = demo_path("drawer-open")
    assert src.exists(), "the committed demonstrations must be there"
    monkeypatch.setenv("ORCA_DEMOS_DIR", str(tmp_path))
    for suffix in (".npz", ".json"):
        shutil.copy(src.with_suffix(suffix), tmp_path / f"drawer-open{suffix}")
    data = (tmp_path / "drawer-open.npz").read_bytes()
    (tmp_path / "drawer-open.npz").write_bytes(data[: len(data) // 3])
    rc = main(["demos", "--verify", "--task", "drawer-open", "--episodes", "1"])
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert rc == 2 and "cannot read demonstrations" in err[0] and "drawer-open.npz" in err[0] and len(err) == 2
    assert "FAIL unreadable" in captured.out


def test_a_setting_added_since_a_record_is_current_only_at_its_default():
    """Adding a Profile field (default = the old behaviour) must not make every committed record stale;
    a record is still refused when the new setting is not at its default, or a setting it has is gone."""
    import dataclasses

    from bench.build import resolve_run
    from bench.runner import record_is_current

    cfg = resolve_run(TASK, "state-oracle", 0, "tiny")
    made_before = {"config": json.loads(json.dumps(cfg.to_dict(), default=str))}
    del made_before["config"]["profile"]["eval_batch"]  # as if eval_batch (default 5) did not exist yet
    assert record_is_current(made_before, cfg)
    changed = dataclasses.replace(cfg, profile=dataclasses.replace(cfg.profile, eval_batch=2))
    assert not record_is_current(made_before, changed)
    tiny_only = {"config": json.loads(json.dumps(cfg.to_dict(), default=str))}
    del tiny_only["config"]["profile"]["epochs"]  # tiny's 10 is not the field's default (100)
    assert not record_is_current(tiny_only, cfg)
    gone = {"config": json.loads(json.dumps(cfg.to_dict(), default=str))}
    gone["config"]["profile"]["a_removed_setting"] = 1
    assert not record_is_current(gone, cfg)


@pytest.mark.slow
def test_a_sigkilled_sweep_leaves_no_worker_behind_and_its_rerun_finishes_the_grid(tmp_path, cache):
    """SIGKILL the sweep's parent in the middle of its second run: the worker dies with it (no record
    appears afterwards), and the rerun skips the finished run, resumes the killed one and matches an
    uninterrupted sweep record for record."""
    settings = {**FAST, "profile.epochs": 8, "profile.eval_horizon": {"dmc": 300}}
    script = ("import sys; sys.path.insert(0, %r)\n"
              "from bench import sweep as sw\nfrom test_reliability import GRID\n"
              "sw.sweep([GRID], 'local', seeds=(0, 1, 2), jobs=1, results_dir=%r, overrides=%r, log=print)\n"
              % (str(REPO / "tests"), str(tmp_path), settings))
    proc = subprocess.Popen([sys.executable, "-c", script], env=_env(), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    keys = [RunKey.resolve(TASK, "state-oracle", s, "tiny", settings, tmp_path) for s in (0, 1, 2)]
    deadline = time.time() + 120
    while not keys[1].partial.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None and keys[0].record.exists() and not keys[1].record.exists()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(3)  # a worker left behind would finish seed 1 by now
    assert not keys[1].record.exists() and not keys[2].record.exists()
    rerun = sw.sweep([GRID], "local", seeds=(0, 1, 2), jobs=1, results_dir=tmp_path, overrides=settings,
                     log=lambda _: None)
    assert [o.status for o in rerun.outcomes] == ["skipped", "done", "done"]
    assert read_record(keys[1].record).get("resumed_from_epoch", 0) >= 1
    fresh = tmp_path / "fresh"
    sw.sweep([GRID], "local", seeds=(0, 1, 2), jobs=1, results_dir=fresh, overrides=settings, log=lambda _: None)
    for key in keys:
        a, b = read_record(key.record), read_record(RunKey.resolve(TASK, "state-oracle", key.seed, "tiny", settings,
                                                                    fresh).record)
        assert a["evaluations"] == b["evaluations"] and a["train"]["loss"] == b["train"]["loss"]


def test_a_diverged_training_is_a_failed_record_not_an_ok_one(tmp_path, capsys):
    """A non-finite training loss stops the run before its evaluations: the record says failed, and why."""
    from bench.records import read_record

    rc = main(["run", "--task", "reacher-easy", "--method", "state-oracle", "--seeds", "0", "--quiet",
               "--set", "profile.lr=1e30", "--set", "profile.epochs=2", "--set", "profile.eval_every=2",
               "--results-dir", str(tmp_path)])
    assert rc == 1 and "training diverged" in capsys.readouterr().err
    (path,) = tmp_path.glob("runs/*/dmc/reacher-easy/state-oracle/seed0.json")
    rec = read_record(path)
    assert rec["status"] == "failed" and rec["error"]["type"] == "FloatingPointError"
    assert "the training loss is nan at epoch 1" in rec["error"]["message"]


def test_table_refuses_a_blocked_output_before_writing_any_file(tmp_path, capsys):
    """A file where the tables folder goes, or a folder where one of a table's files goes: one error, exit 2,
    and no table half rendered (table1.md written, table1-vs-scr.md not)."""
    from bench.cli import main

    res = tmp_path / "results"
    res.mkdir()
    from bench.provenance import REPO_ROOT

    (res / "runs").symlink_to(REPO_ROOT / "results" / "runs")
    argv = ["table", "table1", "--profile", "small", "--results-dir", str(res), "--quiet"]
    (res / "tables").write_text("")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "is a file" in err and "Traceback" not in err
    (res / "tables").unlink()
    (res / "tables" / "small" / "table1-vs-scr.md").mkdir(parents=True)
    assert main(argv) == 2
    assert "is a folder" in capsys.readouterr().err
    assert [p.name for p in (res / "tables" / "small").iterdir()] == ["table1-vs-scr.md"]
    (res / "tables" / "small" / "table1-vs-scr.md").rmdir()
    assert main(argv) == 0  # unblocked, the same command renders
    assert (res / "tables" / "small" / "table1-vs-scr.md").is_file()


def test_a_demos_worker_ends_when_the_command_is_killed(tmp_path):
    """`bench demos --workers N` stopped by SIGTERM (timeout, a scheduler) leaves no planner running: its pool's
    initializer asks the kernel to end each worker with its parent."""
    import textwrap

    from bench.provenance import REPO_ROOT

    pid_file = tmp_path / "pid"
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent(f"""
        import multiprocessing as mp, os, signal, sys, time
        sys.path.insert(0, {str(REPO_ROOT)!r})
        from bench.commands.demos import _worker_init

        def child(path):
            _worker_init()
            with open(path + ".tmp", "w") as f:
                f.write(str(os.getpid()))
            os.rename(path + ".tmp", path)
            time.sleep(60)

        if __name__ == "__main__":
            mp.get_context("spawn").Process(target=child, args=({str(pid_file)!r},)).start()
            while not os.path.exists({str(pid_file)!r}):
                time.sleep(0.05)
            os.kill(os.getpid(), signal.SIGTERM)
    """))
    proc = subprocess.run([sys.executable, str(script)], timeout=120)
    assert proc.returncode == -signal.SIGTERM
    pid = int(pid_file.read_text())

    def alive() -> bool:
        try:
            return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"  # a zombie has ended
        except FileNotFoundError:
            return False

    deadline = time.time() + 20
    while alive() and time.time() < deadline:
        time.sleep(0.1)
    if alive():
        os.kill(pid, signal.SIGKILL)
        pytest.fail("the demos worker outlived its killed parent")
