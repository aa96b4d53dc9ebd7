"""bench eval: re-evaluate a saved run from its checkpoint (policy, compression, condition state)."""
from __future__ import annotations

import json
from pathlib import Path

from bench.errors import UserError


def add_parser(sub):
    p = sub.add_parser("eval", help="re-evaluate a saved run (a record or its checkpoint)")
    p.add_argument("--run", required=True, help="a record (results/runs/...json) or checkpoint (results/checkpoints/...pt)")
    p.add_argument("--episodes", type=int, default=None, help="episodes (default: the run's protocol)")
    p.add_argument("--workers", type=int, default=1, help="evaluation worker processes")
    p.add_argument("--video", type=int, default=0, metavar="N", help="write videos of N episodes")
    p.add_argument("--results-dir", default=None, help="where videos go (default: beside the run's results)")
    p.add_argument("--retrain", action="store_true",
                   help="a record without its checkpoint (checkpoints are not committed): rerun the record's settings "
                        "first to recreate it, and check the rerun reproduces the record")
    return p


def checkpoint_for(path: Path) -> Path:
    """A checkpoint as it is; a record -> its run key's final checkpoint (``bench.runkey``)."""
    from bench.runkey import checkpoint_for as key_checkpoint

    return key_checkpoint(path)


def load_saved_agent(run: str):
    """-> (config, agent, checkpoint, spec) rebuilt from a record or checkpoint path; UserError naming the
    file for anything unreadable or not a finished run's."""
    from bench.checkpoint import load_final
    from bench.evaluate import AgentSpec, rebuild_agent
    from bench.records import read_record

    path = Path(run)
    if not path.exists():
        raise UserError(f"no run at {run!r}", "give a record under results/runs or a checkpoint under results/checkpoints")
    if path.is_dir():
        raise UserError(f"{run!r} is a folder", "give a record (runs/.../seed<k>.json) or a checkpoint (.pt)")
    if path.suffix == ".json":
        rec = read_record(path)
        if rec["status"] != "ok":
            raise UserError(f"run {run!r} failed, so it has no trained state to evaluate",
                            "rerun it with `bench run ... --force`")
        from bench.runkey import RunKey

        if not RunKey.from_record_path(path).matches(rec):  # its checkpoint is found through its place
            raise UserError(f"record {run!r} is not where its run's record goes (it says {rec['profile']} / "
                            f"{rec['task']} / {rec['method']} / seed {rec['seed']})",
                            "give the record at its own place under results/runs, or the run's checkpoint")
    ck_path = checkpoint_for(path)
    if not ck_path.exists():
        fix = ("add --retrain to recreate it from the record's settings (checkpoints are not committed)"
               if path.suffix == ".json" else "rerun it with `bench run ... --force`")
        raise UserError(f"run {run!r} has no checkpoint at {str(ck_path)!r}", fix)
    ck = load_final(ck_path)
    spec = AgentSpec(ck["task"], ck["method"], ck["seed"], ck["profile"], ck["overrides"],
                     tuple(ck["feature_shape"]), ck["action_dim"], ck.get("condition_extra", {}))
    cfg, agent = rebuild_agent(spec)
    try:
        agent.load_trainable_state(ck["agent"])
    except (RuntimeError, KeyError, ValueError) as e:
        raise UserError(f"checkpoint {str(ck_path)!r} does not fit the agent its settings build today: "
                        f"{str(e).splitlines()[0][:200]}", "rerun the run with `bench run ... --force`") from e
    return cfg, agent, ck, spec


def _retrain_if_missing(run: str, progress: bool) -> None:
    import sys

    from bench.retrain import retrain

    path = Path(run)
    if path.suffix != ".json":
        raise UserError("--retrain needs a record (results/runs/...json)", "give the run's record instead of its checkpoint")
    if not path.exists() or checkpoint_for(path).exists():
        return  # a missing record is reported by load_saved_agent; an existing checkpoint needs nothing
    print(f"bench eval: no checkpoint for {run}: retraining it from the record's settings", file=sys.stderr)
    done = retrain(path, progress=progress)
    if done.reproduced:
        print(f"bench eval: the retrained run reproduces the record exactly ({done.seconds:.0f} s); "
              f"checkpoint {done.checkpoint}", file=sys.stderr)
    else:
        why = done.cpu_note()
        print(f"bench eval: warning: the retrained run does NOT reproduce the record ({done.difference})"
              + (f"; {why}" if why else "") + f"; evaluating the retrained checkpoint {done.checkpoint}", file=sys.stderr)


def _refuse_multitask(run: str) -> None:
    """A multi-task record (Table B's shared policy) is evaluated per member task by its own run; this
    command rebuilds one single-task agent, so it says so before any work."""
    from bench.registry import TASKS
    from bench.runkey import RunKey

    try:
        task = RunKey.from_record_path(run).task
    except UserError:
        return  # a checkpoint path, or a path the loader reports on
    spec = TASKS.get(task) if task in TASKS else None
    members = getattr(spec, "members", ())
    if members:
        raise UserError(f"{run!r} is a multi-task run ({task}: {', '.join(members)}); bench eval re-evaluates "
                        "single-task runs only",
                        f"rerun it with `bench run --task {task} --method METHOD --seeds K --force`, or evaluate "
                        "a member task's own run")


def _check_video(videos: int, episodes: int, given: bool) -> None:
    """Videos are of evaluated episodes: ``episodes`` from --episodes (``given``) or the run's protocol
    (the record's, read before --retrain retrains, then the loaded run's)."""
    if videos > episodes:
        what = f"--episodes {episodes}" if given else f"{episodes} evaluated episodes"
        raise UserError(f"--video {videos} with {what}: videos are of evaluated episodes",
                        f"give --video {episodes} or fewer, or --episodes {videos}")


def run(args) -> int:
    from bench.evaluate import Evaluator, write_video

    for flag, value, least in (("--episodes", args.episodes, 1), ("--workers", args.workers, 1), ("--video", args.video, 0)):
        if value is not None and value < least:
            raise UserError(f"bad {flag} {value}", f"give {flag} {least} or more")
    if args.episodes:
        _check_video(args.video, args.episodes, given=True)
    from bench.io import require_path

    require_path(args.run, "--run", "give a record (.json) or checkpoint (.pt) path")
    if args.results_dir is not None:
        require_path(args.results_dir, "--results-dir", "give --results-dir a folder, or leave it out (videos go "
                     "beside the record)")
    _refuse_multitask(args.run)
    out_dir = Path(args.results_dir or Path(args.run).parent) / "videos"
    if args.video:
        from bench.io import check_writable_dir

        check_writable_dir(out_dir, "the videos folder")
    if args.retrain:
        if not args.episodes and Path(args.run).suffix == ".json" and Path(args.run).is_file():  # before retraining
            from bench.records import read_record

            _check_video(args.video, int(read_record(args.run)["protocol"]["eval_episodes"]), given=False)
        _retrain_if_missing(args.run, progress=not args.quiet)
    cfg, agent, ck, spec = load_saved_agent(args.run)
    episodes = args.episodes or cfg.profile.eval_episodes_for(cfg.task.suite)
    if not args.episodes:  # the protocol's count (a given --episodes was checked above)
        _check_video(args.video, episodes, given=False)
    from bench.runner import torch_threads

    # The run's own thread count (its profile's; a run of a profile that leaves it to the machine saved
    # its count in the checkpoint): kernels split over other counts round differently, and behaviour
    # cloning amplifies that into other episodes.
    threads = cfg.profile.torch_threads or int(ck.get("torch_threads") or 0)
    with torch_threads(threads), Evaluator(agent, cfg, spec, args.workers) as evaluator:
        eps = evaluator(episodes, args.video)
    for ep in eps:
        frames = ep.pop("_video", None)
        if frames is not None:
            print("video:", write_video(out_dir / f"{cfg.task.name}_{cfg.method.name}_seed{cfg.seed}_ep{ep['seed']}.mp4", frames))
    mean = sum(e["metric"] for e in eps) / len(eps)
    print(json.dumps({"task": cfg.task.name, "method": cfg.method.name, "seed": cfg.seed, "profile": ck.get("label", cfg.profile.name),
                      "episodes": len(eps), "mean": mean, "metric": cfg.task.metric_name(),
                      "per_episode": [e["metric"] for e in eps]}))
    return 0
