"""The paper profile end to end at full size: every Table 1 method, random weights, through the real CLI.

    python benchmarks/paper_smoke.py [--methods scr,orca,...] [--task pen] [--profile paper]
                                     [--set SECTION.KEY=VALUE ...] [--out results/perf/paper_smoke.json]

Each method runs as its own ``bench run --profile paper`` process (256 px, full architectures with random
weights: ``encoder.weights=random``, and ``ORCA_WEIGHTS_<NAME>=random`` for the frozen visual encoder ORCA
builds), cut to one demo, one epoch and one short evaluation (one episode of ``--eval-steps`` steps), with
its own empty feature cache.  Recorded per method: the process's peak memory (``wait4`` max RSS), seconds
per stage (frames, frozen features, training, evaluation, and the rest: model builds and TADP's textual
inversion), feature-cache bytes per frame and per task, and the record's counts and latency.

Extrapolated cost of one full paper-profile run per method, on this machine, from the measured rates
(not a measurement): frozen features and training scale with the demo frames of the protocol (demos x
episode length of the committed demos), training with the protocol's 100 epochs, evaluation with its
evaluations x episodes x steps at the smoke's batch-1 rate (the protocol steps 5 episodes in lockstep, so
this is an upper bound).  TADP's inversion: its run's extra setup time over text-caption's, per
``--inversion-steps`` step, times the profile's ``textual_inversion_steps``.  Numbers for a GPU need that device's measured rates; none were measured here.

``--profile tiny --set ...`` runs the same script on tiny models (tests/test_smoke.py).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.exists() else 0


def smoke_overrides(suite: str, eval_steps: int, inversion_steps: int) -> dict:
    return {"profile": {"demos": {suite: 1}, "epochs": 1, "eval_every": 1, "eval_episodes": {suite: 1},
                        "eval_horizon": {suite: eval_steps}, "textual_inversion_steps": inversion_steps}}


def run_method(method: str, task: str, profile: str, overrides: dict, work: Path, random_weights: bool) -> dict:
    """One ``bench run`` process; its record, peak RSS, wall time and cache bytes."""
    from bench.registry import ENCODERS

    cache, results = work / "cache", work / "results"
    config = work / "overrides.json"
    config.write_text(json.dumps(overrides))
    env = {**os.environ, "ORCA_CACHE": str(cache), "OMP_WAIT_POLICY": "PASSIVE", "MUJOCO_GL": "egl"}
    if random_weights:
        for name in ENCODERS.names():  # the frozen visual encoder of ORCA reads its own setting
            env[ENCODERS.get(name).weights_env_var()] = "random"
    cmd = [sys.executable, "-m", "bench.cli", "run", "--task", task, "--method", method, "--seeds", "0",
           "--profile", profile, "--config", str(config), "--results-dir", str(results), "--force", "--quiet"]
    t0 = time.time()
    log = (work / "log.txt").open("w")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    _, status, usage = os.wait4(proc.pid, 0)
    log.close()
    wall = time.time() - t0
    records = list((results / "runs").rglob("seed0.json"))
    record = json.loads(records[0].read_text()) if records else None
    return {"exit": os.waitstatus_to_exitcode(status), "wall_seconds": round(wall, 1),
            "peak_rss_gib": round(usage.ru_maxrss / 2 ** 20, 2), "cache_bytes": dir_bytes(cache / "features"),
            "condition_cache_bytes": dir_bytes(cache / "conditions"), "record": record,
            "log_tail": (work / "log.txt").read_text()[-2000:]}


def protocol_counts(task: str, profile_name: str) -> dict:
    """The paper protocol's work for one run of ``task``: demo frames, training samples, evaluation steps."""
    from bench.profiles import get_profile
    from bench.registry import TASKS
    from suites.demos import load_demos

    spec, prof = TASKS.get(task), get_profile(profile_name)
    n = prof.demos_for(spec.suite)
    frames = sum(len(e.actions) for e in load_demos(task, n).episodes)
    return {"frames": frames, "epochs": prof.epochs, "evaluations": len(prof.eval_epochs()),
            "eval_episodes": prof.eval_episodes_for(spec.suite), "eval_steps": prof.eval_horizon_for(spec),
            "textual_inversion_steps": prof.textual_inversion_steps}


def summarize(res: dict, full: dict, inversion_steps: int, eval_steps: int) -> dict:
    rec = res["record"] or {}
    t = rec.get("timings", {})
    frames = (rec.get("train") or {}).get("samples") or 0
    stages = {k: t.get(k) for k in ("seconds_frames", "seconds_features", "seconds_train", "seconds_eval")}
    known = sum(v or 0 for v in stages.values())
    stages["seconds_rest (builds, TADP inversion, counting, latency)"] = round((t.get("seconds_total") or 0) - known, 1)
    out = {"status": rec.get("status", f"no record (exit {res['exit']})"), "wall_seconds": res["wall_seconds"],
           "peak_rss_gib": res["peak_rss_gib"], "frames": frames, "stages": stages,
           "cache_bytes_per_frame": round(res["cache_bytes"] / frames) if frames else None,
           "cache_bytes_task": res["cache_bytes"], "condition_cache_bytes": res["condition_cache_bytes"],
           "counted_params": (rec.get("train") or {}).get("counted_params"),
           "ms_per_frame_batch1": t.get("ms_per_frame_batch1"), "ms_per_frame_eval": t.get("ms_per_frame")}
    if rec.get("status") != "ok" or not frames:
        out["error"] = (rec.get("error") or {}).get("message") or res["log_tail"][-600:]
        return out
    per_frame = (t["seconds_features"] or 0) / frames
    tr = rec.get("train") or {}
    trained = min(frames, (tr.get("steps_per_epoch") or 0) * (tr.get("batch_size") or 0)) or frames
    per_sample_epoch = (t["seconds_train"] or 0) / trained  # the samples one smoke epoch trained on
    per_eval_step = (t["seconds_eval"] or 0) / eval_steps
    eval_steps_full = full["evaluations"] * full["eval_episodes"] * full["eval_steps"]
    hours = {"features": per_frame * full["frames"] / 3600,
             "train": per_sample_epoch * full["frames"] * full["epochs"] / 3600,
             "eval": per_eval_step * eval_steps_full / 3600}
    out["extrapolated_full_run_hours_this_machine"] = {k: round(v, 2) for k, v in hours.items()}
    out["extrapolated_full_run_hours_this_machine"]["total"] = round(sum(hours.values()), 2)
    out["extrapolated_cache_bytes_full_task"] = round(res["cache_bytes"] / frames * full["frames"])
    return out


def add_inversion(methods: dict, inversion_steps: int, full: dict) -> None:
    """TADP's textual inversion: its run's extra setup time over text-caption's (the same run without S*),
    per step, times the protocol's steps (one inversion per task, shared by the seeds)."""
    tadp, text = methods.get("tadp"), methods.get("text-caption")
    if not (tadp and text and inversion_steps) or "extrapolated_full_run_hours_this_machine" not in tadp:
        return
    key = "seconds_rest (builds, TADP inversion, counting, latency)"
    extra = tadp["stages"][key] - text["stages"][key]
    per_step = max(extra, 0.0) / inversion_steps
    hours = tadp["extrapolated_full_run_hours_this_machine"]
    hours["textual inversion (once per task)"] = round(per_step * full["textual_inversion_steps"] / 3600, 2)
    hours["total"] = round(sum(v for k, v in hours.items() if k != "total"), 2)  # called after every method
    tadp["textual_inversion_seconds_per_step"] = round(per_step, 2)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--methods", default="", help="comma list (default: every method of Table 1)")
    ap.add_argument("--task", default="pen")
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--eval-steps", type=int, default=10)
    ap.add_argument("--inversion-steps", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="extra overrides on top of the smoke's cuts (JSON values allowed)")
    ap.add_argument("--no-random-weights", action="store_true", help="use the configured weights")
    ap.add_argument("--out", default="results/perf/paper_smoke.json")
    args = ap.parse_args(argv)
    say = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731

    from bench.grids import GRIDS
    from bench.registry import METHODS, TASKS

    methods = [m for m in (args.methods.split(",") if args.methods else GRIDS.get("table1").methods) if m]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise SystemExit(f"unknown method(s) {unknown}: see `bench list methods`")
    suite = TASKS.get(args.task).suite
    overrides = smoke_overrides(suite, args.eval_steps, args.inversion_steps)
    from bench.profiles import get_profile

    if not args.no_random_weights and get_profile(args.profile).model_size == "full":  # tiny reads no weights
        overrides["encoder"] = {"weights": "random"}
    for item in args.set:
        key, _, value = item.partition("=")
        section, _, field = key.partition(".")
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            pass
        overrides.setdefault(section, {})[field] = value
    full = protocol_counts(args.task, "paper")
    out = {"task": args.task, "profile": args.profile, "overrides": overrides, "protocol_paper": full,
           "methods": {}}
    out_path = Path(args.out)
    for method in methods:
        say(f"{method} ...")
        with tempfile.TemporaryDirectory(prefix=f"smoke-{method}-") as d:
            over = json.loads(json.dumps(overrides))
            if METHODS.get(method).encoder in ("state",) and "encoder" in over:
                over.pop("encoder")  # the state oracle has no weights
            res = run_method(method, args.task, args.profile, over, Path(d), not args.no_random_weights)
        out["methods"][method] = summarize(res, full, args.inversion_steps, args.eval_steps)
        say(f"{method}: {json.dumps(out['methods'][method])}")
        out_path.parent.mkdir(parents=True, exist_ok=True)
        add_inversion(out["methods"], args.inversion_steps, full)
        out_path.write_text(json.dumps(out, indent=1) + "\n")  # after every method: a partial run keeps its rows
    say(f"wrote {out_path}")
    return 0 if all(m["status"] == "ok" for m in out["methods"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
