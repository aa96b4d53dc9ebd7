"""Sweeps with a stand-in run function: planning, skipping, failures, the summary, and the three launchers
(local process pool, submitit's local executor, a local Ray cluster) running for real."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest

from bench import sweep as sw
from bench.cli import main
from bench.grids import Grid, Group, Row
from bench.records import read_record, record_path, write_record
from bench.registry import TASKS
from bench.runkey import RunKey

# A tiny grid of registered MetaWorld tasks and methods, plus one method no module registers.  Not put in
# GRIDS (that would leak into other tests): sweeps take Grid objects as well as names.
GRID = Grid(
    name="test-sweep", paper_table="-", paper_label="-", caption="test grid",
    rows=(Row("scr", "SCR"), Row("state-oracle", "State"), Row("not-registered-method", "Ghost")),
    groups=(Group("metaworld", "MetaWorld", ("assembly", "hammer"), ("Assembly", "Hammer")),),
)
FAIL_ENV = "BENCH_TEST_SWEEP_FAIL"  # "task/method/seed" the stand-in records as failed (env: reaches workers)
RAISE_ENV = "BENCH_TEST_SWEEP_RAISE"  # "task/method/seed" for which the stand-in raises


def fake_run(task, method, seed, profile="tiny", overrides=None, results_dir="results", force=False):
    """Stand-in for bench.runner.run_one, for launcher mechanics (failures, raises, which process ran what):
    writes a schema-valid record (ok or failed) where the run key puts the run's record, and returns it.
    The real runner goes through the sweep in test_real_runner_sweep_with_set_skips_the_second_time."""
    key = f"{task}/{method}/{seed}"
    if key == os.environ.get(RAISE_ENV):
        raise RuntimeError("stand-in raised")
    suite = TASKS.get(task).suite
    run_key = RunKey.resolve(task, method, seed, profile, overrides, results_dir)
    path = run_key.record
    rec = {
        "schema": 1, "status": "ok", "task": task, "suite": suite, "method": method, "seed": seed,
        "profile": run_key.label,
        "metric": {"name": "success rate (%)", "rule": "stand-in"},
        "protocol": {"demos": 1, "epochs": 1, "eval_every": 1, "eval_episodes": 1, "metric_rule": "stand-in",
                     "camera": "c", "image_size": 8, "history": 1},
        "evaluations": [{"epoch": 1, "mean": 10.0 * seed, "episodes": [{"seed": 0, "metric": 10.0 * seed}]}],
        "versions": {}, "git_commit": "stand-in", "best": 10.0 * seed,
        "overrides": overrides or {}, "worker_pid": os.getpid(), "omp_threads": os.environ.get("OMP_NUM_THREADS"),
    }
    if key == os.environ.get(FAIL_ENV):
        rec.update(status="failed", best=None, evaluations=[],
                   error={"type": "ValueError", "message": "stand-in failure", "traceback": ""})
    write_record(path, rec)
    return rec


@pytest.fixture
def env(monkeypatch):
    # Workers (spawned processes, submitit subprocesses, Ray workers) must import this module to unpickle
    # fake_run by reference: give them this process's import path.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in sys.path if p))
    monkeypatch.setenv(FAIL_ENV, "hammer/scr/1")
    monkeypatch.delenv(RAISE_ENV, raising=False)
    return monkeypatch


def _status(results: Path, task: str, method: str, seed: int, overrides: dict | None = None) -> str:
    return read_record(RunKey.resolve(task, method, seed, "tiny", overrides, results).record)["status"]


def test_plan_expands_skips_and_names_the_unavailable(tmp_path):
    fake_run("assembly", "scr", 0, results_dir=str(tmp_path))
    p = sw.plan([GRID], "tiny", (0, 1), tmp_path)
    keys = [s.key for s in p.runs]
    assert keys == ["assembly/scr/seed1", "assembly/state-oracle/seed0", "assembly/state-oracle/seed1",
                    "hammer/scr/seed0", "hammer/scr/seed1", "hammer/state-oracle/seed0", "hammer/state-oracle/seed1"]
    assert [s.key for s in p.skipped] == ["assembly/scr/seed0"]
    assert p.unavailable == ("method 'not-registered-method' is not registered (4 runs)",)
    assert len(sw.plan([GRID], "tiny", (0, 1), tmp_path, force=True).runs) == 8
    sub = sw.plan([GRID], "tiny", (0,), tmp_path, tasks=["hammer"], methods=["scr"])
    assert [s.key for s in sub.runs] == ["hammer/scr/seed0"]


def test_dry_run_starts_nothing(tmp_path):
    lines: list[str] = []
    s = sw.sweep([GRID], "local", seeds=(0,), results_dir=tmp_path, run_fn=fake_run, log=lines.append, dry_run=True)
    assert s.dry_run and len(s.would_run) == 4 and not list(tmp_path.rglob("*.json"))
    assert "4 would run, 0 skipped" in s.format() and "would run hammer/scr/seed0" in lines


def test_plan_rejects_names_outside_the_grid(tmp_path):
    from bench.errors import UserError

    with pytest.raises(UserError, match="did you mean 'hammer'"):
        sw.plan([GRID], "tiny", (0,), tmp_path, tasks=["hamer"])
    with pytest.raises(UserError, match="unknown table"):
        sw.plan(["tabel1"], "tiny", (0,), tmp_path)


def test_plan_reports_invalid_settings_per_run_and_fails_when_nothing_can_start(tmp_path):
    from bench.errors import UserError

    def validate(task, method, seed, profile, overrides):
        if method == "scr":
            raise UserError("encoder 'sd15' has no weights", "set ORCA_WEIGHTS_SD15")

    p = sw.plan([GRID], "tiny", (0,), tmp_path, validate=validate)
    assert {s.method for s in p.runs} == {"state-oracle"}
    assert any("assembly / scr" in u and "no weights" in u for u in p.invalid)
    summary = sw.Summary(("test-sweep",), "local", "tiny", (0,), (), p.unavailable, 0.0, p.invalid)
    assert not summary.ok and "cannot start with these settings" in summary.format()
    with pytest.raises(UserError, match="no run of this sweep can start"):
        sw.plan([GRID], "tiny", (0,), tmp_path, methods=["scr"], validate=validate)


def test_local_launcher_runs_records_failures_and_skips_on_rerun(tmp_path, env):
    lines: list[str] = []
    ov = {"profile.epochs": 1}
    s = sw.sweep([GRID], "local", seeds=(0, 1), jobs=2, results_dir=tmp_path, run_fn=fake_run, log=lines.append,
                 overrides=ov)
    assert len(s.by_status("done")) == 7 and len(s.by_status("failed")) == 1 and not s.by_status("skipped")
    assert not s.ok
    assert _status(tmp_path, "hammer", "scr", 1, ov) == "failed"  # recorded as failed, the others completed
    assert _status(tmp_path, "hammer", "state-oracle", 1, ov) == "ok"
    rec = read_record(RunKey.resolve("assembly", "scr", 0, "tiny", ov, tmp_path).record)
    assert rec["profile"].startswith("tiny-")  # a result-changing override: its own profile label
    assert rec["worker_pid"] != os.getpid()  # ran in a pool worker
    assert rec["omp_threads"] == str(sw.threads_per_job(2))  # jobs x threads <= cores
    assert rec["overrides"] == {"profile.epochs": 1}
    text = s.format()
    assert "8 runs: 7 done, 0 skipped (ok record exists), 1 failed" in text
    assert "hammer/scr/seed1: ValueError: stand-in failure" in text
    assert "method 'not-registered-method' is not registered" in text
    assert any(line.startswith("[8/8]") for line in lines)
    said = [i for i, line in enumerate(lines) if "not run: method 'not-registered-method'" in line]
    assert said and said[0] < min(i for i, line in enumerate(lines) if line.startswith("[1/8]")), \
        "what cannot run is said when the sweep starts"

    # Rerun: ok records are skipped, the failed run is retried (and fails again: it is still reported).
    s2 = sw.sweep([GRID], "local", seeds=(0, 1), jobs=2, results_dir=tmp_path, run_fn=fake_run, log=lines.append,
                  overrides=ov)
    assert len(s2.by_status("skipped")) == 7 and [o.spec.key for o in s2.by_status("failed")] == ["hammer/scr/seed1"]
    env.delenv(FAIL_ENV)
    s3 = sw.sweep([GRID], "local", seeds=(0, 1), jobs=1, results_dir=tmp_path, run_fn=fake_run, log=lines.append,
                  overrides=ov)
    assert s3.ok and [o.spec.key for o in s3.by_status("done")] == ["hammer/scr/seed1"]
    assert any("launcher local, 1 job x " in line for line in lines)  # one job, not "1 jobs"
    assert any("launcher local, 2 jobs x " in line for line in lines)
    # Without the override these are other runs (the profile's own): none of them is skipped.
    plain = sw.plan([GRID], "tiny", (0, 1), tmp_path)
    assert len(plain.runs) == 8 and not plain.skipped


def test_local_groups_keep_seeds_together_and_spread_tasks():
    specs = sw.plan([GRID], seeds=(0, 1, 2), results_dir="/nonexistent").runs
    groups = sw.local_groups(specs)
    assert [(g[0].method, g[0].task) for g in groups] == [
        ("scr", "assembly"), ("scr", "hammer"), ("state-oracle", "assembly"), ("state-oracle", "hammer")]
    assert all([s.seed for s in g] == [0, 1, 2] and len({(s.task, s.method) for s in g}) == 1 for g in groups)
    assert sorted(s.key for g in groups for s in g) == sorted(s.key for s in specs)


def test_local_launcher_runs_a_groups_seeds_in_one_worker(tmp_path, env):
    s = sw.sweep([GRID], "local", seeds=(0, 1, 2), jobs=2, results_dir=tmp_path, run_fn=fake_run,
                 log=lambda _: None, methods=["scr", "state-oracle"])
    assert len(s.outcomes) == 12
    for task in ("assembly", "hammer"):
        for method in ("scr", "state-oracle"):
            pids = set()
            for seed in (0, 1, 2):
                path = record_path(tmp_path, "tiny", "metaworld", task, method, seed)
                pids.add(read_record(path)["worker_pid"])
            assert len(pids) == 1, (task, method, pids)


def test_a_run_that_raises_is_reported_and_the_sweep_goes_on(tmp_path, env):
    env.setenv(RAISE_ENV, "assembly/state-oracle/0")
    s = sw.sweep([GRID], "local", seeds=(0,), jobs=2, results_dir=tmp_path, run_fn=fake_run, log=lambda _: None,
                 methods=["scr", "state-oracle"])
    failed = {o.spec.key: o.error for o in s.by_status("failed")}
    assert set(failed) == {"assembly/state-oracle/seed0"}
    assert "RuntimeError: stand-in raised (raised; no record written)" in failed["assembly/state-oracle/seed0"]
    assert len(s.by_status("done")) == 3


def test_submitit_local_executor(tmp_path, env):
    pytest.importorskip("submitit")
    s = sw.sweep([GRID], "slurm", seeds=(0, 1), results_dir=tmp_path, run_fn=fake_run, log=lambda _: None,
                 tasks=["hammer"], methods=["scr"],
                 slurm=sw.SlurmOptions(cluster="local", cpus=1, time=5, folder=str(tmp_path / "submitit")))
    assert [o.spec.key for o in s.by_status("done")] == ["hammer/scr/seed0"]
    assert [o.spec.key for o in s.by_status("failed")] == ["hammer/scr/seed1"]
    assert _status(tmp_path, "hammer", "scr", 0) == "ok" and _status(tmp_path, "hammer", "scr", 1) == "failed"
    assert list((tmp_path / "submitit").glob("*_log.out"))  # ran as submitit jobs
    again = sw.sweep([GRID], "slurm", seeds=(0,), results_dir=tmp_path, run_fn=fake_run, log=lambda _: None,
                     tasks=["hammer"], methods=["scr"], slurm=sw.SlurmOptions(cluster="local"))
    assert [o.status for o in again.outcomes] == ["skipped"]


def test_slurm_launcher_refuses_without_slurm(tmp_path, env):
    import shutil

    from bench.errors import UserError

    if shutil.which("sbatch"):
        pytest.skip("this machine has Slurm")
    with pytest.raises(UserError, match="sbatch is not on this machine"):
        sw.sweep([GRID], "slurm", seeds=(0,), results_dir=tmp_path, run_fn=fake_run, log=lambda _: None)
    assert not list(tmp_path.rglob("*.json"))
    lines = []  # a dry run plans anywhere, and says what the real sweep will need
    sw.sweep([GRID], "slurm", seeds=(0,), results_dir=tmp_path, run_fn=fake_run, log=lines.append, dry_run=True,
             tasks=["hammer"], methods=["scr"])
    assert any(line.startswith("would run hammer/scr/seed0") for line in lines)
    assert lines[-1].startswith("note: sbatch is not on this machine's PATH")
    lines.clear()
    sw.sweep([GRID], "slurm", seeds=(0,), results_dir=tmp_path, run_fn=fake_run, log=lines.append, dry_run=True,
             tasks=["hammer"], methods=["scr"], slurm=sw.SlurmOptions(cluster="local"))
    assert not any("sbatch" in line for line in lines)


@pytest.mark.slow
def test_ray_local_cluster(tmp_path, env):
    pytest.importorskip("ray")
    t0 = time.time()
    s = sw.sweep([GRID], "ray", seeds=(0, 1), jobs=1, results_dir=tmp_path, run_fn=fake_run, log=lambda _: None,
                 tasks=["hammer"], methods=["scr", "state-oracle"], ray=sw.RayOptions(timeout_s=90))
    assert time.time() - t0 < 90
    assert len(s.by_status("done")) == 3 and [o.spec.key for o in s.by_status("failed")] == ["hammer/scr/seed1"]
    assert _status(tmp_path, "hammer", "state-oracle", 1) == "ok"
    import ray

    assert not ray.is_initialized()  # the local cluster it started is shut down


def test_cli_sweep_dry_run_and_logging_flags(tmp_path, monkeypatch, capsys):
    seen = {}

    def fake_sweep(tables, **kw):
        seen.update(kw, tables=tables)
        return sw.Summary(tuple(tables), kw["launcher"], kw["profile"], tuple(kw["seeds"]), ())

    monkeypatch.setattr(sw, "sweep", fake_sweep)
    rc = main(["sweep", "table1", "--seeds", "0,2", "--jobs", "3", "--tensorboard", "--wandb", "--wandb-project", "p",
               "--set", "profile.epochs=2", "--launcher", "ray", "--ray-address", "auto", "--methods", "orca"])
    assert rc == 0
    assert seen["tables"] == ["table1"] and seen["seeds"] == [0, 2] and seen["jobs"] == 3
    assert seen["overrides"] == {"profile.epochs": "2", "logging.tensorboard": True, "logging.wandb": True,
                                 "logging.wandb_project": "p"}
    assert seen["ray"].address == "auto" and seen["methods"] == ["orca"]
    monkeypatch.undo()
    # Logging stays off unless asked for.
    assert sw.logging_overrides() == {}


def _free_port() -> int:
    import socket

    with socket.socket() as s:  # bound, then closed: nothing listens there afterwards
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ray_addresses_are_checked_before_any_cluster_is_asked(tmp_path, capsys, monkeypatch):
    for good in ("auto", "local", "10.0.0.5:6379", "head-node.cluster:6379", "ray://10.0.0.5:10001", "ray://head",
                 "[::1]:6379"):
        sw.check_ray_address(good)
    monkeypatch.setattr(sw, "sweep", lambda *a, **k: pytest.fail("the sweep started"))
    cases = [(["--launcher", "ray", "--ray-address", "nonsense"], "bad --ray-address 'nonsense'"),
             (["--launcher", "ray", "--ray-address", "ray:/host:1"], "bad --ray-address"),
             (["--launcher", "ray", "--ray-address", "host:port"], "bad --ray-address"),
             (["--ray-address", "auto"], "--ray-address is a ray setting, but the launcher is local"),
             (["--ray-timeout", "5"], "--ray-timeout is a ray setting, but the launcher is local"),
             (["--slurm-partition", "gpu"], "--slurm-partition is a slurm setting, but the launcher is local"),
             (["--launcher", "ray", "--no-wait"], "--no-wait is a slurm setting, but the launcher is ray"),
             (["--wandb-project", "p"], "--wandb-project without --wandb"),
             (["--launcher", "ray", "--ray-address", f"127.0.0.1:{_free_port()}"], "nothing answers at 127.0.0.1")]
    for extra, expect in cases:
        assert main(["sweep", "table2", "--results-dir", str(tmp_path), *extra]) == 2, extra
        err = capsys.readouterr().err
        assert expect in err and "Traceback" not in err, (extra, err)


def test_a_ray_cluster_that_refuses_the_connection_is_a_user_error(tmp_path, monkeypatch):
    import ray

    from bench.errors import UserError

    def refuse(**kw):
        raise ConnectionError("Could not find any running Ray instance.")

    monkeypatch.setattr(ray, "init", refuse)
    spec = sw.RunSpec("hammer", "metaworld", "state-oracle", 0, "tiny", str(tmp_path))
    with pytest.raises(UserError, match="--ray-address 'auto': Could not find any running Ray instance"):
        sw.run_ray([spec], None, 1, sw.RayOptions(address="auto"))


def test_cli_sweep_errors(tmp_path, capsys):
    assert main(["sweep", "table1", "--launcher", "kubernetes", "--results-dir", str(tmp_path)]) == 2
    assert "unknown launcher 'kubernetes'" in capsys.readouterr().err
    assert main(["sweep", "table1", "--methods", "orcaa", "--results-dir", str(tmp_path), "--dry-run"]) == 2
    assert "did you mean 'orca'" in capsys.readouterr().err
    assert main(["sweep", "table1", "--jobs", "0", "--results-dir", str(tmp_path), "--dry-run"]) == 2
    assert "bad --jobs 0" in capsys.readouterr().err
