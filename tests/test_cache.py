"""The disk cache: values round-trip, and workers that need one entry at once compute it once."""
from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
import torch

from bench.cache import DiskCache


def test_values_round_trip_and_count_hits(tmp_path):
    cache = DiskCache("t", root=tmp_path)
    calls = []
    make = lambda: calls.append(1) or np.arange(6, dtype=np.uint8).reshape(2, 3)  # noqa: E731
    first = cache.get_or_compute_array({"k": 1}, make)
    again = cache.get_or_compute_array({"k": 1}, make)
    assert np.array_equal(first, again) and len(calls) == 1 and (cache.hits, cache.misses) == (1, 1)
    t = cache.get_or_compute_tensor({"k": 2}, lambda: torch.ones(3))
    assert torch.equal(cache.get_or_compute_tensor({"k": 2}, lambda: torch.zeros(3)), t)


def _slow_compute(root: str, marker_dir: str, barrier) -> list[int]:
    cache = DiskCache("t", root=Path(root))
    barrier.wait()  # both processes ask for the entry at the same moment

    def compute():
        (Path(marker_dir) / f"computed-{mp.current_process().pid}").touch()
        time.sleep(0.5)
        return np.full(4, 7, dtype=np.int64)

    return cache.get_or_compute_array({"shared": True}, compute).tolist()


def test_concurrent_workers_compute_an_entry_once(tmp_path):
    ctx = mp.get_context("spawn")
    markers = tmp_path / "markers"
    markers.mkdir()
    with ctx.Manager() as manager:
        barrier = manager.Barrier(2)
        with ctx.Pool(2) as pool:
            results = pool.starmap(_slow_compute, [(str(tmp_path), str(markers), barrier)] * 2)
    assert results == [[7, 7, 7, 7]] * 2
    assert len(list(markers.iterdir())) == 1, "the second worker waited for the first one's value"


def test_sd_methods_share_the_cached_vae_latents(tmp_path):
    """Static SD features computed from the cached VAE stage equal the direct computation, and a second
    method on the same frames reads that stage instead of running the VAE again."""
    from bench.build import build_condition, build_encoder, resolve_run
    from bench.data import _chunked, _static_features, frame_features

    frames = torch.randint(0, 256, (5, 64, 64, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    cache = DiskCache("features", root=tmp_path)
    key = {"frames": "synthetic", "stage": "encoder.prepare"}
    outs = {}
    for method in ("scr", "text-simple"):
        cfg = resolve_run("hammer", method, 0, "tiny")
        encoder = build_encoder(cfg)
        condition = build_condition(cfg, encoder, lambda: frames, cache_dir=str(tmp_path / "cond"))
        assert encoder.caches_prepared and condition.static
        outs[method] = _static_features(encoder, condition, frames, cache, key)
        direct = _chunked(lambda x: frame_features(encoder, condition, x), frames)
        assert torch.allclose(outs[method], direct, atol=1e-5), method
    assert (cache.misses, cache.hits) == (1, 1)  # the VAE ran once for both methods
    assert not torch.allclose(outs["scr"], outs["text-simple"])  # the condition still matters


def test_vae_latents_of_another_dtype_are_recomputed_not_built_on(tmp_path, capsys):
    """The shared VAE stage is checked as the features are: float16 latents (a cache copied from another
    precision) would make features that look right and give another result."""
    from bench.build import build_condition, build_encoder, resolve_run
    from bench.data import _static_features

    frames = torch.randint(0, 256, (5, 64, 64, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    cfg = resolve_run("hammer", "scr", 0, "tiny")
    encoder = build_encoder(cfg)
    condition = build_condition(cfg, encoder, lambda: frames, cache_dir=str(tmp_path / "cond"))
    cache = DiskCache("features", root=tmp_path)
    key = {"frames": "synthetic", "stage": "encoder.prepare"}
    with torch.no_grad():
        first = encoder.prepare(frames[:1])
    like = {"shape": (5, *first.shape[1:]), "dtype": first.dtype}
    clean = _static_features(encoder, condition, frames, cache, key, prepared_like=like)
    path = cache.path(key, ".pt")
    torch.save(torch.load(path, weights_only=True).half(), path)
    again = DiskCache("features", root=tmp_path)
    assert torch.equal(_static_features(encoder, condition, frames, again, key, prepared_like=like), clean)
    assert again.healed == [str(path)] and "has dtype torch.float16" in capsys.readouterr().err


def test_an_unreadable_entry_is_set_aside_reported_and_recomputed(tmp_path, capsys):
    cache = DiskCache("t", root=tmp_path)
    arr = cache.get_or_compute_array({"k": 1}, lambda: np.arange(1000, dtype=np.int64))
    ten = cache.get_or_compute_tensor({"k": 2}, lambda: torch.arange(1000.0))
    for key, suffix in (({"k": 1}, ".npy"), ({"k": 2}, ".pt")):
        path = cache.path(key, suffix)
        path.write_bytes(path.read_bytes()[:100])  # truncated (a full disk, a partial copy)
    fresh = DiskCache("t", root=tmp_path)
    assert np.array_equal(fresh.get_or_compute_array({"k": 1}, lambda: np.arange(1000, dtype=np.int64)), arr)
    assert torch.equal(fresh.get_or_compute_tensor({"k": 2}, lambda: torch.arange(1000.0)), ten)
    assert (fresh.misses, fresh.hits, len(fresh.healed)) == (2, 0, 2)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("unreadable cache entry" in line for line in err)
    assert str(cache.path({"k": 1}, ".npy")) in err[0] and str(cache.path({"k": 2}, ".pt")) in err[1]
    assert len(list(tmp_path.glob("t/*.corrupt-*"))) == 2  # kept for inspection, never read again
    again = DiskCache("t", root=tmp_path)
    again.get_or_compute_tensor({"k": 2}, lambda: torch.zeros(1))
    assert (again.hits, again.misses) == (1, 0)  # healed for good


def test_an_entry_that_reads_as_something_else_is_recomputed(tmp_path, capsys):
    """A file overwritten with other contents loads fine; what its caller expects (shape, dtype, kind)
    catches it, and a killed writer's temporary goes with the recompute."""
    cache = DiskCache("t", root=tmp_path)
    frames = lambda: np.zeros((6, 4, 4, 3), np.uint8)  # noqa: E731
    cache.get_or_compute_array({"k": 1}, frames, shape=(6, 4, 4, 3), dtype=np.uint8)
    cache.get_or_compute_tensor({"k": 2}, lambda: torch.ones(6, 2), shape=(6, ...), dtype=torch.float32)
    np.save(cache.path({"k": 1}, ".npy"), np.zeros((5, 4, 4, 3), np.uint8))  # a frame short
    torch.save(torch.ones(6, 2, dtype=torch.float16), cache.path({"k": 2}, ".pt"))
    torch.save({"x": 1}, cache.path({"k": 3}, ".pt"))
    leftover = cache.path({"k": 1}, ".npy").with_name(f".{cache.path({'k': 1}, '.npy').name}.abc123.tmp.npy")
    leftover.write_bytes(b"half")
    fresh = DiskCache("t", root=tmp_path)
    assert fresh.get_or_compute_array({"k": 1}, frames, shape=(6, 4, 4, 3), dtype=np.uint8).shape == (6, 4, 4, 3)
    assert fresh.get_or_compute_tensor({"k": 2}, lambda: torch.ones(6, 2), shape=(6, ...),
                                       dtype=torch.float32).dtype == torch.float32
    assert torch.equal(fresh.get_or_compute_tensor({"k": 3}, lambda: torch.zeros(2)), torch.zeros(2))
    assert (fresh.misses, fresh.hits, len(fresh.healed)) == (3, 0, 3)
    err = capsys.readouterr().err
    assert "has shape (5, 4, 4, 3), where (6, 4, 4, 3) is expected" in err
    assert "has dtype torch.float16, where torch.float32 is expected" in err and "holds a dict" in err
    assert not leftover.exists()
    again = DiskCache("t", root=tmp_path)
    again.get_or_compute_tensor({"k": 2}, lambda: torch.zeros(1), shape=(6, ...), dtype=torch.float32)
    assert (again.hits, again.misses) == (1, 0)


def test_expected_shapes_take_wildcards():
    from bench.cache import mismatch

    x = np.zeros((4, 3, 2))
    assert mismatch(x, np.ndarray, (4, None, 2), None) is None
    assert mismatch(x, np.ndarray, (4, ...), x.dtype) is None
    assert mismatch(x, np.ndarray, (4, 3), None) is not None  # a missing dimension
    assert mismatch(x, np.ndarray, (5, ...), None) is not None
    assert mismatch(x, np.ndarray, (4, 3, 2, ...), None) is None


def _read_corrupt(root: str, marker_dir: str, barrier) -> list[int]:
    cache = DiskCache("t", root=Path(root))
    barrier.wait()

    def compute():
        (Path(marker_dir) / f"computed-{mp.current_process().pid}").touch()
        time.sleep(0.3)
        return np.full(4, 7, dtype=np.int64)

    return cache.get_or_compute_array({"shared": True}, compute).tolist()


def test_workers_that_meet_a_corrupt_entry_at_once_heal_it_once(tmp_path):
    cache = DiskCache("t", root=tmp_path)
    cache.get_or_compute_array({"shared": True}, lambda: np.full(4, 7, dtype=np.int64))
    path = cache.path({"shared": True}, ".npy")
    path.write_bytes(path.read_bytes()[:60])
    ctx = mp.get_context("spawn")
    markers = tmp_path / "markers"
    markers.mkdir()
    with ctx.Manager() as manager:
        barrier = manager.Barrier(2)
        with ctx.Pool(2) as pool:
            results = pool.starmap(_read_corrupt, [(str(tmp_path), str(markers), barrier)] * 2)
    assert results == [[7, 7, 7, 7]] * 2
    assert len(list(markers.iterdir())) == 1 and len(list(tmp_path.glob("t/*.corrupt-*"))) == 1


def test_feature_keys_hold_the_frame_key():
    """A changed orientation (or camera, MuJoCo version, ...) re-renders frames, so it must also change
    the features computed from them."""
    import dataclasses

    from bench.build import resolve_run
    from bench.data import frames_set_key
    from suites.demos import load_demos

    cfg = resolve_run("hammer", "scr", 0, "tiny")
    demos = load_demos("hammer", 2)
    flipped = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, orientation="flipud"))
    other_camera = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, camera="topview"))
    keys = [frames_set_key(c, demos) for c in (cfg, flipped, other_camera)]
    assert keys[0] != keys[1] and keys[0] != keys[2]
    assert frames_set_key(resolve_run("hammer", "scr", 1, "tiny"), demos) == keys[0]  # not the run seed


def test_vae_latents_are_keyed_on_what_the_vae_sees():
    """Timestep and layer ablations (and conditions) share the SD latents of a frame; the VAE's input
    size does not."""
    from bench.build import build_encoder, resolve_run
    from bench.data import encoder_key, prepare_key
    from bench.io import stable_hash

    probe = torch.zeros(1, 64, 64, 3, dtype=torch.uint8)
    # Built twice (a layer ablation could build another U-Net); other settings do not change the modules.
    built = {m: build_encoder(resolve_run("hammer", m, 0, "tiny")) for m in ("scr", "orca-down1")}

    def key(method, overrides=None):
        cfg = resolve_run("hammer", method, 0, "tiny", overrides)
        return stable_hash(prepare_key(cfg, encoder_key(cfg, built.get(method, built["scr"]), probe)))

    shared = {key(m) for m in ("scr", "orca", "orca-t100", "orca-down1")}
    assert len(shared) == 1
    assert key("scr", {"encoder.image_size": 32}) not in shared
    assert key("scr", {"encoder.noise": "per-frame"}) in shared  # the noise comes after the VAE


def test_condition_features_are_keyed_on_the_frames_and_the_condition_alone():
    """ORCA's visual-prompt features (DINOv2 per frame) do not depend on the SD encoder's timestep or
    layers: its ablations share them; another visual encoder does not."""
    from bench.build import build_condition, build_encoder, resolve_run
    from bench.data import condition_prepare_key
    from bench.io import stable_hash

    probe = torch.zeros(1, 64, 64, 3, dtype=torch.uint8)
    frames_id = {"task": "hammer", "episodes": ["synthetic"]}
    encoder = build_encoder(resolve_run("hammer", "scr", 0, "tiny"))

    def key(method):
        cfg = resolve_run("hammer", method, 0, "tiny")
        condition = build_condition(cfg, encoder, lambda: probe)
        return stable_hash(condition_prepare_key(cfg, condition, frames_id, probe))

    assert key("orca") == key("orca-t100") == key("orca-down1")
    assert key("orca-siglip") != key("orca")


class Marker:  # an importable class, so it pickles: what a file of pickled objects holds
    pass


def test_an_entry_holding_pickled_objects_is_recomputed_without_advice_to_unpickle_it(tmp_path, capsys):
    """numpy's and torch's errors on a file of pickled objects advise loading it unsafely; the heal message says
    what the file is instead, and the file is never unpickled."""
    cache = DiskCache("t", root=tmp_path)
    cache.path({"k": 1}, ".npy").parent.mkdir(parents=True)
    np.save(cache.path({"k": 1}, ".npy"), np.array([Marker()], dtype=object), allow_pickle=True)
    torch.save({"x": Marker()}, cache.path({"k": 2}, ".pt"))
    cache.path({"k": 3}, ".npy").write_bytes(__import__("pickle").dumps(np.zeros(3)))  # a raw pickle, named .npy
    assert np.array_equal(cache.get_or_compute_array({"k": 1}, lambda: np.ones(2)), np.ones(2))
    assert torch.equal(cache.get_or_compute_tensor({"k": 2}, lambda: torch.ones(2)), torch.ones(2))
    assert np.array_equal(cache.get_or_compute_array({"k": 3}, lambda: np.ones(2)), np.ones(2))
    err = capsys.readouterr().err
    assert err.count("it holds pickled objects, which orca-bench never unpickles") == 3, err
    assert "trust" not in err and "weights_only" not in err and "allow_pickle" not in err
