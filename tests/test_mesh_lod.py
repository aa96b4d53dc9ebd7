"""Decimated render copies of MetaWorld models (suites/mesh_lod.py): small frames stay close to the full
model's, follow the simulator, and large frames still come from the simulator's own model."""
from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from bench.registry import TASKS  # noqa: E402
from suites import mesh_lod  # noqa: E402
from suites.render import RENDER_SETTINGS, CameraFrames, Renderer  # noqa: E402

SMALL = 64
# Measured mean abs difference LOD vs full at 64 px: 0.8-1.05 grey levels over the five tasks; ten random
# steps of the arm change the full frame by ~4.8, meshes 3 cm off by ~8.
CLOSE = 2.0
BUDGET = RENDER_SETTINGS["mesh_lod"]["max_faces"]


def mean_abs_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


@pytest.fixture(scope="module")
def hammer():
    env = TASKS.get("hammer").make_env()
    raw = env.raw
    full = CameraFrames(raw.model, raw.data, env.spec.camera, env.spec.orientation)  # the previous path
    yield env, full
    full.close()
    env.close()


def random_steps(env, n: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    low, high = env.action_bounds
    for _ in range(n):
        env.step(rng.uniform(low, high).astype(np.float32))


def test_decimation_respects_budget_and_drops_bad_faces():
    # A finely tessellated sphere: 2 * 60 * 30 triangles.
    th, ph = np.meshgrid(np.linspace(0, np.pi, 31), np.linspace(0, 2 * np.pi, 61), indexing="ij")
    verts = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    idx = np.arange(31 * 61).reshape(31, 61)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    v, f, cells = mesh_lod.decimate(verts, faces, 400)
    assert 100 < len(f) <= 400 and cells > 1
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0]))
    assert len(np.unique(np.sort(f, axis=1), axis=0)) == len(f)
    assert f.min() == 0 and f.max() == len(v) - 1  # every vertex used
    v2, f2, _ = mesh_lod.decimate(verts, faces, 400)
    np.testing.assert_array_equal(v, v2)
    np.testing.assert_array_equal(f, f2)


def test_render_model_keeps_structure_and_cuts_faces(hammer):
    env, _ = hammer
    sim = env.raw.model
    lod = mesh_lod.render_model(env.raw.fullpath, BUDGET)
    for size in ("nq", "nbody", "ngeom", "nmocap", "nsite", "nmesh"):
        assert getattr(lod, size) == getattr(sim, size), size
    big = sim.mesh_facenum > BUDGET
    assert big.any() and np.all(lod.mesh_facenum[big] <= BUDGET)
    np.testing.assert_array_equal(lod.mesh_facenum[~big], sim.mesh_facenum[~big])
    assert lod.mesh_facenum.sum() < sim.mesh_facenum.sum() / 5
    # The hammer's nail has a textured material: never a decimation candidate.
    assert not mesh_lod._decimatable(sim, mujoco.mj_name2id(sim, mujoco.mjtObj.mjOBJ_MESH, "nail"))
    other = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><freejoint/><geom size='.1'/></body>"
                                          "</worldbody></mujoco>")
    with pytest.raises(ValueError, match="does not match"):
        mesh_lod.check_same_structure(other, lod)


def test_world_space_check_catches_misplaced_meshes(hammer, monkeypatch):
    env, _ = hammer
    # Forget to undo MuJoCo's compile-time re-centring: the decimated meshes land elsewhere.
    monkeypatch.setattr(mesh_lod, "_quat_rotate", lambda quat, v: v)
    with pytest.raises(ValueError, match="off its original"):
        mesh_lod.render_model.__wrapped__(env.raw.fullpath, BUDGET)


def test_small_frame_close_to_full_and_misplacement_is_not(hammer):
    env, full = hammer
    env.reset(0)
    lod_frame, full_frame = env.render(SMALL), full.render(SMALL)
    assert env._frames.uses_lod(SMALL)
    assert mean_abs_diff(lod_frame, full_frame) < CLOSE
    # The same render copy with its meshes 3 cm off must fail the same threshold.
    view = env._frames._lod
    r = Renderer(view.model, view.data, SMALL, env.spec.camera, env.spec.orientation)
    try:
        view.sync()
        view.data.geom_xpos[view._mesh] += [0.0, 0.0, 0.03]
        assert mean_abs_diff(r.render(), full_frame) > 2 * CLOSE
    finally:
        r.close()


def test_frames_follow_the_simulator(hammer):
    env, full = hammer
    env.reset(1)
    start = env.render(SMALL)
    random_steps(env, 10)
    state = env.physics_state()
    moved_full, moved_lod = full.render(SMALL), env.render(SMALL)
    np.testing.assert_array_equal(env.physics_state(), state)  # rendering leaves the simulator alone
    assert mean_abs_diff(moved_lod, moved_full) < CLOSE
    assert mean_abs_diff(start, moved_full) > 1.5 * CLOSE  # the arm did move
    # Placing decimated geoms on the simulator's bodies agrees with the render copy's own kinematics.
    view = env._frames._lod
    d = mujoco.MjData(view.model)
    d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = view.data.qpos, view.data.mocap_pos, view.data.mocap_quat
    mujoco.mj_kinematics(view.model, d)
    np.testing.assert_allclose(view.data.geom_xpos, d.geom_xpos, atol=1e-9)
    np.testing.assert_allclose(view.data.geom_xmat, d.geom_xmat, atol=1e-9)


def test_undecimated_copy_is_bitwise_the_full_frame(hammer, monkeypatch):
    """With nothing to decimate, the mirrored copy must reproduce the simulator's frame exactly, also
    right after reset, where MetaWorld leaves the data one mj_forward behind its model edits."""
    env, full = hammer
    monkeypatch.setitem(RENDER_SETTINGS, "mesh_lod", {**RENDER_SETTINGS["mesh_lod"], "max_faces": 10**9,
                                                      "quality": {}})
    raw = env.raw
    frames = CameraFrames(raw.model, raw.data, env.spec.camera, env.spec.orientation, lod_xml=raw.fullpath)
    try:
        env.reset(2)
        np.testing.assert_array_equal(frames.render(SMALL), full.render(SMALL))
        random_steps(env, 3)
        np.testing.assert_array_equal(frames.render(SMALL), full.render(SMALL))
    finally:
        frames.close()


def test_large_frames_are_the_full_render_path(hammer):
    env, full = hammer
    env.reset(3)
    random_steps(env, 2)
    size = 2 * RENDER_SETTINGS["mesh_lod"]["max_size"]
    assert not env._frames.uses_lod(size)
    np.testing.assert_array_equal(env.render(size), full.render(size))


def test_render_model_is_cached_and_copied(hammer):
    env, _ = hammer
    path = env.raw.fullpath
    first = mesh_lod.render_model(path, BUDGET)
    hits = mesh_lod.render_model.cache_info().hits
    view = mesh_lod.LodView(env.raw.model, env.raw.data, path, BUDGET)
    assert mesh_lod.render_model.cache_info().hits == hits + 1
    assert mesh_lod.render_model(path, BUDGET) is first
    assert view.model is not first  # a private copy: syncing one env's state leaves the shared model alone
    view.model.geom_rgba[0] = [0.1, 0.2, 0.3, 0.4]
    assert not np.allclose(first.geom_rgba[0], [0.1, 0.2, 0.3, 0.4])
