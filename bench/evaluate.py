"""Online evaluation in the simulator: fixed seeded start states, deterministic actions, parallel workers.

Episode i of every evaluation starts from seed ``profile.eval_seed + i``, so all evaluations (and all
methods) see the same start states.  Within a process, episodes step in lockstep so the encoder runs on
a batch of frames; across processes, episodes are split among ``workers`` spawned workers, each with its
own simulators and renderers, that rebuild the agent from its config and load the trained state.  The
simulators are kept for the run's evaluations (``EnvPool``).  Evaluation never reads demonstration files.
"""
from __future__ import annotations

import concurrent.futures as cf
import time
import multiprocessing as mp
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.data import frame_features
from bench.device import module_device, to_device
from bench.precision import autocast, device_type


@dataclass(frozen=True)
class AgentSpec:
    """Enough to rebuild an agent in another process."""

    task: str
    method: str
    seed: int
    profile: str
    overrides: dict
    feature_shape: tuple
    action_dim: int
    condition_extra: dict = dataclasses.field(default_factory=dict)


def _no_demo_frames():
    raise RuntimeError("evaluation never reads demonstrations; a condition needed demo frames in a worker "
                       "(its per-task state should have come from its cache or the trained state)")


def rebuild_agent(spec: AgentSpec):
    from bench.build import build_agent, build_condition, build_encoder, resolve_run

    cfg = resolve_run(spec.task, spec.method, spec.seed, spec.profile, spec.overrides, check_weights=False)
    encoder = build_encoder(cfg)
    condition = build_condition(cfg, encoder, _no_demo_frames, extra=spec.condition_extra)
    return cfg, build_agent(cfg, encoder, condition, spec.feature_shape, spec.action_dim)


def _raw_inputs(uses_pixels: bool, envs, observations, size: int) -> torch.Tensor:
    if uses_pixels:
        return torch.from_numpy(np.stack([env.render(size) for env in envs]))
    return torch.from_numpy(np.stack([o.state for o in observations])).float()


class EnvPool:
    """One task's simulators, made on first use and kept for every evaluation of a run.

    Making one with its first frame's renderer costs 0.2-1.2 s (LIBERO: about 5 s), where a reset costs
    milliseconds; a used simulator reset from a seed runs the same episode, frame for frame, as a fresh one
    (tests/test_suites.py), so keeping them changes no result.  The price is memory held through training:
    a batch of 5 holds about 80 MB on DMC, 0.5 GB on Adroit, 0.8 GB on MetaWorld, 2.1 GB on LIBERO."""

    def __init__(self, task):
        self.task = task
        self._envs: list = []

    def take(self, k: int) -> list:
        while len(self._envs) < k:
            self._envs.append(self.task.make_env())
        return self._envs[:k]

    def close(self) -> None:
        for env in self._envs:
            env.close()
        self._envs.clear()


@torch.no_grad()
def run_episodes(agent, task, profile, uses_pixels: bool, seeds: list[int], video_episodes: int = 0,
                 video_size: int = 256, progress: str = "", pool: EnvPool | None = None) -> list[dict[str, Any]]:
    """One lockstep batch of episodes, on simulators from ``pool`` (made here and closed after when None)."""
    agent.eval()
    own = pool is None
    pool = EnvPool(task) if own else pool
    try:
        envs = pool.take(len(seeds))
        observations = [env.reset(s) for env, s in zip(envs, seeds)]
        k, horizon, h = len(seeds), profile.eval_horizon_for(task), profile.history
        rewards = np.zeros((k, horizon), dtype=np.float64)
        successes = np.zeros((k, horizon), dtype=bool)
        videos: list[list[np.ndarray]] = [[] for _ in range(min(video_episodes, k))]
        history = None
        model_seconds = 0.0
        device = module_device(agent.policy)  # the lockstep batch goes there as one encoder batch
        steps = range(horizon)
        if progress:
            from bench.progress import track

            steps = track(steps, progress, unit="step")
        for t in steps:
            raw = _raw_inputs(uses_pixels, envs, observations, profile.image_size)  # rendered on the CPU
            t0 = time.perf_counter()
            with autocast(profile.precision, device_type(agent.encoder)):
                feats = frame_features(agent.encoder, agent.condition, to_device(raw, device)).float()
            if history is None:  # frames before the start repeat the first frame
                history = feats[:, None].repeat(1, h, *([1] * (feats.dim() - 1)))
            else:
                history = torch.cat([history[:, 1:], feats[:, None]], dim=1)
            proprio = to_device(torch.from_numpy(np.stack([o.proprio for o in observations])).float(), device)
            # The step's one device -> host read: the simulator needs the actions (timed with the model).
            actions = agent.policy(history, proprio).cpu().numpy()
            model_seconds += time.perf_counter() - t0
            for i, env in enumerate(envs):
                if i < len(videos):
                    videos[i].append(env.render(video_size))
                observations[i], rewards[i, t], info = env.step(actions[i])
                successes[i, t] = info.success
    finally:
        if own:
            pool.close()
    out = []
    for i, seed in enumerate(seeds):
        out.append({
            "seed": int(seed),
            "metric": task.episode_metric(rewards[i], successes[i]),
            "return": float(rewards[i].sum()),
            "success_steps": int(successes[i].sum()),
            "success_final": bool(successes[i, -1]),
            "_model_ms_per_frame": 1000.0 * model_seconds / (horizon * k),
        })
        if i < len(videos):
            out[-1]["_video"] = np.stack(videos[i])
    return out


# -- worker processes --------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _init_worker(spec: AgentSpec) -> None:
    import os

    from bench.procs import die_with_parent

    die_with_parent()
    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")
    cfg, agent = rebuild_agent(spec)
    _WORKER.update(cfg=cfg, agent=agent, pool=EnvPool(cfg.task))


def _worker_run(state: dict, seeds: list[int], video_episodes: int) -> list[dict]:
    cfg, agent = _WORKER["cfg"], _WORKER["agent"]
    agent.load_trainable_state(state)
    return run_episodes(agent, cfg.task, cfg.profile, type(cfg.encoder).uses_pixels, seeds, video_episodes,
                        pool=_WORKER["pool"])


class Evaluator:
    """Evaluates the live agent; with ``workers`` > 1, in a pool of spawned processes kept for the run.
    Inline episodes run on the evaluator's own simulators (``envs``), closed with it."""

    def __init__(self, agent, cfg, agent_spec: AgentSpec | None = None, workers: int = 1, progress: bool = False):
        self.agent, self.cfg, self.workers = agent, cfg, max(1, int(workers))
        self.progress = progress
        self.envs = EnvPool(cfg.task)
        self.last_ms_per_frame = float("nan")
        self._spec = agent_spec
        self._pool: cf.ProcessPoolExecutor | None = None

    def seeds(self, episodes: int) -> list[int]:
        return [self.cfg.profile.eval_seed + i for i in range(episodes)]

    def __call__(self, episodes: int, video_episodes: int = 0) -> list[dict]:
        results = self._run(episodes, video_episodes)
        ms = [r.pop("_model_ms_per_frame") for r in results]
        self.last_ms_per_frame = sum(ms) / len(ms)
        return results

    def _run(self, episodes: int, video_episodes: int) -> list[dict]:
        seeds = self.seeds(episodes)
        b = max(1, self.cfg.profile.eval_batch)
        groups = [seeds[i:i + b] for i in range(0, len(seeds), b)]
        videos = [max(0, min(len(g), video_episodes - i * b)) for i, g in enumerate(groups)]
        uses_pixels = type(self.cfg.encoder).uses_pixels
        if self.workers == 1 or len(groups) == 1:
            label = f"eval {self.cfg.task.name}/{self.cfg.method.name}" if self.progress else ""
            return [r for i, (g, v) in enumerate(zip(groups, videos))
                    for r in run_episodes(self.agent, self.cfg.task, self.cfg.profile, uses_pixels, g, v,
                                          progress=label and f"{label} ({i + 1}/{len(groups)})", pool=self.envs)]
        if self._pool is None:
            self._pool = cf.ProcessPoolExecutor(min(self.workers, len(groups)), mp_context=mp.get_context("spawn"),
                                                initializer=_init_worker, initargs=(self._spec,))
        # A CPU copy for the spawned workers (a CUDA tensor would travel as an IPC handle).
        state = {k: v.detach().to("cpu", copy=True) for k, v in self.agent.trainable_state().items()}
        futures = [self._pool.submit(_worker_run, state, g, v) for g, v in zip(groups, videos)]
        return [r for f in futures for r in f.result()]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
        self.envs.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_video(path: Path, frames: np.ndarray, fps: int = 30) -> Path:
    import imageio.v2 as imageio

    from bench.io import atomic_path

    with atomic_path(path) as tmp:
        writer = imageio.get_writer(str(tmp), format="FFMPEG", fps=fps, codec="libx264", macro_block_size=1)
        for frame in frames:
            writer.append_data(frame)
        writer.close()
    return path
