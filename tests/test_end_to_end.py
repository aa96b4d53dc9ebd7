"""End-to-end tiny runs through the real simulator: records, skipping, determinism, resume, failures."""
import dataclasses

import pytest

import bench.train
from bench.records import read_record
from bench.runner import checkpoint_path, run_one
from bench.build import resolve_run

SMALL = {"profile.epochs": 4, "profile.eval_every": 2, "profile.eval_episodes": {"metaworld": 2},
         "profile.demos": {"metaworld": 2}}


def strip_volatile(rec):
    keep = {k: v for k, v in rec.items() if k not in ("timings", "_path", "_skipped", "machine", "resumed_from_epoch")}
    return keep


@pytest.fixture(scope="module")
def oracle_record(tmp_path_factory):
    results = tmp_path_factory.mktemp("results")
    return results, run_one("drawer-open", "state-oracle", 0, "tiny", SMALL, results)


def test_record_is_complete(oracle_record):
    results, rec = oracle_record
    assert rec["status"] == "ok", rec.get("error")
    assert [e["epoch"] for e in rec["evaluations"]] == [2, 4]
    assert all(len(e["episodes"]) == 2 for e in rec["evaluations"])
    assert rec["best"] == max(e["mean"] for e in rec["evaluations"])
    assert [ep["seed"] for ep in rec["evaluations"][0]["episodes"]] == [100000, 100001]
    proto = rec["protocol"]
    assert (proto["demos"], proto["epochs"], proto["eval_episodes"], proto["camera"]) == (2, 4, 2, "corner")
    assert "final step" in proto["metric_rule"]
    from bench.profiles import get_profile
    assert proto["eval_horizon"] == get_profile("tiny").eval_horizon_for(resolve_run("drawer-open", "state-oracle", 0).task)
    assert rec["versions"]["mujoco"] == "3.3.0" and rec["versions"]["metaworld"] == "3.1.1"
    assert rec["git_commit"] and rec["profile"].startswith("tiny-") and rec["profile_base"] == "tiny"
    assert rec["timings"]["ms_per_frame"] > 0
    assert rec["torch_threads"] == get_profile("tiny").torch_threads == 1  # the same count on any machine
    # fp32 kernels differ between CPU models: the record names the CPU, so "same machine" can be checked
    assert rec["machine"]["cpu_model"] and rec["machine"]["cpu_capability"] not in ("", "None")
    assert rec["train"]["learnable_params"]["total"] > 0 and len(rec["train"]["loss"]) == 4
    assert read_record(rec["_path"])["best"] == rec["best"]
    assert not checkpoint_path(results, resolve_run("drawer-open", "state-oracle", 0, "tiny", SMALL), partial=True).exists()


def test_rerun_skips_and_same_seed_reproduces(oracle_record, tmp_path):
    results, rec = oracle_record
    again = run_one("drawer-open", "state-oracle", 0, "tiny", SMALL, results)
    assert again.get("_skipped") is True
    fresh = run_one("drawer-open", "state-oracle", 0, "tiny", SMALL, tmp_path)
    assert strip_volatile(fresh) == strip_volatile(rec)


def test_killed_run_resumes_where_it_stopped(oracle_record, tmp_path, monkeypatch, capsys):
    _, uninterrupted = oracle_record
    real = bench.train.train_epoch

    def killed_at_epoch_3(agent, data, opt, bs, seed, epoch, steps=0):
        if epoch == 3:
            raise KeyboardInterrupt
        return real(agent, data, opt, bs, seed, epoch, steps)

    monkeypatch.setattr(bench.train, "train_epoch", killed_at_epoch_3)
    with pytest.raises(KeyboardInterrupt):
        run_one("drawer-open", "state-oracle", 0, "tiny", SMALL, tmp_path)
    assert not list(tmp_path.glob("runs/**/*.json")), "a killed run leaves no record"
    monkeypatch.setattr(bench.train, "train_epoch", real)
    capsys.readouterr()
    resumed = run_one("drawer-open", "state-oracle", 0, "tiny", SMALL, tmp_path, progress=True)
    assert resumed["resumed_from_epoch"] == 2
    assert "resuming drawer-open/state-oracle/seed0 at epoch 2/" in capsys.readouterr().err  # said, not only recorded
    assert resumed["evaluations"] == uninterrupted["evaluations"]
    assert resumed["train"]["loss"] == uninterrupted["train"]["loss"]


def test_failure_inside_a_run_is_recorded(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("simulated crash")

    monkeypatch.setattr(bench.train, "train_epoch", boom)
    rec = run_one("drawer-open", "state-oracle", 1, "tiny", SMALL, tmp_path)
    assert rec["status"] == "failed" and "simulated crash" in rec["error"]["message"]
    assert read_record(rec["_path"])["status"] == "failed"
    monkeypatch.undo()
    again = run_one("drawer-open", "state-oracle", 1, "tiny", SMALL, tmp_path)
    assert again["status"] == "ok", "a failed run is retried on the next invocation"


@pytest.mark.slow
def test_scr_tiny_pixels_end_to_end(tmp_path):
    """Frames rendered from demo states -> tiny SD features (cached) -> BC -> evaluation with rendering."""
    small = {**SMALL, "profile.epochs": 2, "profile.eval_episodes": {"metaworld": 1},
             "profile.demos": {"metaworld": 1}, "profile.image_size": 32}
    rec = run_one("button-press-topdown", "scr", 0, "tiny", small, tmp_path)
    assert rec["status"] == "ok", rec.get("error")
    # Two entries computed: the VAE latents (shared by every SD method on these frames) and the features.
    assert rec["train"]["cached_features"] is True and rec["timings"]["feature_cache_misses"] == 2
    assert rec["protocol"]["image_size"] == 32 and len(rec["evaluations"]) == 1
    again = run_one("button-press-topdown", "scr", 1, "tiny", small, tmp_path)
    assert again["timings"]["feature_cache_hits"] == 1, "features are reused across seeds"


def test_video_of_the_last_evaluation_is_a_playable_mp4(tmp_path):
    """``--video 1``: the last evaluation's first episode, one frame a step, written as .mp4 through the atomic
    writer (whose temporary keeps the extension imageio's FFMPEG writer needs)."""
    import imageio.v2 as imageio

    small = {**SMALL, "profile.epochs": 2, "profile.eval_episodes": {"metaworld": 1}}
    rec = run_one("drawer-open", "state-oracle", 0, "tiny", small, tmp_path, video_episodes=1)
    assert rec["status"] == "ok", rec.get("error")
    (video,) = rec["videos"]
    reader = imageio.get_reader(video)
    try:
        frames = sum(1 for _ in reader)
    finally:
        reader.close()
    cfg = resolve_run("drawer-open", "state-oracle", 0, "tiny", small)
    assert frames == cfg.profile.eval_horizon_for(cfg.task)
    assert not [p for p in tmp_path.rglob(".*") if ".tmp" in p.name], "no temporaries left"


def test_saved_run_reevaluates_to_the_same_episodes(oracle_record):
    from bench.commands.eval import load_saved_agent
    from bench.evaluate import Evaluator

    _, rec = oracle_record
    cfg, agent, _, spec = load_saved_agent(rec["_path"])
    with Evaluator(agent, cfg, spec, workers=1) as evaluator:
        eps = evaluator(2)
    assert eps == rec["evaluations"][-1]["episodes"]


def test_bench_eval_evaluates_with_the_profiles_threads(oracle_record, monkeypatch, capsys):
    """Other thread counts round differently and behaviour cloning amplifies it: `bench eval` must use the
    record's profile's count (tiny: 1), whatever the process was started with."""
    import json

    import torch

    from bench import cli
    from bench.evaluate import Evaluator

    _, rec = oracle_record
    seen = []
    call = Evaluator.__call__
    monkeypatch.setattr(Evaluator, "__call__", lambda self, *a, **k: seen.append(torch.get_num_threads()) or call(self, *a, **k))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert cli.main(["--quiet", "eval", "--run", rec["_path"]]) == 0
        assert seen == [1] and torch.get_num_threads() == 2, "the profile's count, the caller's restored after"
    finally:
        torch.set_num_threads(before)
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["per_episode"] == [e["metric"] for e in rec["evaluations"][-1]["episodes"]]


def test_bench_eval_reuses_the_runs_own_threads_where_the_profile_leaves_them(tmp_path, monkeypatch, capsys):
    """profile.torch_threads 0 (the paper's) leaves the count to the machine or a sweep's share of it: the
    checkpoint keeps the count the run had."""
    import torch

    from bench import cli
    from bench.evaluate import Evaluator

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        rec = run_one("drawer-open", "state-oracle", 0, "tiny", {**SMALL, "profile.torch_threads": 0}, tmp_path)
        seen = []
        call = Evaluator.__call__
        monkeypatch.setattr(Evaluator, "__call__", lambda self, *a, **k: seen.append(torch.get_num_threads()) or call(self, *a, **k))
        torch.set_num_threads(1)
        assert cli.main(["--quiet", "eval", "--run", rec["_path"]]) == 0
    finally:
        torch.set_num_threads(before)
    assert rec["torch_threads"] == 2 and seen == [2]


def test_an_evaluator_keeps_its_simulators_and_they_change_no_result(oracle_record, monkeypatch):
    from bench.commands.eval import load_saved_agent
    from bench.evaluate import Evaluator, run_episodes

    _, rec = oracle_record
    cfg, agent, _, spec = load_saved_agent(rec["_path"])
    made = []
    make_env = type(cfg.task).make_env
    monkeypatch.setattr(type(cfg.task), "make_env", lambda self: made.append(1) or make_env(self))
    cfg = dataclasses.replace(cfg, profile=dataclasses.replace(cfg.profile, eval_batch=1))
    with Evaluator(agent, cfg, spec, workers=1) as evaluator:
        kept = [evaluator(2), evaluator(2)]
        assert len(made) == 1, "one simulator serves both batches of one and both evaluations"
    fresh = [e for s in evaluator.seeds(2) for e in run_episodes(agent, cfg.task, cfg.profile, False, [s])]
    for e in fresh:
        e.pop("_model_ms_per_frame")
    assert len(made) == 3 and kept[0] == kept[1] == fresh
    assert evaluator.envs.take(0) == [] and not evaluator.envs._envs, "closed with the evaluator"


@pytest.mark.slow
def test_parallel_workers_give_the_same_episodes(oracle_record):
    from bench.commands.eval import load_saved_agent
    from bench.evaluate import Evaluator

    _, rec = oracle_record
    cfg, agent, _, spec = load_saved_agent(rec["_path"])
    cfg = dataclasses.replace(cfg, profile=dataclasses.replace(cfg.profile, eval_batch=1))
    serial = Evaluator(agent, cfg, spec, workers=1)(3)
    with Evaluator(agent, cfg, spec, workers=2) as evaluator:
        parallel = evaluator(3)
    assert [e["seed"] for e in parallel] == [100000, 100001, 100002]
    assert parallel == serial, "results depend on the episode grouping, never on the number of workers"


def test_feature_cache_key_follows_the_architecture(monkeypatch):
    """A model whose code changed (same config name, same seed) must not read the old model's features."""
    import torch

    import encoders.sd15 as sd15
    from bench.data import encoder_key

    cfg = resolve_run("hammer", "scr", 0, "tiny")
    probe = torch.zeros(1, 64, 64, 3, dtype=torch.uint8)
    before = encoder_key(cfg, cfg.encoder.build("tiny", 0), probe)
    monkeypatch.setattr(sd15, "UNET_TINY_CONFIG", {**sd15.UNET_TINY_CONFIG, "block_out_channels": (16, 32, 32, 32)})
    after = encoder_key(cfg, cfg.encoder.build("tiny", 0), probe)
    assert before["weights"] == after["weights"] and before["architecture"] != after["architecture"]
    assert encoder_key(cfg, cfg.encoder.build("tiny", 0), probe[:, :32, :32])["prepared_shape"] != before["prepared_shape"]


def test_a_record_made_with_other_settings_is_stale(oracle_record, tmp_path):
    """A record whose settings differ from what the run resolves to today (a profile default changed) is
    not skipped, by the runner or by a sweep's plan."""
    import json
    import shutil

    from bench import sweep as sw
    from bench.runner import record_is_current, run_record_path

    results, rec = oracle_record
    cfg = resolve_run("drawer-open", "state-oracle", 0, "tiny", SMALL)
    assert record_is_current(read_record(rec["_path"]), cfg)
    copy = tmp_path / "results"
    shutil.copytree(results, copy)
    path = run_record_path(copy, cfg)
    stale = json.loads(path.read_text())
    stale["config"]["profile"]["epochs"] += 1
    path.write_text(json.dumps(stale))
    assert not record_is_current(read_record(path), cfg)
    # The sweep's plan: a record at the profile's own path, current, then made stale.
    spec = sw.RunSpec("drawer-open", "metaworld", "state-oracle", 0, "tiny", str(copy))
    plain_cfg = resolve_run("drawer-open", "state-oracle", 0, "tiny")
    plain = json.loads(json.dumps(plain_cfg.to_dict(), default=str))
    from suites.demos import load_demos  # the tiny profile's own demos (SMALL trains on fewer)

    stale["demos"] = {**stale["demos"], "checksum": load_demos("drawer-open", plain_cfg.profile.demos_for("metaworld")).checksum()}
    spec.path().parent.mkdir(parents=True, exist_ok=True)
    spec.path().write_text(json.dumps({**stale, "config": plain, "overrides": {}, "profile": "tiny"}))
    assert sw._has_ok_record(spec)
    plain["profile"]["epochs"] += 1
    spec.path().write_text(json.dumps({**stale, "config": plain, "overrides": {}, "profile": "tiny"}))
    assert not sw._has_ok_record(spec)


def test_only_the_runs_own_suite_and_encoders_decide_staleness(oracle_record):
    """A profile that gains another suite's entries or another encoder's settings (LIBERO added to tiny,
    Theia's weights added to small) leaves every other run's record current; its own suite's entry or its
    own encoder's settings changing makes it stale."""
    import copy

    from bench.runner import record_is_current

    _, rec = oracle_record
    cfg = resolve_run("drawer-open", "state-oracle", 0, "tiny", SMALL)
    record = read_record(rec["_path"])
    grown = copy.deepcopy(record)
    grown["config"]["profile"]["eval_episodes"]["libero"] = 7
    grown["config"]["profile"]["encoder_settings"]["theia"] = {"weights": "weights/theia-small"}
    assert record_is_current(grown, cfg), "another suite's or encoder's entry changed"
    own = copy.deepcopy(record)
    own["config"]["profile"]["eval_episodes"]["metaworld"] += 1
    assert not record_is_current(own, cfg)
    own = copy.deepcopy(record)
    own["config"]["profile"]["encoder_settings"]["state"] = {"weights": "elsewhere"}
    assert not record_is_current(own, cfg)

    orca = resolve_run("drawer-open", "orca", 0, "small")
    from bench.runkey import encoders_used

    assert {"sd15", "dinov2-base"} <= encoders_used(orca.to_dict()), "ORCA's visual encoder's settings count"


def test_new_demonstrations_make_a_record_stale(oracle_record, tmp_path, monkeypatch):
    """Regenerated demos (a new expert, other seeds) change what a run trains on: its record is stale."""
    import copy
    import shutil

    from bench.runner import record_is_current
    from suites.demos import DemoSet, demo_path

    _, rec = oracle_record
    cfg = resolve_run("drawer-open", "state-oracle", 0, "tiny", SMALL)
    record = read_record(rec["_path"])
    assert record_is_current(record, cfg)
    other = copy.deepcopy(record)
    other["demos"]["checksum"] = "0" * 64
    assert not record_is_current(other, cfg)
    shutil.copy(demo_path("drawer-open"), tmp_path / "drawer-open.npz")
    shutil.copy(demo_path("drawer-open").with_suffix(".json"), tmp_path / "drawer-open.json")
    monkeypatch.setenv("ORCA_DEMOS_DIR", str(tmp_path))
    assert record_is_current(record, cfg), "the same demos elsewhere"
    demos = DemoSet.load(tmp_path / "drawer-open.npz")
    DemoSet("drawer-open", demos.episodes[1:] + demos.episodes[:1], demos.meta).save(tmp_path / "drawer-open.npz")
    assert not record_is_current(record, cfg), "reordered demos: the run's first demos differ"
