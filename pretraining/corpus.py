"""The pretraining corpus: frames of all twelve tasks with their simulator states and grounded captions.

Rollouts are neither the behaviour-cloning demonstrations nor evaluation starts:
* MetaWorld: the scripted expert with Gaussian action noise (a different scale per rollout) and segments of
  uniform random actions, from reset seeds ``CORPUS_SEED + r`` (demos use seeds < 1,000, evaluation starts
  ``eval_seed + i`` = 100,000 + i);
* DMC and Adroit (whose experts are planners, minutes per episode): every fourth rollout resets from a corpus
  seed and replays a demonstration's actions open loop with noise (the body drifts off, falls, flails); the
  others branch off a demonstration at a random step and continue with noisy, partly random actions, so
  near-expert poses are seen too.  The first ``BRANCH_SKIP`` steps of a branch are dropped: no corpus frame
  is a demonstration frame.
Every ``FRAME_EVERY``-th step is kept.  The last ``HELD_OUT`` of each task's rollouts are held out (probe
validation and test; recipes never train on them).  Regenerated deterministically by ``bench pretrain
corpus`` (or on first use) and cached; nothing of it is committed.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from bench.cache import DiskCache
from bench.provenance import package_versions
from suites.render import RENDER_SETTINGS

VERSION = 1
CORPUS_SEED = 500_000
FRAME_EVERY = 2
BRANCH_SKIP = 10
#: Fraction of each task's rollouts held out (at least 3): the first third of them validate probes, the rest test.
HELD_OUT = 0.15
#: (rollouts, steps per rollout) per suite; Adroit per task (horizons 100 and 200).
PLAN = {"dmc": (40, 80), "metaworld": (12, 250), "pen": (30, 100), "relocate": (15, 200)}
TASK_NAMES = ("walker-stand", "walker-walk", "reacher-easy", "cheetah-run", "finger-spin", "assembly", "bin-picking",
              "button-press-topdown", "drawer-open", "hammer", "pen", "relocate")


@dataclass
class TaskCorpus:
    task: str
    frames: np.ndarray  # (N, S, S, 3) uint8
    states: np.ndarray  # (N, P) float64 physics states
    obs: np.ndarray  # (N, D) float32 state observations (the probe's targets)
    rollout: np.ndarray  # (N,) int
    captions: list[list[str]]  # per frame: [text-simple name, Table G caption, state phrase]

    def split(self, part: str) -> np.ndarray:
        """Frame indices of ``train`` (recipes), ``val`` (probe alpha) or ``test`` (probe score)."""
        n = int(self.rollout.max()) + 1
        held = max(3, round(HELD_OUT * n))
        first_test = n - held + max(1, held // 3)
        if part == "train":
            return np.flatnonzero(self.rollout < n - held)
        if part == "val":
            return np.flatnonzero((self.rollout >= n - held) & (self.rollout < first_test))
        if part == "test":
            return np.flatnonzero(self.rollout >= first_test)
        raise ValueError(part)


def plan_for(spec) -> tuple[int, int]:
    return PLAN.get(spec.name, PLAN.get(spec.suite))


def corpus_key(spec, size: int, demo_checksum: str) -> dict:
    return {"version": VERSION, "task": spec.name, "size": size, "plan": plan_for(spec), "seed": CORPUS_SEED,
            "every": FRAME_EVERY, "skip": BRANCH_SKIP, "demos": demo_checksum, "camera": spec.camera,
            "orientation": spec.orientation, "render": RENDER_SETTINGS, "mujoco": package_versions()["mujoco"]}


def _phrase_fn(spec, env, first_obs):
    from pretraining import captions

    if spec.suite == "dmc":
        return lambda obs: captions.dmc_phrase(spec.name, env.physics)
    if spec.suite == "metaworld":
        return captions.MetaWorldPhrases(spec.name, first_obs)
    return lambda obs: captions.adroit_phrase(spec.name, obs)


def _rollout(spec, env, demos, r: int, steps: int, size: int, rng: np.random.Generator):
    """One rollout -> list of (frame, state, obs, phrase) for the kept steps."""
    low, high = env.action_bounds
    span = (high - low).astype(np.float64)
    # Noise scale per rollout, as a fraction of the half action range: DMC bodies fall under much less.
    sigma = ((0.05, 0.1, 0.2) if spec.suite == "dmc" else (0.1, 0.3, 0.6))[r % 3]
    start = 0
    if spec.suite == "metaworld":
        obs = env.reset(CORPUS_SEED + r)
        expert = spec.make_expert(env)
        expert.reset(obs)
        act = lambda t, o: expert.act(o)  # noqa: E731
    else:
        ep = demos.episodes[r % len(demos.episodes)]
        if r % 4 == 0:
            obs = env.reset(CORPUS_SEED + r)
            offset = 0
        else:
            offset = int(rng.integers(0, max(1, len(ep) - 20)))
            obs = env.reset(ep.seed)
            env.set_physics_state(ep.states[offset])
            obs, _, _ = env.step(ep.actions[offset])  # a fresh observation of the restored state
            start = BRANCH_SKIP
        act = lambda t, o: ep.actions[min(offset + t, len(ep) - 1)]  # noqa: E731
    phrase = _phrase_fn(spec, env, obs.state)
    out = []
    random_until = -1
    for t in range(steps):
        if t > random_until and rng.random() < 0.04:  # a random-action segment of 10-30 steps
            random_until = t + int(rng.integers(10, 31))
        if t <= random_until:
            a = rng.uniform(low, high)
        else:
            a = np.asarray(act(t, obs), dtype=np.float64) + rng.normal(0.0, sigma, size=span.shape) * span / 2
        if t >= start and t % FRAME_EVERY == 0:
            out.append((env.render(size), env.physics_state(), obs.state.copy(), phrase(obs.state)))
        obs, _, _ = env.step(np.clip(a, low, high))
    return out


def build_task_corpus(spec, size: int) -> TaskCorpus:
    from suites.demos import load_demos
    from suites.render import ensure_gl_backend

    ensure_gl_backend()  # before the simulator loads GL (suites/render.py: triton's LLVM vs Mesa's)
    demos = load_demos(spec.name)
    n_roll, steps = plan_for(spec)
    rng = np.random.default_rng([CORPUS_SEED, sum(map(ord, spec.name))])
    frames, states, obs, rollout, caps = [], [], [], [], []
    env = spec.make_env()
    try:
        for r in range(n_roll):
            for frame, state, o, phrase in _rollout(spec, env, demos, r, steps, size, rng):
                frames.append(frame)
                states.append(state)
                obs.append(o)
                rollout.append(r)
                caps.append([spec.prompt_name, spec.caption, phrase])
    finally:
        env.close()
    return TaskCorpus(spec.name, np.stack(frames), np.stack(states), np.stack(obs).astype(np.float32),
                      np.asarray(rollout), caps)


def load_task_corpus(task: str, size: int = 64, cache: DiskCache | None = None) -> TaskCorpus:
    """The corpus of one task (built on first use, then read from the cache)."""
    from bench.registry import TASKS
    from suites.demos import load_demos

    spec = TASKS.get(task)
    cache = cache or DiskCache("corpus")
    key = corpus_key(spec, size, load_demos(task).checksum())
    built: dict = {}

    def part(name):
        def compute():
            if not built:
                built["c"] = build_task_corpus(spec, size)
            c = built["c"]
            if name == "captions":
                return np.frombuffer(json.dumps(c.captions).encode(), dtype=np.uint8).copy()
            return getattr(c, name)
        return cache.get_or_compute_array({**key, "part": name}, compute)

    arrays = {n: part(n) for n in ("frames", "states", "obs", "rollout", "captions")}
    return TaskCorpus(task, arrays["frames"], arrays["states"], arrays["obs"], arrays["rollout"],
                      json.loads(arrays["captions"].tobytes().decode()))


def load_corpus(size: int = 64, tasks=TASK_NAMES) -> dict[str, TaskCorpus]:
    return {t: load_task_corpus(t, size) for t in tasks}
