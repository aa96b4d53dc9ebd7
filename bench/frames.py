"""Frames of demonstrations, re-rendered from stored simulator states once per (camera, size) and cached."""
from __future__ import annotations

import numpy as np

from bench.cache import DiskCache
from bench.provenance import package_versions
from suites.demos import DemoSet, Episode
from suites.render import RENDER_SETTINGS


def frames_key(spec, episode: Episode, size: int) -> dict:
    from bench.io import arrays_checksum

    key = {
        "task": spec.name, "seed": episode.seed, "states": arrays_checksum({"s": episode.states}),
        "camera": spec.camera, "orientation": spec.orientation, "size": size, "render": RENDER_SETTINGS,
        "mujoco": package_versions()["mujoco"],
    }
    if getattr(episode, "images", None) is not None:  # imported frames are the content (bench/demo_source.py)
        key["images"] = arrays_checksum({"images": episode.images})
    return key


def render_episode(spec, env, episode: Episode, size: int) -> np.ndarray:
    """Reset to the episode's seed (re-applies per-episode model edits), then render each stored state."""
    if getattr(episode, "images", None) is not None:  # imported demos carry their own frames
        return episode.images
    env.reset(episode.seed)
    frames = np.empty((len(episode), size, size, 3), dtype=np.uint8)
    for t, state in enumerate(episode.states):
        env.set_physics_state(state)
        frames[t] = env.render(size)
    return frames


def demo_frames(spec, demos: DemoSet, size: int, cache: DiskCache | None = None,
                progress: bool = False) -> np.ndarray:
    """(sum of episode lengths, size, size, 3) uint8, in the demo set's order."""
    cache = cache or DiskCache("frames")
    env = None
    out = []
    try:
        episodes = demos.episodes
        if progress:
            from bench.progress import track

            episodes = track(episodes, f"frames {spec.name}", unit="demo")
        for ep in episodes:
            def compute(ep=ep):
                nonlocal env
                env = env or spec.make_env()
                return render_episode(spec, env, ep, size)

            images = getattr(ep, "images", None)
            shape = images.shape if images is not None else (len(ep), size, size, 3)
            out.append(cache.get_or_compute_array(frames_key(spec, ep, size), compute, shape=shape, dtype=np.uint8))
    finally:
        if env is not None:
            env.close()
    return np.concatenate(out)
