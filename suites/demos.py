"""Demonstration sets: generated locally by the task's expert, stored compactly, checksummed.

A demo set stores simulator states (enough to re-render frames at any size and camera), state
observations, actions, rewards and success flags of each episode, and the seed it started from.  Frames are
never stored: ``bench.frames`` re-renders them once per (camera, size) and caches them.

Files: ``data/demos/<task>.npz`` (arrays) and ``data/demos/<task>.json`` (expert settings, versions,
checksum, how many seeds were tried).  ``ORCA_DEMOS_DIR`` points elsewhere.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from bench.errors import UserError
from bench.io import arrays_checksum, save_npz, write_json
from bench.provenance import REPO_ROOT, cpu_capability, package_versions

FORMAT_VERSION = 1


def demos_dir() -> Path:
    return Path(os.environ.get("ORCA_DEMOS_DIR", REPO_ROOT / "data" / "demos"))


@dataclass
class Episode:
    seed: int
    states: np.ndarray  # (T, S) float64: physics state *before* each action
    obs: np.ndarray  # (T, D) float32: state observation before each action
    actions: np.ndarray  # (T, A) float32
    rewards: np.ndarray  # (T,) float32
    successes: np.ndarray  # (T,) bool: success flag after each action

    def __len__(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class DemoSet:
    task: str
    episodes: list[Episode]
    meta: dict = field(default_factory=dict)

    ARRAYS = ("states", "obs", "actions", "rewards", "successes")

    def arrays(self) -> dict[str, np.ndarray]:
        out = {
            "seeds": np.array([e.seed for e in self.episodes], dtype=np.int64),
            "lengths": np.array([len(e) for e in self.episodes], dtype=np.int64),
        }
        for key in self.ARRAYS:
            out[key] = np.concatenate([getattr(e, key) for e in self.episodes]) if self.episodes else np.zeros((0,))
        return out

    def checksum(self) -> str:
        return arrays_checksum(self.arrays())

    def take(self, n: int) -> "DemoSet":
        if n > len(self.episodes):
            raise UserError(
                f"task {self.task!r} has {len(self.episodes)} demonstrations, {n} were asked for",
                f"generate more with `bench demos --task {self.task} --count {n}` or lower profile.demos",
            )
        return DemoSet(self.task, self.episodes[:n], dict(self.meta))

    def save(self, path: Path, meta_path: Path | None = None) -> None:
        arrays = self.arrays()
        self.meta = {**self.meta, "task": self.task, "format": FORMAT_VERSION, "episodes": len(self.episodes),
                     "checksum": arrays_checksum(arrays)}
        save_npz(path, arrays)
        write_json(meta_path or path.with_suffix(".json"), self.meta)

    @classmethod
    def load(cls, path: Path, verify: bool = True) -> "DemoSet":
        meta_path = path.with_suffix(".json")
        if not path.exists():
            raise UserError(f"no demonstrations at {str(path)!r}",
                            f"generate them with `bench demos --task {path.stem}`")
        task = path.name.split(".")[0]  # <task>.npz or <task>.partial.npz
        fix = f"regenerate them with `bench demos --task {task} --force` (or restore the committed files with git)"
        if verify and not meta_path.exists():  # it holds the checksum: without it nothing could be checked
            raise UserError(f"demonstrations {str(path)!r} have no {meta_path.name} beside them", fix)
        try:  # a truncated or foreign file: one line naming it, never a zipfile traceback
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as e:  # noqa: BLE001 - BadZipFile, EOFError, ValueError, OSError
            raise UserError(f"cannot read demonstrations {str(path)!r}: {type(e).__name__}: {e}", fix) from e
        try:
            meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        except Exception as e:  # noqa: BLE001 - JSONDecodeError, UnicodeDecodeError, OSError
            raise UserError(f"cannot read {str(meta_path)!r}: {type(e).__name__}: {e}", fix) from e
        if not isinstance(meta, dict):
            raise UserError(f"{str(meta_path)!r} holds a {type(meta).__name__}, not the demonstrations' metadata", fix)
        missing = [k for k in ("seeds", "lengths", *cls.ARRAYS) if k not in arrays]
        if missing:
            raise UserError(f"demonstrations {str(path)!r} lack {', '.join(missing)}", fix)
        if verify and arrays_checksum(arrays) != meta.get("checksum"):
            raise UserError(f"demonstrations {str(path)!r} do not match the checksum in {meta_path.name}", fix)
        episodes, start = [], 0
        for seed, length in zip(arrays["seeds"], arrays["lengths"]):
            sl = slice(start, start + int(length))
            episodes.append(Episode(int(seed), *(arrays[k][sl] for k in cls.ARRAYS)))
            start += int(length)
        return cls(meta.get("task", path.stem), episodes, meta)


def demo_path(task: str) -> Path:
    return demos_dir() / f"{task}.npz"


def load_demos(task: str, n: int | None = None) -> DemoSet:
    demos = DemoSet.load(demo_path(task))
    return demos.take(n) if n is not None else demos


#: Seed stream of the execution noise (``action_noise``), apart from every other stream drawn from a seed.
NOISE_STREAM = 0xDA27


def execution_noise(seed: int, horizon: int, shape: tuple, sigma: float) -> np.ndarray:
    """(horizon, *shape) standard-normal draws x ``sigma`` for episode ``seed``: a function of the seed alone,
    so a replay re-draws exactly the noise the episode was executed with."""
    if not sigma:
        return np.zeros((horizon, *shape))
    return sigma * np.random.default_rng([int(seed), NOISE_STREAM]).standard_normal((horizon, *shape))


def rollout_expert(spec, env, expert, seed: int, action_noise: float = 0.0) -> Episode:
    """One expert episode from ``seed``; states are recorded before each action.

    ``action_noise`` > 0 (DART, Laskey et al. 2017): the simulator executes the expert's action plus Gaussian
    noise of that many half-widths of the action range, while the stored label is the expert's own action, so
    the demonstrations visit the states a cloned policy drifts into, labelled with the expert's correction."""
    obs = env.reset(seed)
    expert.reset(obs)
    low, high = env.action_bounds
    noise = execution_noise(seed, spec.horizon, np.shape(low), action_noise) * (high - low) / 2
    states, observations, actions, rewards, successes = [], [], [], [], []
    for t in range(spec.horizon):
        states.append(env.physics_state())
        observations.append(obs.state)
        action = np.clip(np.asarray(expert.act(obs), dtype=np.float32), low, high)
        obs, reward, info = env.step(executed_action(action, noise[t], low, high) if action_noise else action)
        actions.append(action)
        rewards.append(reward)
        successes.append(info.success)
    return Episode(seed, np.stack(states), np.stack(observations).astype(np.float32), np.stack(actions),
                   np.asarray(rewards, dtype=np.float32), np.asarray(successes, dtype=bool))


def executed_action(label: np.ndarray, noise: np.ndarray, low, high) -> np.ndarray:
    return np.clip(label + noise, low, high).astype(np.float32)


def generate_demos(spec, count: int, path: Path | None = None, start_seed: int = 0,
                   max_tries: int | None = None, progress: Callable[[str], None] | None = None,
                   on_episode: Callable[[Episode, float, bool], None] | None = None,
                   action_noise: float = 0.0) -> DemoSet:
    """Expert episodes from seeds start_seed, start_seed+1, ... until ``count`` pass the task's quality bar
    (``action_noise``: see ``rollout_expert``; recorded in the set's meta, 0 is the plain expert).

    Progress is saved after every episode (``<task>.partial.npz``), so a killed generation resumes there.
    """
    path = path or demo_path(spec.name)
    partial = path.with_name(path.stem + ".partial.npz")
    max_tries = max_tries or 4 * count + 4
    episodes: list[Episode] = []
    rejected: list[dict] = []
    next_seed = start_seed
    prev = resume_point(partial)
    if prev is not None:
        check_action_noise(spec.name, prev.meta, action_noise)
        episodes = prev.episodes
        rejected = prev.meta.get("rejected", [])
        next_seed = int(prev.meta["next_seed"])
    env = spec.make_env()
    expert = None
    t0 = time.time()
    try:
        while len(episodes) < count:
            if next_seed - start_seed >= max_tries:
                raise UserError(
                    f"expert for {spec.name!r} reached the quality bar on {len(episodes)} of {max_tries} seeds",
                    "check the expert settings in the task's config, or lower the count",
                )
            expert = expert or spec.make_expert(env)
            ep = rollout_expert(spec, env, expert, next_seed, action_noise)
            quality = spec.demo_quality(ep.rewards, ep.successes)
            kept = quality >= spec.demo_quality_bar
            if kept:
                episodes.append(ep)
            else:
                rejected.append({"seed": next_seed, "quality": quality})
            next_seed += 1
            if on_episode:
                on_episode(ep, quality, kept)
            DemoSet(spec.name, episodes, {"rejected": rejected, "next_seed": next_seed, **_noise_meta(action_noise)}).save(
                partial, partial.with_suffix(".json"))
        settings = expert.settings() if expert is not None else dict(spec.expert)
    finally:
        env.close()
    qualities = [spec.demo_quality(e.rewards, e.successes) for e in episodes]
    meta = {
        "suite": spec.suite,
        "expert": settings,
        "quality_bar": spec.demo_quality_bar,
        "quality": qualities,
        "seeds_tried": next_seed - start_seed,
        "rejected": rejected,
        **_noise_meta(action_noise),
        "versions": package_versions(),
        "float_kernels": cpu_capability(),
        "seconds": round(time.time() - t0, 1),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    demos = DemoSet(spec.name, episodes, meta)
    demos.save(path)
    for p in (partial, partial.with_suffix(".json")):
        if p.exists():
            p.unlink()
    return demos


def resume_point(partial: Path) -> "DemoSet | None":
    """The demos a killed generation saved, or None.  The episodes (.npz) and where to go on (.json) are two
    writes: a pair that does not match (a kill between them), or cannot be read, is set aside and the
    generation starts over, never resumes on a wrong seed or on edited episodes."""
    from bench.io import set_aside

    meta = partial.with_suffix(".json")
    if not partial.exists():
        if meta.exists():
            set_aside(meta, "corrupt", f"is a resume point without its {partial.name}; starting over")
        return None
    try:
        prev = DemoSet.load(partial)  # verified: the json's checksum is of these episodes
        int(prev.meta["next_seed"])
        return prev
    except (UserError, KeyError, TypeError, ValueError) as e:
        why = e.problem if isinstance(e, UserError) else f"{type(e).__name__}: {e}"
        for p in (partial, meta):
            if p.exists():
                set_aside(p, "corrupt", f"is an unusable resume point of demo generation ({why}); starting over")
        return None


def _noise_meta(action_noise: float) -> dict:
    return {"action_noise": float(action_noise)} if action_noise else {}


def check_action_noise(task: str, meta: dict, action_noise: float) -> None:
    """A set is extended or resumed only with the execution noise it was made with."""
    had = float(meta.get("action_noise", 0.0))
    if had != float(action_noise):
        raise UserError(f"the stored demos of {task!r} were made with action noise {had:g}, not {action_noise:g}",
                        f"pass --action-noise {had:g} to extend them, or --force to generate the set anew")


#: A CPU drift starts in the last bits: the first state past ``atol`` is at most this far off (measured on an
#: AVX2 CPU: 8e-6 on libero-study-1, 3e-4 on living-1, where a grasp's contact takes 1e-6 to that in one
#: step); a larger first departure, or one at the first step, is not excused.
DRIFT_ONSET_MAX = 1e-3
#: Packages whose version decides a replay: a difference is a drift of the simulator, never excused.
REPLAY_PACKAGES = ("mujoco", "dm-control", "metaworld", "gymnasium-robotics", "robosuite", "libero", "numpy")


def verify_demos(spec, demos: DemoSet, episodes: int | None = None, atol: float = 1e-6) -> dict:
    """Replay each stored seed with the actions it executed (stored labels, plus the re-drawn execution noise
    of a DART set) and compare the simulator states reached.

    ``ok``: every state within ``atol``.  ``cpu_drift``: not ok, but only because this CPU's float kernels
    are not the recording machine's, on a task whose replay depends on them (``TaskSpec.replay_depends_on_cpu``),
    with the checksum and the simulator's package versions equal; ``drift_from`` is the first step past
    ``atol``, and the state there must be off by at most ``DRIFT_ONSET_MAX`` (a drift grows out of the last
    bits; a code change jumps).  Demos that record their ``float_kernels`` and match this machine's get no
    such excuse: the committed LIBERO sets record AVX512, on which they replay exactly."""
    env = spec.make_env()
    worst, drift_from, first_error = 0.0, None, 0.0
    sigma = float(demos.meta.get("action_noise", 0.0))
    try:
        low, high = env.action_bounds
        for ep in demos.episodes[: episodes or len(demos.episodes)]:
            env.reset(ep.seed)
            noise = execution_noise(ep.seed, len(ep), np.shape(low), sigma) * (high - low) / 2
            for t in range(len(ep)):
                err = float(np.max(np.abs(env.physics_state() - ep.states[t])))
                if err > atol and drift_from is None:
                    drift_from, first_error = t, err
                worst = max(worst, err)
                env.step(executed_action(ep.actions[t], noise[t], low, high) if sigma else ep.actions[t])
    finally:
        env.close()
    checksum_ok = demos.meta.get("checksum") == demos.checksum()
    now = package_versions()
    then = demos.meta.get("versions") or {}
    # Packages the recording names (older demo files predate robosuite's entry; MetaWorld's never needed it).
    version_changes = {k: (then[k], now.get(k)) for k in REPLAY_PACKAGES if k in then and then[k] != now.get(k)}
    recorded, here = demos.meta.get("float_kernels"), cpu_capability()
    ok = worst <= atol
    # Last bits amplified by contacts grow out of the tolerance step by step; changed code jumps past it.
    gradual = drift_from is not None and drift_from > 0 and first_error <= DRIFT_ONSET_MAX
    cpu_drift = (not ok and type(spec).replay_depends_on_cpu and checksum_ok and not version_changes
                 and recorded != here and gradual)
    return {"task": spec.name, "max_state_error": worst, "ok": ok, "checksum_ok": checksum_ok,
            "drift_from": drift_from, "drift_onset_error": first_error, "cpu_drift": cpu_drift,
            "version_changes": version_changes,
            "float_kernels": {"recorded": recorded, "here": here}}


def with_meta(demos: DemoSet, **extra) -> DemoSet:
    return dataclasses.replace(demos, meta={**demos.meta, **extra})
