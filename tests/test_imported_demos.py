"""`bench run --demos imported`: training on official-format CortexBench episodes, their frames kept."""
from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from bench.errors import UserError

STEPS, EPISODES, SIDE = 12, 5, 16  # the tiny profile trains DMC on 5 demos


def _official_paths(rng):
    """A hand-made file in CortexBench's DMC layout: a list of path dicts (images, actions, rewards,
    observations, env_infos.internal_state), images smaller than the run's frames (they get resized)."""
    paths = []
    for i in range(EPISODES):
        yy, xx = np.mgrid[0:SIDE, 0:SIDE]
        img = np.stack([(xx * 16 + i * 40) % 256, (yy * 16) % 256, np.full_like(xx, 50 * i)], -1).astype(np.uint8)
        paths.append({"images": np.stack([np.roll(img, t, axis=1) for t in range(STEPS)]),
                      "actions": rng.uniform(-1, 1, (STEPS, 2)).astype(np.float32),
                      "rewards": rng.uniform(0, 1, STEPS),
                      "observations": rng.normal(size=(STEPS, 6)),
                      "env_infos": {"internal_state": rng.normal(size=(STEPS, 4))}})
    return paths


@pytest.fixture()
def imported(tmp_path, monkeypatch):
    from suites.cortexbench import import_pickle

    monkeypatch.setenv("ORCA_DEMOS_DIR", str(tmp_path / "demos"))
    paths = _official_paths(np.random.default_rng(0))
    f = tmp_path / "dmc_reacher_easy-v1.pickle"
    f.write_bytes(pickle.dumps(paths, protocol=4))
    import_pickle(f, "reacher-easy")
    return paths


TINY_BUDGET = ["--set", "profile.epochs=1", "--set", "profile.eval_every=1", "--set", "profile.steps_per_epoch=2",
               "--set", 'profile.eval_horizon={"dmc": 4}', "--quiet"]


def test_run_trains_on_the_imported_frames(imported, tmp_path):
    from bench.build import resolve_run
    from bench.cli import main
    from bench.demo_source import resize_frames, run_demos
    from bench.frames import demo_frames

    results = tmp_path / "results"
    argv = ["run", "--task", "reacher-easy", "--method", "sd-vae", "--demos", "imported", "--seeds", "0",
            "--results-dir", str(results), *TINY_BUDGET]
    assert main(argv) == 0
    [path] = list((results / "runs").rglob("seed0.json"))
    rec = json.loads(path.read_text())
    assert rec["status"] == "ok"
    assert rec["profile"].startswith("tiny-"), "imported-demo runs must not share the tiny profile's records"
    assert rec["config"]["profile"]["demo_source"] == "imported"
    assert rec["train"]["samples"] == EPISODES * STEPS
    assert "imported" in rec["demos"]["expert"]["source"]

    overrides = {"profile.demo_source": "imported"}
    cfg = resolve_run("reacher-easy", "sd-vae", 0, "tiny", overrides)
    demos = run_demos(cfg)
    assert rec["demos"]["checksum"] == demos.checksum()
    frames = demo_frames(cfg.task, demos, cfg.profile.image_size)  # what build_tensors encoded
    assert frames.shape == (EPISODES * STEPS, 64, 64, 3)
    for e, p in enumerate(imported):
        np.testing.assert_array_equal(frames[e * STEPS:(e + 1) * STEPS], resize_frames(p["images"], 64))
        np.testing.assert_allclose(demos.episodes[e].actions, p["actions"])


def test_frame_cache_keys_on_the_imported_images(imported):
    from bench.build import resolve_run
    from bench.demo_source import run_demos
    from bench.frames import frames_key

    cfg = resolve_run("reacher-easy", "sd-vae", 0, "tiny", {"profile.demo_source": "imported"})
    a, b = run_demos(cfg).episodes[:2]
    b.states, b.seed = a.states, a.seed  # same states and seed: only the frames tell them apart
    assert frames_key(cfg.task, a, 64) != frames_key(cfg.task, b, 64)


def test_resize_keeps_content():
    from bench.demo_source import resize_frames

    img = np.zeros((1, 16, 16, 3), np.uint8)
    img[:, :8] = 200  # top half bright
    out = resize_frames(img, 64)
    assert out.shape == (1, 64, 64, 3) and out.dtype == np.uint8
    assert out[0, :28].mean() == pytest.approx(200, abs=1) and out[0, 36:].mean() == pytest.approx(0, abs=1)


def test_missing_import_and_state_methods_fail_before_any_work(tmp_path, monkeypatch, capsys):
    from bench.build import resolve_run
    from bench.cli import main
    from bench.demo_source import check_source

    monkeypatch.setenv("ORCA_DEMOS_DIR", str(tmp_path / "empty"))
    assert main(["run", "--task", "reacher-easy", "--method", "sd-vae", "--demos", "imported", "--seeds", "0",
                 "--results-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "no imported demonstrations for 'reacher-easy'" in err and "bench demos import" in err
    assert not (tmp_path / "r").exists()
    with pytest.raises(UserError, match="state"):
        check_source(resolve_run("reacher-easy", "state-oracle", 0, "tiny", {"profile.demo_source": "imported"}))
    assert main(["run", "--task", "reacher-easy", "--method", "sd-vae", "--demos", "elsewhere"]) == 2


def test_more_demos_asked_than_imported(imported):
    from bench.build import resolve_run
    from bench.demo_source import run_demos

    cfg = resolve_run("reacher-easy", "sd-vae", 0, "tiny", {"profile.demo_source": "imported", "profile.demos": {"dmc": 9}})
    with pytest.raises(UserError, match="5 imported demonstrations, 9 were asked for"):
        run_demos(cfg)
