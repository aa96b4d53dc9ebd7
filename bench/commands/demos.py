"""bench demos: generate, verify or import expert demonstrations.

  bench demos [--suite dmc|metaworld|adroit|libero|all] [--task T] [--count N] [--force] [--workers W]
  bench demos --verify [--suite S] [--task T] [--episodes K]
  bench demos import FILE --task TASK   (a CortexBench .pickle, or LIBERO's <task>_demo.hdf5)

Generation runs each task's expert from seeds start, start+1, ... until ``count`` episodes pass the task's
quality bar (a failing seed is skipped and recorded), one process per task (spawn), a progress bar each
(plain lines off a terminal, see bench/progress.py).
Every finished episode is saved, so a killed run resumes where it stopped; an existing set with fewer
episodes than asked for is extended.  Files: data/demos/<task>.npz + .json (see suites/demos.py).
"""
from __future__ import annotations

import os
import time

from bench.commands._lists import name_list
from bench.errors import UserError, unknown_name

SUITES = ("dmc", "metaworld", "adroit", "libero")
#: Demonstrations generated per task by default (the paper trains on DMC 5, MetaWorld 5, Adroit 2).
#: LIBERO ships 50 human demos per task (not downloadable here); its scripted experts (suites/libero.py) take
#: ~20 s an episode (600 steps).
DEFAULT_COUNT = {"dmc": 7, "metaworld": 8, "adroit": 4, "libero": 10}


def add_parser(sub):
    p = sub.add_parser("demos", help="generate, verify or import expert demonstrations",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("action", nargs="?", choices=["import"], help="`import FILE --task TASK`: an official CortexBench pickle or a LIBERO <task>_demo.hdf5")
    p.add_argument("file", nargs="?", help="the pickle (or LIBERO .hdf5) to import")
    p.add_argument("--suite", default=None, help=f"one of: {', '.join(SUITES)}, all (default: all)")
    p.add_argument("--task", action="append", default=None, help="task name (repeatable or comma-separated)")
    p.add_argument("--count", type=int, default=None,
                   help="episodes per task (default: " + ", ".join(f"{k} {v}" for k, v in DEFAULT_COUNT.items()) + ")")
    p.add_argument("--force", action="store_true", help="discard stored and partial demos and generate anew")
    p.add_argument("--workers", type=int, default=None, help="parallel task processes (default: cores, at most tasks)")
    p.add_argument("--start-seed", type=int, default=0, help="first seed tried (default 0)")
    p.add_argument("--verify", action="store_true", help="replay stored demos and check states and checksums")
    p.add_argument("--episodes", type=int, default=None, help="with --verify: episodes replayed per task (default all)")
    p.add_argument("--action-noise", type=float, default=0.0, metavar="SIGMA",
                   help="DART: execute the expert's action plus Gaussian noise of SIGMA half-widths of the action "
                        "range, store the expert's own action (default 0: the plain expert)")
    return p


def select_tasks(suite: str | None, tasks: list[str] | None) -> list:
    from bench.registry import TASKS

    if suite is not None and suite != "all" and suite not in SUITES:
        raise unknown_name("suite", suite, SUITES + ("all",))
    # An empty --task is not "every task": that is hours of planning.
    names = name_list(tasks, "--task", "task", "walker-stand,hammer", "every task") or []
    if names:
        specs = [TASKS.get(n) for n in names]
        if suite not in (None, "all"):
            wrong = [s.name for s in specs if s.suite != suite]
            if wrong:
                raise UserError(f"tasks {wrong} are not in suite {suite!r}", "drop --suite or the task")
        return specs
    return [s for s in TASKS if suite in (None, "all") or s.suite == suite]


def _paths(name: str):
    from suites.demos import demo_path

    final = demo_path(name)
    partial = final.with_name(final.stem + ".partial.npz")
    log = final.with_name(final.stem + ".partial.log.json")
    return final, partial, log


def generate_task(name: str, count: int, force: bool = False, start_seed: int = 0, position: int = 0,
                  progress: bool = True, action_noise: float = 0.0) -> dict:
    """Generate (or extend, or resume) one task's demo set; returns a summary.  Runs in a worker process."""
    import json

    from bench.io import write_json
    from bench.progress import Progress
    from bench.registry import TASKS
    from suites.demos import DemoSet, check_action_noise, generate_demos, resume_point, with_meta

    spec = TASKS.get(name)
    final, partial, log_path = _paths(name)
    if force:
        for p in (final, final.with_suffix(".json"), partial, partial.with_suffix(".json"), log_path):
            if p.exists():
                p.unlink()
    try:  # the per-episode log (seconds, qualities): informative only, so an unreadable one starts afresh
        log: list = json.loads(log_path.read_text()) if log_path.exists() else []
    except ValueError:
        log = []
    log = log if isinstance(log, list) else []
    if final.exists() and not partial.exists():
        have = DemoSet.load(final)
        check_action_noise(name, have.meta, action_noise)
        if len(have.episodes) >= count:
            return {"task": name, "status": "kept", "episodes": len(have.episodes), **_summary(have)}
        # Extend: the stored set becomes the partial set generate_demos resumes from.
        log = list(have.meta.get("episode_log", []))
        DemoSet(name, have.episodes, {"rejected": have.meta.get("rejected", []),
                                      "next_seed": start_seed + int(have.meta.get("seeds_tried", len(have.episodes))),
                                      **({"action_noise": action_noise} if action_noise else {})}
                ).save(partial, partial.with_suffix(".json"))
        write_json(log_path, log)
    done = 0
    prev = resume_point(partial)  # an unusable one is set aside here, before the progress bar counts it
    # A kill between an episode's log entry and its save: that seed runs again, log it once.  With no
    # usable resume point generation starts over, and so does the log.
    next_seed = int(prev.meta["next_seed"]) if prev is not None else start_seed
    log = [e for e in log if isinstance(e, dict) and start_seed <= e.get("seed", -1) < next_seed]
    if prev is not None:
        done = len(prev.episodes)
    bar = Progress(f"{name:22s}", total=count, unit="demo", initial=done, position=position, leave=True,
                   disable=not progress)
    t_last = [time.time()]

    def on_episode(ep, quality, kept):
        now = time.time()
        log.append({"seed": int(ep.seed), "quality": round(float(quality), 3), "kept": bool(kept),
                    "seconds": round(now - t_last[0], 1)})
        t_last[0] = now
        write_json(log_path, log)
        if kept:
            bar.update(1)
        bar.set_postfix(seed=ep.seed, quality=f"{quality:.1f}", tried=len(log))

    try:
        demos = generate_demos(spec, count, start_seed=start_seed, on_episode=on_episode, action_noise=action_noise)
    finally:
        bar.close()
    demos = with_meta(demos, episode_log=log)
    demos.save(final)
    if log_path.exists():
        log_path.unlink()
    return {"task": name, "status": "generated", "episodes": len(demos.episodes), **_summary(demos)}


def _summary(demos) -> dict:
    q = demos.meta.get("quality", [])
    log = demos.meta.get("episode_log", [])
    secs = [e["seconds"] for e in log]
    return {"seeds_tried": demos.meta.get("seeds_tried"), "rejected": len(demos.meta.get("rejected", [])),
            "quality": q, "seconds_per_episode": round(sum(secs) / len(secs), 1) if secs else None,
            "checksum": demos.meta.get("checksum", "")[:12]}


def _worker_init() -> None:
    from bench.procs import die_with_parent

    die_with_parent()  # a demos command stopped by SIGTERM (timeout, a scheduler) leaves no planner running
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _generate_all(specs, args) -> list[dict]:
    jobs = [(s.name, args.count or DEFAULT_COUNT[s.suite]) for s in specs]
    workers = args.workers or min(len(jobs), os.cpu_count() or 1)
    if workers < 1:
        raise UserError(f"--workers {workers} is not a positive number", "give --workers 1 or more")
    if workers == 1 or len(jobs) == 1:
        return [generate_task(n, c, args.force, args.start_seed, 0, action_noise=args.action_noise) for n, c in jobs]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    results = []
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=_worker_init) as pool:
        futures = [pool.submit(generate_task, n, c, args.force, args.start_seed, i, action_noise=args.action_noise)
                   for i, (n, c) in enumerate(jobs)]
        for f in futures:
            results.append(f.result())
    return results


def _check_stored_noise(specs, action_noise: float) -> None:
    """Before any work: a stored or partial set is kept, extended or resumed only with its own action noise."""
    import json

    from suites.demos import check_action_noise

    for spec in specs:
        final, partial, _ = _paths(spec.name)
        for meta in (partial.with_suffix(".json"), final.with_suffix(".json")):
            if meta.exists():
                try:
                    stored = json.loads(meta.read_text())
                except ValueError:
                    continue  # an unreadable set is reported by the loader, with its fix
                if isinstance(stored, dict):  # anything else: the loader reports it, with its fix
                    check_action_noise(spec.name, stored, action_noise)
                break


def _print_report(results: list[dict]) -> None:
    print(f"\n{'task':22s} {'status':10s} {'demos':>5s} {'seeds':>5s} {'rej':>4s} {'s/ep':>6s}  quality")
    for r in results:
        q = r.get("quality") or []
        qs = ", ".join(f"{x:.1f}" for x in q) if q else "-"
        spe = r.get("seconds_per_episode")
        print(f"{r['task']:22s} {r['status']:10s} {r['episodes']:5d} {r.get('seeds_tried') or 0:5d} "
              f"{r.get('rejected', 0):4d} {spe if spe is not None else '-':>6}  {qs}")


def _verify(specs, args, explicit: bool) -> int:
    from suites.demos import DemoSet, demo_path, demos_dir, verify_demos

    if not any(demo_path(s.name).exists() for s in specs):  # some missing: listed below, and rc 1 if named
        missing = [s.name for s in specs]
        raise UserError(f"no demonstrations to verify for {', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''} "
                        f"in {str(demos_dir())!r}",
                        "make them with `bench demos --task NAME`, or point ORCA_DEMOS_DIR at the folder that holds them")
    bad = 0
    unreadable: list[UserError] = []
    for spec in specs:
        path = demo_path(spec.name)
        if not path.exists():
            print(f"{spec.name:22s} no demos")
            bad += int(explicit)
            continue
        try:
            demos = DemoSet.load(path, verify=False)
        except UserError as e:  # reported with the others; the remaining tasks are still verified
            print(f"{spec.name:22s} FAIL unreadable")
            unreadable.append(e)
            continue
        r = verify_demos(spec, demos, episodes=args.episodes)
        ok = (r["ok"] or r["cpu_drift"]) and r["checksum_ok"]
        bad += int(not ok)
        status = "FAIL" if not ok else ("ok" if r["ok"] else "drift")
        replayed = len(demos.episodes) if args.episodes is None else min(args.episodes, len(demos.episodes))
        line = (f"{spec.name:22s} {status:5s} episodes {replayed}"
                + (f" of {len(demos.episodes)}" if replayed != len(demos.episodes) else "") + " "
                f"max state error {r['max_state_error']:.2e} checksum {'ok' if r['checksum_ok'] else 'MISMATCH'}")
        if r["cpu_drift"]:
            kernels = r["float_kernels"]
            line += (f"; departs from step {r['drift_from']} on this CPU ({kernels['here']} float kernels; the "
                     f"recording's: {kernels['recorded'] or 'not recorded'}): this task's controller runs in numpy, "
                     "whose BLAS picks its code by CPU, and contacts amplify the last bits; checksum and "
                     "simulator versions match")
        elif not r["ok"] and r["version_changes"]:
            line += "; simulator versions differ from the recording's: " + ", ".join(
                f"{k} {a} -> {b}" for k, (a, b) in r["version_changes"].items())
        print(line)
    if unreadable:
        e = unreadable[0]
        more = f" (and {len(unreadable) - 1} more unreadable file(s))" if len(unreadable) > 1 else ""
        raise UserError(e.problem + more, e.fix)
    return 1 if bad else 0


def _import(args) -> int:
    from suites.cortexbench import import_pickle, imported_path

    if not args.file:
        raise UserError("`bench demos import` needs the file to import (a CortexBench .pickle or a LIBERO .hdf5)", "bench demos import FILE --task TASK")
    names = name_list(args.task, "--task", "task", "walker-stand") or []
    if len(names) != 1:
        raise UserError("`bench demos import` needs exactly one --task", "bench demos import FILE --task TASK")
    if str(args.file).endswith((".hdf5", ".h5")):  # LIBERO's official demos (suites/libero_import.py)
        from suites.libero_import import import_hdf5

        d = import_hdf5(args.file, names[0])
    else:
        d = import_pickle(args.file, names[0])
    m = d.meta
    print(f"imported {m['episodes']} episodes ({int(d.lengths.sum())} steps, images {tuple(m['image_shape'])}) "
          f"for {names[0]} -> {imported_path(names[0])}")
    print(f"fields: {', '.join(m['fields'])}; read with suites.cortexbench.load_imported({names[0]!r})")
    return 0


def run(args) -> int:
    if args.action == "import":
        return _import(args)
    if args.file:
        raise UserError(f"unexpected argument {args.file!r}", "did you mean `bench demos import FILE --task TASK`?")
    from suites.render import check_gl_setting

    check_gl_setting()
    specs = select_tasks(args.suite, args.task)
    if args.count is not None and args.count < 1:
        raise UserError(f"--count {args.count} is not a positive number", "give --count 1 or more")
    for flag, value in (("--start-seed", args.start_seed), ("--episodes", args.episodes), ("--workers", args.workers)):
        least = 0 if flag == "--start-seed" else 1
        if value is not None and value < least:
            raise UserError(f"bad {flag} {value}", f"give {flag} {least} or more")
    from bench.profiles import check_seed

    check_seed(args.start_seed, "--start-seed")  # seeds tried count up from it, each a simulator seed below 2**32
    if not (0.0 <= args.action_noise < 10.0) or args.action_noise != args.action_noise:
        raise UserError(f"--action-noise {args.action_noise} is not a noise scale",
                        "give 0 (the plain expert) or a small positive number of action half-widths, e.g. 0.1")
    # Flags of the other mode would be ignored: refuse them rather than run something else than asked.
    generation = [f for f, given in (("--count", args.count is not None), ("--force", args.force),
                                     ("--workers", args.workers is not None), ("--start-seed", args.start_seed != 0),
                                     ("--action-noise", args.action_noise != 0.0)) if given]
    if args.verify and generation:
        raise UserError(f"{generation[0]} does not apply to --verify", f"drop {generation[0]} (--verify replays the "
                        "stored demos; without it, bench demos generates them)")
    if args.episodes is not None and not args.verify:
        raise UserError("--episodes applies to --verify", "add --verify to replay K stored episodes, or give --count N "
                        "to generate N")
    if args.verify:
        return _verify(specs, args, explicit=bool(args.task))
    missing = [s.name for s in specs if s.suite not in DEFAULT_COUNT and args.count is None]
    if missing:
        raise UserError(f"no default demo count for {missing}", "give --count")
    if not args.force:
        _check_stored_noise(specs, args.action_noise)
    results = _generate_all(specs, args)
    _print_report(results)
    return 0
