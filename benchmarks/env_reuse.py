"""What keeping a run's simulators saves: an evaluation batch's set-up on fresh simulators vs kept ones.

    python benchmarks/env_reuse.py [--tasks assembly walker-stand pen libero-kitchen-3] [--batch 5]

Fresh: make ``batch`` simulators, reset each from its seed and render its first frame at 64 px (the first
frame makes the renderer), then close them; what every evaluation batch cost before ``bench.evaluate.EnvPool``.
Kept: the same resets and first frames on simulators that have already run an episode.  Both are measured
in one run on this machine; the ratio is the point, and ``per_run_s`` is the saving in a run of the small
profile (its evaluations times ``eval_episodes / eval_batch`` batches each, less the one set-up a kept pool pays).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def batch_start(envs, seeds, size: int) -> None:
    for env, seed in zip(envs, seeds):
        env.reset(seed)
        env.render(size)


def measure(task_name: str, batch: int, size: int = 64) -> dict:
    from bench.evaluate import EnvPool
    from bench.profiles import get_profile
    from bench.registry import TASKS

    task = TASKS.get(task_name)
    seeds = list(range(100000, 100000 + batch))
    warm = EnvPool(task)  # imports and the cached render model, which a run pays once either way
    batch_start(warm.take(1), seeds, size)
    warm.close()
    t0 = time.perf_counter()
    pool = EnvPool(task)
    batch_start(pool.take(batch), seeds, size)
    pool.close()
    fresh = time.perf_counter() - t0
    pool = EnvPool(task)
    batch_start(pool.take(batch), [s + batch for s in seeds], size)  # warm: these have run an episode start
    t0 = time.perf_counter()
    batch_start(pool.take(batch), seeds, size)
    kept = time.perf_counter() - t0
    pool.close()
    small = get_profile("small")
    batches = len(small.eval_epochs()) * -(-small.eval_episodes_for(task.suite) // small.eval_batch)
    return {"task": task_name, "batch": batch, "fresh_s": round(fresh, 3), "kept_s": round(kept, 4),
            "ratio": round(fresh / kept, 1), "per_run_s": round((batches - 1) * (fresh - kept), 1)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="+", default=["assembly", "walker-stand", "pen", "libero-kitchen-3"])
    ap.add_argument("--batch", type=int, default=5)
    args = ap.parse_args()
    for task in args.tasks:
        print(json.dumps(measure(task, args.batch)), flush=True)


if __name__ == "__main__":
    main()
