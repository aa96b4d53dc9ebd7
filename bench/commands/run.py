"""bench run: train and evaluate (task x method x seed) runs, one record each under results/runs/."""
from __future__ import annotations

import sys

from bench.commands._lists import name_list
from bench.errors import UserError

#: ``--profile``'s help, shared by every command that takes one.
PROFILE_HELP = ("tiny (default: random small models, the 13-minute pipeline check), small (models pretrained "
                "here, the CPU tables) or paper (the paper's protocol); `bench list profiles`")


def add_parser(sub):
    p = sub.add_parser("run", help="run tasks x seeds for one method; one record per run",
                       description="Examples: bench run --suite metaworld --method scr --seeds 0,1,2; "
                                   "bench run --suite dmc --cond coop; bench run --task hammer --method state-oracle")
    p.add_argument("--suite", help="every task of a suite: dmc, metaworld, adroit, libero")
    p.add_argument("--task", action="append", help="a task (repeatable or comma-separated; default: all tasks of --suite)")
    p.add_argument("--method", help="a registered method (bench list methods)")
    p.add_argument("--cond", "--condition", dest="cond", help="a condition; with --encoder (default sd15) picks the method")
    p.add_argument("--encoder", help="an encoder (default sd15 when --cond is given)")
    p.add_argument("--seeds", default=None, help="comma-separated seeds (default: the profile's seeds)")
    p.add_argument("--profile", default="tiny", help=PROFILE_HELP)
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override a setting, e.g. --set profile.epochs=10 --set encoder.timestep=100")
    p.add_argument("--config", help="a JSON/YAML file of {section: {key: value}} overrides")
    p.add_argument("--demos", choices=("generated", "imported"), default=None,
                   help="training demonstrations: generated (default, this bench's experts) or imported "
                        "(CortexBench episodes from `bench demos import`, frames kept); = --set profile.demo_source=...")
    add_device_argument(p)
    p.add_argument("--results-dir", default="results")
    p.add_argument("--force", action="store_true", help="redo runs whose record exists")
    p.add_argument("--video", type=int, default=0, metavar="N", help="write videos of N episodes of the last evaluation")
    p.add_argument("--eval-workers", type=int, default=None, help="evaluation worker processes (default: profile)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or lines: only the per-run summary lines")
    return p


def add_device_argument(p) -> None:
    p.add_argument("--device", choices=("cpu", "auto", "cuda"), default=None,
                   help="where models and training run: cpu (default), cuda, or auto (cuda when available); "
                        "= --set profile.device=...")


def parse_seeds(text: str | None, default: tuple) -> list[int]:
    if text is None:
        return list(default)
    from bench.profiles import MAX_SEED, bad_seeds

    items = text.split(",")
    try:
        seeds = [int(s) for s in items]
    except ValueError as e:  # also an empty item: "0,,1", "0,"
        raise UserError(f"bad --seeds {text!r}", "give comma-separated integers, e.g. --seeds 0,1,2") from e
    why = bad_seeds(seeds)
    if why:
        raise UserError(f"bad --seeds {text!r}: {why}",
                        f"give distinct integers from 0 to {MAX_SEED}, e.g. --seeds 0,1,2")
    return seeds


def resolve_tasks(suite: str | None, tasks: list[str] | None) -> list[str]:
    from bench.errors import unknown_name
    from bench.registry import TASKS

    # A task named twice would run twice, the second finding the first's record: refused as repeated seeds are.
    tasks = name_list(tasks, "--task", "task", "walker-stand,reacher-easy")
    if tasks:
        for t in tasks:
            TASKS.get(t)
        if suite:
            wrong = [t for t in tasks if TASKS.get(t).suite != suite]
            if wrong:
                raise UserError(f"task(s) {', '.join(wrong)} are not in suite {suite!r}", "drop --suite or the task")
        return list(tasks)
    if not suite:
        raise UserError("no tasks given", "pass --suite dmc|metaworld|adroit|libero or --task NAME")
    suites = sorted({t.suite for t in TASKS})
    if suite not in suites:
        raise unknown_name("suite", suite, suites)
    return [t.name for t in TASKS if t.suite == suite]


def default_seeds(profile, overrides: dict) -> tuple:
    """The seeds a command runs without --seeds: the profile's, or ``profile.seeds`` from --set / --config."""
    from bench.build import SECTIONS
    from bench.config import override, split_sections
    from bench.profiles import MAX_SEED, bad_seeds

    given = split_sections(dict(overrides), SECTIONS)["profile"]
    if "seeds" not in given:
        return profile.seeds
    seeds = override(profile, {"seeds": given["seeds"]}, "profile.").seeds
    why = bad_seeds(seeds) if seeds else "no seed given"
    if why:
        raise UserError(f"bad profile.seeds {given['seeds']!r}: {why}",
                        f"give distinct integers from 0 to {MAX_SEED}, e.g. profile.seeds=0,1,2 (or --seeds)")
    return seeds


def collect_overrides(args) -> dict:
    from bench.config import load_config_file, parse_assignments

    overrides = load_config_file(args.config) if args.config else {}
    overrides.update(parse_assignments(args.set))
    for flag, key in (("demos", "profile.demo_source"), ("device", "profile.device")):
        value = getattr(args, flag, None)
        if not value:
            continue
        if key in overrides and str(overrides[key]) != value:  # neither silently wins
            raise UserError(f"--{flag} {value} and {key}={overrides[key]} (--set / --config) disagree",
                            f"give one of them: --{flag} is {key}")
        overrides[key] = value
    return overrides


def run(args) -> int:
    from bench.build import get_method, method_for, resolve_run
    from bench.profiles import get_profile
    from bench.runner import run_one
    from bench.sweep import startable

    if not args.method and not args.cond and not args.encoder:
        raise UserError("no method given", "pass --method NAME (bench list methods) or --cond NAME [--encoder NAME]")
    if args.method and (args.cond or args.encoder):
        raise UserError(f"--method {args.method} with --cond/--encoder", "a method names its encoder and condition: "
                        "give --method alone, or --cond NAME [--encoder NAME] without it")
    method = args.method or method_for(args.encoder, args.cond)
    get_method(method)
    profile = get_profile(args.profile)
    tasks = resolve_tasks(args.suite, args.task)
    overrides = collect_overrides(args)
    seeds = parse_seeds(args.seeds, default_seeds(profile, overrides))
    for flag, value, least in (("--video", args.video, 0), ("--eval-workers", args.eval_workers, 1)):
        if value is not None and value < least:
            raise UserError(f"bad {flag} {value}", f"give {flag} {least} or more")
    from bench.io import check_writable_dir, require_path

    require_path(args.results_dir, "--results-dir")
    for task in tasks:  # validate every run before doing any work: what a sweep's plan checks
        if args.video:  # videos are of the last evaluation's episodes
            cfg = resolve_run(task, method, seeds[0], args.profile, overrides, check_weights=False)
            n = cfg.profile.eval_episodes_for(cfg.task.suite)
            if args.video > n:
                raise UserError(f"--video {args.video} but {task} is evaluated on {n} episodes",
                                f"give --video {n} or fewer (or more episodes: --set profile.eval_episodes=...)")
        startable(task, method, seeds[0], args.profile, overrides)
    check_writable_dir(args.results_dir, "--results-dir")
    from bench.runkey import RunKey

    for task in tasks:
        for seed in seeds:
            RunKey.resolve(task, method, seed, args.profile, overrides, args.results_dir).check_outputs()
    failed = []
    user_errors = []
    for task in tasks:
        for seed in seeds:
            rec = run_one(task, method, seed, args.profile, overrides, args.results_dir, force=args.force,
                          progress=not args.quiet, video_episodes=args.video, eval_workers=args.eval_workers)
            state = "skipped (exists)" if rec.get("_skipped") else rec["status"]
            if rec["status"] == "ok":
                evals = ", ".join(f"{e['epoch']}:{e['mean']:.1f}" for e in rec["evaluations"])
                print(f"{task:22s} {method:14s} seed {seed}  best {rec['best']:6.1f}  [{evals}]  "
                      f"{rec['metric']['name']}, profile {rec['profile']}  {state}")
            else:
                err = rec["error"]
                print(f"{task:22s} {method:14s} seed {seed}  FAILED {err['type']}: {err['message']}", file=sys.stderr)
                failed.append(rec)
                if err.get("user_error"):
                    user_errors.append(err["message"])
    if user_errors:
        raise UserError(f"{len(failed)} run(s) failed: {user_errors[0]}", "see the records' error fields")
    return 1 if failed else 0
