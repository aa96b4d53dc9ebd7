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
