"""Contract test over every registered task: seeding, sizes, upright non-blank frames, demo replay.

The orientation check compares a small grey thumbnail of the seed-0 start frame with a stored reference
(tests/data/render_reference.json, made from frames that were looked at and found upright): the frame must
be closer to the reference than its 180-degree rotation or its vertical flip are.  Regenerate the
reference after a deliberate camera change with ``python tests/test_suites.py --update-reference``.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from bench.registry import TASKS  # noqa: E402

REFERENCE = Path(__file__).parent / "data" / "render_reference.json"
SIZE = 64
THUMB = 8
NAMES = TASKS.names()


def thumbnail(img: np.ndarray) -> np.ndarray:
    g = img.astype(np.float64).mean(axis=2)
    h = g.shape[0] // THUMB
    return g[: h * THUMB, : h * THUMB].reshape(THUMB, h, THUMB, h).mean(axis=(1, 3))


@pytest.fixture(scope="module", params=NAMES)
def task_env(request):
    spec = TASKS.get(request.param)
    env = spec.make_env()
    yield spec, env
    env.close()


def test_registered_tasks_cover_the_paper():
    expected = {"walker-stand", "walker-walk", "reacher-easy", "cheetah-run", "finger-spin", "pen", "relocate",
                "assembly", "bin-picking", "button-press-topdown", "drawer-open", "hammer"}
    assert expected <= set(NAMES)
    for name in NAMES:
        spec = TASKS.get(name)
        assert spec.caption and spec.prompt_name, name
        assert spec.demo_quality_bar > 0, name


def test_sizes(task_env):
    spec, env = task_env
    obs = env.reset(0)
    low, high = env.action_bounds
    assert low.shape == high.shape == (env.action_dim,)
    assert np.all(low < high)
    assert obs.state.shape == (env.state_dim,) and obs.state.dtype == np.float32
    assert obs.proprio.shape == (spec.proprio_dim,)
    np.testing.assert_array_equal(obs.proprio, obs.state[: spec.proprio_dim])
    obs2, reward, info = env.step(np.zeros(env.action_dim, np.float32))
    assert obs2.state.shape == (env.state_dim,)
    assert np.isfinite(reward) and isinstance(info.success, bool)


def test_reset_step_determinism(task_env):
    spec, env = task_env
    rng = np.random.default_rng(0)
    low, high = env.action_bounds
    actions = rng.uniform(low, high, size=(5, env.action_dim)).astype(np.float32)

    def run(seed):
        obs = env.reset(seed)
        out = [(obs.state, env.physics_state())]
        for a in actions:
            obs, r, _ = env.step(a)
            out.append((obs.state, env.physics_state(), r))
        return out

    a, b = run(3), run(3)
    for x, y in zip(a, b):
        for u, v in zip(x, y):
            np.testing.assert_array_equal(u, v)
    # Another seed must change the start (state observation: some tasks randomise only model fields).
    other = env.reset(4).state
    assert np.max(np.abs(other - a[0][0])) > 1e-6, f"{spec.name}: seeds 3 and 4 give the same start"


def test_a_used_simulator_replays_a_fresh_ones_episode(task_env):
    """Evaluation keeps its simulators across episodes (bench.evaluate.EnvPool): reset from a seed after
    other episodes must give a fresh simulator's episode, states, rewards and frames alike."""
    spec, env = task_env
    rng = np.random.default_rng(1)
    low, high = env.action_bounds
    actions = rng.uniform(low, high, size=(8, env.action_dim)).astype(np.float32)

    def episode(e, seed):
        out = [e.reset(seed).state, e.render(SIZE)]
        for a in actions:
            obs, r, info = e.step(a)
            out += [obs.state, e.physics_state(), np.float64(r), info.success, e.render(SIZE)]
        return out

    episode(env, 9)  # after other tests' episodes on the fixture's simulator, one of its own
    used = episode(env, 8)
    fresh_env = spec.make_env()
    try:
        fresh = episode(fresh_env, 8)
    finally:
        fresh_env.close()
    assert len(used) == len(fresh)
    for i, (u, f) in enumerate(zip(used, fresh)):
        np.testing.assert_array_equal(u, f, err_msg=f"{spec.name}: item {i} of the episode differs")


def test_actions_are_clipped_to_the_bounds(task_env):
    spec, env = task_env
    low, high = env.action_bounds
    wild = np.where(np.arange(env.action_dim) % 2 == 0, high + 3.0, low - 3.0).astype(np.float32)
    after = []
    for action in (wild, np.clip(wild, low, high)):
        env.reset(6)
        obs, reward, _ = env.step(action)
        after.append((obs.state, env.physics_state(), reward))
    for u, v in zip(*after):
        np.testing.assert_array_equal(u, v)


def test_set_physics_state_round_trip(task_env):
    spec, env = task_env
    env.reset(5)
    for _ in range(3):
        env.step(np.zeros(env.action_dim, np.float32))
    s = env.physics_state()
    frame = env.render(SIZE)
    env.reset(5)
    env.set_physics_state(s)
    np.testing.assert_array_equal(env.physics_state(), s)
    np.testing.assert_array_equal(env.render(SIZE), frame)


def test_render_upright_and_not_blank(task_env):
    spec, env = task_env
    env.reset(0)
    img = env.render(SIZE)
    assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
    assert img.std() > 10.0, f"{spec.name}: frame looks blank"
    ref = json.loads(REFERENCE.read_text()) if REFERENCE.exists() else {}
    if spec.name not in ref:
        pytest.fail(f"no render reference for {spec.name}: look at the frames, then run "
                    f"`python tests/test_suites.py --update-reference`")
    t, r = thumbnail(img), np.asarray(ref[spec.name])
    d = np.abs(t - r).mean()
    d_rot = np.abs(t[::-1, ::-1] - r).mean()
    d_flip = np.abs(t[::-1] - r).mean()
    assert d < 12.0, f"{spec.name}: frame differs from the reference by {d:.1f} grey levels"
    assert d < d_rot and d < d_flip, f"{spec.name}: frame is not upright ({d:.1f} vs rot180 {d_rot:.1f}, flip {d_flip:.1f})"


def test_replay_first_demo(task_env):
    from bench.provenance import REPO_ROOT
    from suites.demos import DemoSet

    spec, env = task_env
    # The committed set, whatever ORCA_DEMOS_DIR says: every registered task has one, so a missing file
    # is a regression, not a reason to skip.
    path = REPO_ROOT / "data" / "demos" / f"{spec.name}.npz"
    assert path.exists(), (f"{path} is missing: every registered task's demos are committed "
                           f"(git restore it, or regenerate with `bench demos --task {spec.name}`)")
    demos = DemoSet.load(path, verify=False)
    assert demos.meta.get("checksum") == demos.checksum(), "stored demos do not match their checksum"
    ep = demos.episodes[0]
    obs = env.reset(ep.seed)
    np.testing.assert_allclose(obs.state, ep.obs[0], atol=1e-5)
    for t in range(min(20, len(ep))):
        np.testing.assert_allclose(env.physics_state(), ep.states[t], atol=1e-6, err_msg=f"{spec.name} step {t}")
        env.step(ep.actions[t])


def _update_reference() -> None:
    out = {}
    for name in NAMES:
        with TASKS.get(name).make_env() as env:
            env.reset(0)
            out[name] = np.round(thumbnail(env.render(SIZE)), 1).tolist()
    REFERENCE.parent.mkdir(parents=True, exist_ok=True)
    REFERENCE.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {REFERENCE} for {len(out)} tasks")


if __name__ == "__main__":
    if "--update-reference" in sys.argv:
        _update_reference()


@pytest.mark.slow
def test_demos_command_resumes_extends_and_verifies(tmp_path, monkeypatch, capsys):
    """`bench demos` on a fast scripted task: a killed run resumes, a larger --count extends, --verify replays."""
    from bench.cli import main
    from bench.commands.demos import generate_task
    from suites.demos import DemoSet, demo_path

    monkeypatch.setenv("ORCA_DEMOS_DIR", str(tmp_path))
    name = "button-press-topdown"

    class Killed(Exception):
        pass

    calls = []

    def kill_in_second(*_):  # the first episode is saved, the second dies before its save
        calls.append(1)
        if len(calls) == 2:
            raise Killed

    import suites.demos as demos_mod

    real = demos_mod.generate_demos

    def dying(spec, count, **kw):
        kw["on_episode"] = lambda ep, q, kept, cb=kw["on_episode"]: (cb(ep, q, kept), kill_in_second())
        return real(spec, count, **kw)

    monkeypatch.setattr(demos_mod, "generate_demos", dying)
    with pytest.raises(Killed):
        generate_task(name, 2, progress=False)
    monkeypatch.setattr(demos_mod, "generate_demos", real)
    assert demo_path(name).with_name(f"{name}.partial.npz").exists() and not demo_path(name).exists()
    r = generate_task(name, 2, progress=False)
    assert r["episodes"] == 2 and r["seeds_tried"] == 2
    demos = DemoSet.load(demo_path(name))
    assert [e.seed for e in demos.episodes] == [0, 1] and len(demos.meta["episode_log"]) == 2
    assert main(["demos", "--task", name, "--count", "3", "--workers", "1"]) == 0
    demos = DemoSet.load(demo_path(name))
    assert [e.seed for e in demos.episodes] == [0, 1, 2] and demos.meta["seeds_tried"] == 3
    assert main(["demos", "--verify", "--task", name, "--episodes", "1"]) == 0
    assert "ok" in capsys.readouterr().out


def test_an_unusable_demo_resume_point_is_set_aside_and_generation_starts_over(tmp_path, monkeypatch, capsys):
    """The episodes (.npz) and where to go on (.json) are two writes: a kill between them leaves a pair that
    does not match.  Resuming on it would roll a seed out twice or keep edited episodes."""
    from bench.commands.demos import generate_task
    from bench.errors import UserError
    from suites.demos import DemoSet, demo_path

    monkeypatch.setenv("ORCA_DEMOS_DIR", str(tmp_path))
    name = "button-press-topdown"
    generate_task(name, 2, progress=False)
    final = demo_path(name)
    partial, meta = final.with_name(f"{name}.partial.npz"), final.with_name(f"{name}.partial.json")
    good = DemoSet.load(final)
    DemoSet(name, good.episodes[:1], {"rejected": [], "next_seed": 1}).save(partial, meta)
    older = json.loads(meta.read_text())
    DemoSet(name, good.episodes, {"rejected": [], "next_seed": 2}).save(partial, tmp_path / "newer.json")
    meta.write_text(json.dumps(older))  # the kill came after the episodes' write, before the json's
    final.unlink()
    final.with_suffix(".json").unlink()
    capsys.readouterr()
    r = generate_task(name, 3, progress=False)  # resumed on the stale json, seed 1 would run twice
    regenerated = DemoSet.load(final)
    assert r["episodes"] == 3 and [e.seed for e in regenerated.episodes] == [0, 1, 2]
    assert [e["seed"] for e in regenerated.meta["episode_log"]] == [0, 1, 2], "the log starts over too"
    err = capsys.readouterr().err
    assert "unusable resume point" in err and "do not match the checksum" in err
    assert len(list(tmp_path.glob(f"{name}.partial.npz.corrupt-*"))) == 1 and not partial.exists()

    final.with_suffix(".json").write_text("[]")
    with pytest.raises(UserError, match="holds a list") as e:
        DemoSet.load(final)
    assert f"bench demos --task {name} --force" in e.value.fix
    from bench.cli import main

    assert main(["demos", "--task", name, "--count", "3", "--workers", "1"]) == 2  # one error, no traceback
    assert "holds a list" in capsys.readouterr().err
    final.with_suffix(".json").unlink()
    with pytest.raises(UserError, match=f"no {name}.json beside them"):
        DemoSet.load(final)


def test_dmc_score_keeps_its_scale_on_a_capped_episode():
    walker = TASKS.get("walker-walk")
    full = np.full(1000, 0.5)
    assert walker.episode_metric(full, np.zeros(1000, bool)) == 50.0  # return / 10
    assert walker.episode_metric(full[:250], np.zeros(250, bool)) == 50.0  # same per-step reward, same score
    assert walker.episode_metric(np.ones(250), np.zeros(250, bool)) == 100.0
    hammer = TASKS.get("hammer")  # success at the final step of the episode that ran
    assert hammer.episode_metric(np.zeros(3), np.array([False, True, True])) == 100.0
    assert hammer.episode_metric(np.zeros(3), np.array([True, True, False])) == 0.0


@pytest.mark.parametrize("name", ["drawer-open", "assembly"])
def test_metaworld_first_frame_shows_the_reset_state(name):
    """MetaWorld places objects after its last forward pass at reset; the first frame must show them
    where the state says (restoring the state runs the forward pass)."""
    env = TASKS.get(name).make_env()
    try:
        env.reset(100_003)
        first = env.render(64).astype(int)
        env.set_physics_state(env.physics_state())
        assert np.abs(env.render(64).astype(int) - first).max() == 0
    finally:
        env.close()


def test_rendering_first_then_diffusers_does_not_crash():
    """Mesa's LLVM loaded before triton's used to segfault the process (sweep workers render, then build
    the next method's SD encoder)."""
    import subprocess

    code = ("from bench.registry import TASKS\n"
            "env = TASKS.get('drawer-open').make_env(); env.reset(1); env.render(32); env.close()\n"
            "import diffusers.utils.torch_utils\nprint('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=str(Path(__file__).resolve().parent.parent))
    assert out.returncode == 0 and "ok" in out.stdout, (out.returncode, out.stderr[-2000:])


@pytest.mark.slow
def test_dart_demos_store_the_experts_labels_and_replay_with_their_noise(tmp_path, monkeypatch, capsys):
    """`bench demos --action-noise`: the episode is executed with noise (its states leave the plain expert's),
    the stored labels are the expert's own actions (replaying them without the noise does not reach the
    stored states; --verify, which re-draws the noise, does), and a set is only extended with its own noise,
    refused before any work otherwise."""
    from bench.cli import main
    from suites.demos import DemoSet, demo_path

    name = "button-press-topdown"
    monkeypatch.setenv("ORCA_DEMOS_DIR", str(tmp_path / "plain"))
    assert main(["demos", "--task", name, "--count", "1", "--workers", "1"]) == 0
    plain = DemoSet.load(demo_path(name)).episodes[0]
    monkeypatch.setenv("ORCA_DEMOS_DIR", str(tmp_path / "dart"))
    assert main(["demos", "--task", name, "--count", "1", "--workers", "1", "--action-noise", "0.3"]) == 0
    demos = DemoSet.load(demo_path(name))
    ep = demos.episodes[0]
    assert demos.meta["action_noise"] == 0.3 and ep.seed == plain.seed
    assert not np.allclose(ep.states[50], plain.states[50])
    spec = TASKS.get(name)
    env = spec.make_env()
    try:
        env.reset(ep.seed)
        for t in range(20):
            env.step(ep.actions[t])
        assert not np.allclose(env.physics_state(), ep.states[20], atol=1e-6)
    finally:
        env.close()
    capsys.readouterr()
    assert main(["demos", "--verify", "--task", name]) == 0
    assert "ok" in capsys.readouterr().out
    before = sorted(p.name for p in (tmp_path / "dart").iterdir())
    assert main(["demos", "--task", name, "--count", "2", "--workers", "1"]) == 2
    assert "made with action noise 0.3" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "dart").iterdir()) == before


def test_verify_excuses_a_cpu_drift_only_where_the_replay_depends_on_the_cpu():
    """A replay that departs from its states is a FAIL, except on a task whose replay runs through numpy math
    (LIBERO's controller), with the checksum and simulator versions equal, the recording's float kernels
    unknown or not this machine's, and a departure that starts small: then it is a drift of this CPU."""
    import dataclasses

    from bench.provenance import REPO_ROOT
    from bench.provenance import cpu_capability
    from suites.demos import DemoSet, verify_demos, with_meta

    spec = TASKS.get("hammer")
    stored = DemoSet.load(REPO_ROOT / "data" / "demos" / "hammer.npz", verify=False)
    ep = stored.episodes[0]
    # As if recorded where the float kernels differ: the states part from this machine's after step 10.
    def recorded_with(offset):
        moved = dataclasses.replace(ep, states=np.concatenate([ep.states[:10], ep.states[10:] + offset]))
        demos = DemoSet(stored.task, [moved], {k: v for k, v in stored.meta.items() if k != "float_kernels"})
        return with_meta(demos, checksum=demos.checksum())

    demos = recorded_with(1e-4)
    r = verify_demos(spec, demos, episodes=1)
    assert not r["ok"] and r["drift_from"] == 10 and not r["cpu_drift"], "plain MuJoCo replays exactly anywhere"

    cpu_bound = type("CpuBoundHammer", (type(spec),), {"replay_depends_on_cpu": True})
    flagged = cpu_bound(**{f.name: getattr(spec, f.name) for f in dataclasses.fields(spec) if f.init})
    assert verify_demos(flagged, demos, episodes=1)["cpu_drift"]
    same_cpu = with_meta(demos, float_kernels=cpu_capability())
    assert not verify_demos(flagged, same_cpu, episodes=1)["cpu_drift"], "recorded on these kernels: no excuse"
    other_mujoco = with_meta(demos, versions={**demos.meta["versions"], "mujoco": "0.0.1"})
    r = verify_demos(flagged, other_mujoco, episodes=1)
    assert not r["cpu_drift"] and r["version_changes"]["mujoco"][0] == "0.0.1"
    assert not verify_demos(flagged, with_meta(demos, checksum="0" * 64), episodes=1)["cpu_drift"]
    jump = verify_demos(flagged, recorded_with(0.1), episodes=1)  # a drift grows out of the last bits
    assert jump["drift_from"] == 10 and not jump["cpu_drift"]
