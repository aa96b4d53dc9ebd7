"""Sweeps: a table's grid -> runs -> a launcher (local process pool | submitit/Slurm | Ray) -> records.

Every launcher calls the same run function (``bench.runner.run_one`` unless another is injected), so every
launcher writes the same records.  A run whose ok record exists is skipped; a failed run is recorded as
failed by the run function and the sweep goes on; at the end a summary lists what was done, skipped,
failed (with the errors) and what the grid names but this bench cannot run (unregistered methods/tasks).

The run function must be picklable by reference (a module-level function): it is sent to worker
processes, Slurm jobs or Ray workers.  Signature: ``fn(task, method, seed, profile=..., overrides=...,
results_dir=..., force=...) -> record dict`` with ``status`` "ok" or "failed" (and ``error``).
"""
from __future__ import annotations

import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

from bench.errors import UserError, unknown_name
from bench.grids import Grid, resolve
from bench.procs import available_cores, die_with_parent, set_threads as _set_threads, threads_per_job  # noqa: F401

LAUNCHERS = ("local", "slurm", "ray")
RunFn = Callable[..., dict]


@dataclass(frozen=True)
class RunSpec:
    task: str
    suite: str
    method: str
    seed: int
    profile: str
    results_dir: str
    overrides: tuple[tuple[str, Any], ...] = ()
    force: bool = False

    @property
    def key(self) -> str:
        return f"{self.task}/{self.method}/seed{self.seed}"

    def config(self):
        """The run's resolved config (weights not looked for); UserError for settings it rejects."""
        from bench.build import resolve_run

        return resolve_run(self.task, self.method, self.seed, self.profile, dict(self.overrides) or None,
                           check_weights=False)

    def run_key(self):
        """The run's identity (``bench.runkey``): the same record path the runner writes."""
        from bench.runkey import RunKey

        return RunKey.of(self.config(), self.results_dir)

    def path(self) -> Path:
        return self.run_key().record


@dataclass(frozen=True)
class Outcome:
    spec: RunSpec
    status: Literal["done", "skipped", "failed"]
    error: str = ""
    seconds: float = 0.0
    best: float | None = None


@dataclass(frozen=True)
class Plan:
    #: Runs to launch, in grid order (tasks x methods x seeds), without duplicates across grids.
    runs: tuple[RunSpec, ...]
    #: Runs whose ok record exists (not launched unless ``force``).
    skipped: tuple[RunSpec, ...]
    #: Parts of the grid this bench does not implement ("method 'x' is not registered (6 runs)").
    unavailable: tuple[str, ...] = ()
    #: (task, method) pairs whose settings the run function's check rejected (missing weights, bad --set).
    invalid: tuple[str, ...] = ()


@dataclass(frozen=True)
class Summary:
    tables: tuple[str, ...]
    launcher: str
    profile: str
    seeds: tuple[int, ...]
    outcomes: tuple[Outcome, ...]
    unavailable: tuple[str, ...] = ()
    seconds: float = 0.0
    invalid: tuple[str, ...] = ()
    #: Set by a dry run: the runs that would start (``outcomes`` then holds only the skipped ones).
    would_run: tuple[RunSpec, ...] = ()
    dry_run: bool = False
    #: The runs' profile labels (``tiny-1a2b3c4d`` under result-changing overrides): where their records go.
    labels: tuple[str, ...] = ()

    def by_status(self, status: str) -> list[Outcome]:
        return [o for o in self.outcomes if o.status == status]

    @property
    def ok(self) -> bool:
        """No failed run and no run kept from starting by its settings (unregistered rows do not count)."""
        return not self.by_status("failed") and not self.invalid

    def format(self) -> str:
        done, skipped, failed = (self.by_status(s) for s in ("done", "skipped", "failed"))
        profile = ", ".join(self.labels) or self.profile
        if self.dry_run:
            return (f"dry run of sweep {', '.join(self.tables)} (profile {profile}, seeds "
                    f"{','.join(map(str, self.seeds))}): {len(self.would_run)} would run, {len(skipped)} skipped "
                    "(ok record exists)" + "".join(f"\n  not run: {u}" for u in self.unavailable + self.invalid))
        lines = [f"sweep {', '.join(self.tables)} (profile {profile}, launcher {self.launcher}, seeds "
                 f"{','.join(map(str, self.seeds))}): {len(self.outcomes)} runs: {len(done)} done, "
                 f"{len(skipped)} skipped (ok record exists), {len(failed)} failed; {self.seconds:.1f} s"]
        if failed:
            lines.append("failed (recorded as failed where the run got that far; rerun the sweep to retry):")
            lines += [f"  {o.spec.key}: {_one_line(o.error)}" for o in failed]
        if self.invalid:
            lines.append("cannot start with these settings (fix them and rerun):")
            lines += [f"  {u}" for u in self.invalid]
        if self.unavailable:
            lines.append("not run (the grid names them, this bench does not implement them):")
            lines += [f"  {u}" for u in self.unavailable]
        return "\n".join(lines)


def _one_line(text: str, limit: int = 300) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


# --- planning --------------------------------------------------------------------------------------------
def _pick(requested: Sequence[str] | None, available: Sequence[str], kind: str) -> list[str]:
    if not requested:
        return list(available)
    for name in requested:
        if name not in available:
            raise unknown_name(f"{kind} of this table", name, available)
    return [n for n in available if n in requested]


def plan(tables: Sequence[str | Grid], profile: str = "tiny", seeds: Sequence[int] = (0, 1, 2),
         results_dir: str | Path = "results", tasks: Sequence[str] | None = None,
         methods: Sequence[str] | None = None, overrides: dict | None = None, force: bool = False,
         validate: Callable[[str, str, int, str, dict | None], Any] | None = None) -> Plan:
    """Expand grids into runs.  ``validate(task, method, seed, profile, overrides)`` may raise UserError
    for a (task, method) that cannot run with these settings; those land in ``invalid``."""
    from bench.registry import METHODS, TASKS

    grids: list[Grid] = []
    for t in tables:
        for g in ([t] if isinstance(t, Grid) else resolve([t])):
            if g not in grids:
                grids.append(g)
    all_methods = list(dict.fromkeys(m for g in grids for m in g.methods))
    all_tasks = list(dict.fromkeys(t for g in grids for t in g.tasks))
    want_methods = set(_pick(methods, all_methods, "method"))
    want_tasks = set(_pick(tasks, all_tasks, "task"))
    ov = tuple(sorted((overrides or {}).items()))
    runs, skipped, invalid, seen = [], [], [], set()
    missing: dict[str, int] = {}  # "method 'x'" / "task 'y'" -> runs it keeps from running
    for grid in grids:
        for task in grid.tasks:
            for method in grid.methods:
                if task not in want_tasks or method not in want_methods or (task, method) in seen:
                    continue
                seen.add((task, method))
                gaps = [f"task {task!r}"] * (task not in TASKS) + [f"method {method!r}"] * (method not in METHODS)
                for gap in gaps:
                    missing[gap] = missing.get(gap, 0) + len(seeds)
                if gaps:
                    continue
                if validate is not None:
                    try:
                        validate(task, method, seeds[0], profile, overrides or None)
                    except UserError as e:
                        invalid.append((f"{task} / {method} ({len(seeds)} run{'s' if len(seeds) != 1 else ''})", e))
                        continue
                suite = TASKS.get(task).suite
                for seed in seeds:
                    spec = RunSpec(task, suite, method, int(seed), profile, str(results_dir), ov, force)
                    (skipped if not force and _has_ok_record(spec) else runs).append(spec)
    if invalid and not runs and not skipped:
        k = len(invalid) - 1
        others = f" (and {k} more task/method pair{'s' if k > 1 else ''})" if k else ""
        label, e = invalid[0]
        raise UserError(f"no run of this sweep can start: {label}: {e.problem}{others}",
                        e.fix or "fix the settings, or see `bench list`")
    unavailable = [f"{gap} is not registered ({n} runs)" for gap, n in missing.items()]
    refused = [f"{label}: {e.problem}" + (f" -- {e.fix}" if e.fix else "") for label, e in invalid]
    return Plan(tuple(runs), tuple(skipped), tuple(unavailable), tuple(refused))


def startable(task: str, method: str, seed: int, profile: str, overrides: dict | None) -> None:
    """UserError for a run that cannot start: its settings (``resolve_run``: names, values, weights) or its
    demonstrations (missing, unreadable, fewer than the profile asks for)."""
    from bench.build import resolve_run
    from bench.demo_source import check_source

    check_source(resolve_run(task, method, seed, profile, overrides))


def _has_ok_record(spec: RunSpec) -> bool:
    """Whether the run's record (at its run key's path) is ok and made with what its settings resolve to
    today: the runner's own skip check (``bench.runkey.current_ok_record``)."""
    from bench.runkey import current_ok_record

    try:
        cfg = spec.config()
    except UserError:
        return False
    from bench.runkey import RunKey

    return current_ok_record(RunKey.of(cfg, spec.results_dir).record, cfg) is not None


# --- one run, in whatever process runs it ----------------------------------------------------------------
def execute(run_fn: RunFn | None, spec: RunSpec, threads: int = 0) -> Outcome:
    """Call the run function for ``spec``; never raises for a failing run (its error is the outcome's)."""
    if threads:
        _set_threads(threads)
    if run_fn is None:
        from bench.runner import run_one as run_fn
    if threads:
        _set_threads(threads)  # the runner imports torch: cap it now too
    t0 = time.time()
    try:
        rec = run_fn(spec.task, spec.method, spec.seed, profile=spec.profile, overrides=dict(spec.overrides) or None,
                     results_dir=spec.results_dir, force=spec.force)
    except KeyboardInterrupt:
        raise
    except Exception as e:  # noqa: BLE001 - a run that raises is reported, the sweep goes on
        msg = e.problem + (f" -- {e.fix}" if e.fix else "") if isinstance(e, UserError) else str(e)
        return Outcome(spec, "failed", f"{type(e).__name__}: {msg} (raised; no record written)", time.time() - t0)
    seconds = time.time() - t0
    if rec.get("status") == "ok":
        return Outcome(spec, "skipped" if rec.get("_skipped") else "done", "", seconds, rec.get("best"))
    err = rec.get("error") or {}
    return Outcome(spec, "failed", f"{err.get('type', 'Error')}: {err.get('message', 'no message')}", seconds)


# --- launchers -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SlurmOptions:
    #: Slurm partition; empty: the cluster's default.
    partition: str = ""
    gpus: int = 0
    cpus: int = 4
    #: Job time limit, minutes.
    time: int = 240
    mem_gb: int = 0
    #: Most array tasks running at once (0: no limit).
    array_parallelism: int = 0
    #: Where submitit keeps job scripts and logs; empty: <results>/slurm.
    folder: str = ""
    #: submitit cluster: None picks Slurm when present; "local" runs the jobs as local processes (tests),
    #: "debug" in this process.
    cluster: str | None = None
    #: Submit and return without waiting for the jobs (their records appear as they finish).
    wait: bool = True
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class RayOptions:
    #: Address of an existing cluster ("auto", "ray://host:10001"); empty: start a local one.
    address: str = ""
    #: CPUs each run asks for (and its torch threads); 0: one CPU of a local cluster of ``jobs`` CPUs,
    #: with cores // jobs threads, or one CPU on an existing cluster.
    cpus_per_run: int = 0
    gpus_per_run: float = 0.0
    #: Give up on runs not finished after this many seconds (0: wait for ever); they are reported failed.
    timeout_s: float = 0.0


#: What ``ray.init(address=...)`` takes: "auto" (the cluster this machine joined), "local" (a new one here),
#: a GCS address host:port, or a Ray Client address ray://host[:port] (port 10001 by default).
_RAY_HEAD = re.compile(r"(?P<client>ray://)?(?:\[(?P<ip6>[0-9A-Fa-f:.]+)\]|(?P<host>[\w.-]+))(?::(?P<port>\d{1,5}))?")


def _ray_head(address: str) -> tuple[str, int] | None:
    """(host, port) of a head address, None for "auto" / "local"; UserError for anything Ray would not parse
    (Ray itself retries a malformed one until its own timeout)."""
    if address in ("auto", "local"):
        return None
    m = _RAY_HEAD.fullmatch(address)
    if not m or (not m["client"] and not m["port"]):  # a GCS address needs its port
        raise UserError(f"bad --ray-address {address!r}",
                        "give 'auto' (the cluster this machine joined), host:port of a cluster's head "
                        "(e.g. 10.0.0.5:6379) or ray://host:10001; leave it out to start a local cluster")
    return m["ip6"] or m["host"], int(m["port"] or 10001)


def check_ray_address(address: str) -> None:
    """Refuse an address Ray would not parse, before a cluster is asked for anything."""
    if address:
        _ray_head(address)


def check_ray_reachable(address: str, timeout_s: float = 5.0) -> None:
    """A head address nothing answers at is refused in seconds (``ray.init`` retries it for minutes)."""
    import socket

    head = _ray_head(address) if address else None
    if head is None:
        return
    host, port = head
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as e:
        raise UserError(f"--ray-address {address!r}: nothing answers at {host}:{port} ({e.strerror or e})",
                        "start the cluster first (`ray start --head`) or check the head's address and port") from e


def _log_outcome(log: Callable[[str], None], i: int, n: int, o: Outcome) -> None:
    tail = f"best {o.best:.1f}" if o.best is not None else _one_line(o.error, 160)
    log(f"[{i}/{n}] {o.status:7s} {o.spec.key}  {tail}  ({o.seconds:.1f} s)")


def execute_group(run_fn: RunFn | None, specs: Sequence[RunSpec], threads: int = 0) -> list[Outcome]:
    """The seeds of one (task, method) in order, in one process: the first computes the frozen frames and
    features, the others read them from the cache."""
    return [execute(run_fn, spec, threads) for spec in specs]


def local_groups(runs: Sequence[RunSpec]) -> list[list[RunSpec]]:
    """Runs grouped by (task, method), groups ordered method by method across tasks, so workers running at
    the same time mostly need different tasks' frames (and never the same features)."""
    groups: dict[tuple[str, str], list[RunSpec]] = {}
    for spec in runs:
        groups.setdefault((spec.task, spec.method), []).append(spec)
    methods = list(dict.fromkeys(s.method for s in runs))
    return sorted(groups.values(), key=lambda g: methods.index(g[0].method))


def run_local(runs: Sequence[RunSpec], run_fn: RunFn | None, jobs: int,
              log: Callable[[str], None] = print) -> list[Outcome]:
    """A process pool (spawn: no forked torch/CUDA state) of ``jobs`` workers, each capped to
    cores // jobs threads (small models run fastest on one thread per process: measured 3x faster than two
    threads for the tiny SD U-Net), each working through (task, method) groups of seeds."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    if not runs:
        return []
    groups = local_groups(runs)
    jobs = max(1, min(jobs, len(groups)))
    threads = threads_per_job(jobs)
    outcomes = []
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"),
                             initializer=_set_threads, initargs=(threads,)) as pool:
        futures = {pool.submit(execute_group, run_fn, group, threads): group for group in groups}
        for fut in as_completed(futures):
            group = futures[fut]
            try:
                done = fut.result()
            except BrokenProcessPool as e:  # a worker died (killed, out of memory, segfault)
                done = [Outcome(spec, "failed", f"worker process died ({e}); no record written") for spec in group]
            except Exception as e:  # noqa: BLE001 - e.g. an unpicklable run function or result
                done = [Outcome(spec, "failed", f"{type(e).__name__}: {e} (in the worker pool; no record written)")
                        for spec in group]
            for o in done:
                outcomes.append(o)
                _log_outcome(log, len(outcomes), len(runs), o)
    return outcomes


def slurm_missing(options: SlurmOptions) -> bool:
    """The Slurm launcher would need sbatch, and this machine has none."""
    return options.cluster in (None, "slurm") and shutil.which("sbatch") is None


def run_slurm(runs: Sequence[RunSpec], run_fn: RunFn | None, options: SlurmOptions,
              log: Callable[[str], None] = print) -> list[Outcome]:
    """One submitit job per run (a Slurm job array)."""
    import submitit

    if not runs:
        return []
    if slurm_missing(options):
        # submitit would quietly fall back to running every job at once on this machine.
        raise UserError("the slurm launcher needs Slurm, and sbatch is not on this machine's PATH",
                        "run on a Slurm login node, use --launcher local, or --submitit-cluster local to try it here")
    folder = options.folder or str(Path(runs[0].results_dir) / "slurm" / "%j")
    executor = submitit.AutoExecutor(folder=folder, cluster=options.cluster)
    params: dict[str, Any] = dict(timeout_min=options.time, cpus_per_task=options.cpus, name="bench-sweep")
    if options.gpus:
        params["gpus_per_node"] = options.gpus
    if options.mem_gb:
        params["mem_gb"] = options.mem_gb
    if options.partition:
        params["slurm_partition"] = options.partition
    if options.array_parallelism:
        params["slurm_array_parallelism"] = options.array_parallelism
    params.update(options.extra)
    executor.update_parameters(**params)
    threads = max(1, options.cpus)
    with executor.batch():
        jobs = [executor.submit(execute, run_fn, spec, threads) for spec in runs]
    log(f"submitted {len(jobs)} job(s) to {executor.cluster}: {', '.join(str(j.job_id) for j in jobs[:5])}"
        + (" ..." if len(jobs) > 5 else "") + f"; logs in {folder}")
    if not options.wait:
        return []
    outcomes = []
    for spec, job in zip(runs, jobs):
        try:
            o = job.result()
        except Exception as e:  # noqa: BLE001 - job killed, timed out, node failure
            o = Outcome(spec, "failed", f"job {job.job_id} did not finish: {_one_line(e, 400)}; no record written")
        outcomes.append(o)
        _log_outcome(log, len(outcomes), len(runs), o)
    return outcomes


def run_ray(runs: Sequence[RunSpec], run_fn: RunFn | None, jobs: int, options: RayOptions,
            log: Callable[[str], None] = print) -> list[Outcome]:
    """Ray tasks on an existing cluster (``address``) or on a local one started for this sweep."""
    import ray

    if not runs:
        return []
    started = False
    if not ray.is_initialized():
        if options.address:
            try:
                ray.init(address=options.address, log_to_driver=False)
            except ConnectionError as e:  # "auto" with no cluster on this machine
                raise UserError(f"--ray-address {options.address!r}: {_one_line(e, 200)}",
                                "start the cluster first (`ray start --head`), or give its head's host:port") from e
        else:
            ray.init(num_cpus=max(1, jobs), include_dashboard=False, log_to_driver=False)
        started = True
    try:
        # A task asking for more CPUs than the cluster has would wait for ever: ask for one unless told.
        cpus = options.cpus_per_run or 1
        threads = options.cpus_per_run or (threads_per_job(jobs) if not options.address else 1)
        remote = ray.remote(num_cpus=cpus, num_gpus=options.gpus_per_run, max_retries=0)(execute)
        pending = {remote.remote(run_fn, spec, threads): spec for spec in runs}
        outcomes = []
        deadline = time.time() + options.timeout_s if options.timeout_s else None
        while pending:
            left = None if deadline is None else max(0.0, deadline - time.time())
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=left)
            if not ready:  # deadline passed
                for ref, spec in pending.items():
                    ray.cancel(ref, force=True)
                    outcomes.append(Outcome(spec, "failed", f"not finished after {options.timeout_s:.0f} s "
                                                            "(--ray-timeout); no record written"))
                break
            for ref in ready:
                spec = pending.pop(ref)
                try:
                    o = ray.get(ref)
                except Exception as e:  # noqa: BLE001 - worker crash, unpicklable function
                    o = Outcome(spec, "failed", f"ray task failed: {_one_line(e, 400)}; no record written")
                outcomes.append(o)
                _log_outcome(log, len(outcomes), len(runs), o)
        return outcomes
    finally:
        if started:
            ray.shutdown()


# --- the sweep -------------------------------------------------------------------------------------------
def sweep(tables: Sequence[str | Grid], launcher: str = "local", profile: str = "tiny",
          seeds: Sequence[int] | None = None, jobs: int | None = None, results_dir: str | Path = "results",
          tasks: Sequence[str] | None = None, methods: Sequence[str] | None = None,
          overrides: dict | None = None, force: bool = False, run_fn: RunFn | None = None,
          slurm: SlurmOptions = SlurmOptions(), ray: RayOptions = RayOptions(),
          log: Callable[[str], None] = print, dry_run: bool = False) -> Summary:
    """Run every missing run of ``tables``; returns the summary (also what ``bench sweep`` prints).

    With the default run function each (task, method) is first checked by ``startable`` (settings and
    demonstrations), so a bad setting fails before any work; an injected ``run_fn`` skips that check."""
    from bench.profiles import get_profile

    if launcher not in LAUNCHERS:
        raise unknown_name("launcher", launcher, LAUNCHERS)
    seeds = tuple(int(s) for s in (seeds if seeds is not None else get_profile(profile).seeds))
    if not seeds:
        raise UserError("no seeds", "give --seeds 0,1,2")
    validate = startable if run_fn is None else None
    t0 = time.time()
    p = plan(tables, profile, seeds, results_dir, tasks, methods, overrides, force, validate)
    names = tuple(t if isinstance(t, str) else t.name for t in tables)
    skipped = [Outcome(s, "skipped") for s in p.skipped]
    labels = _labels(p.runs + p.skipped)
    if dry_run:
        if p.runs:  # what the real sweep would refuse, the dry run refuses too (it creates nothing)
            from bench.io import check_writable_dir

            check_writable_dir(results_dir, "--results-dir")
        for s in p.skipped:
            log(f"skip {s.key} (ok record exists)")
        for s in p.runs:
            log(f"would run {s.key}")
        if p.runs:
            from bench.estimate import estimate

            log(estimate(p.runs).line(jobs or available_cores()))
        if p.runs and launcher == "slurm" and slurm_missing(slurm):  # a plan may be made anywhere
            log("note: sbatch is not on this machine's PATH: the real sweep needs a Slurm login node "
                "(or --submitit-cluster local to try it here)")
        return Summary(names, launcher, profile, seeds, tuple(skipped), p.unavailable, time.time() - t0,
                       p.invalid, would_run=p.runs, dry_run=True, labels=labels)
    configs = [spec.config() for spec in p.runs]
    if p.runs:
        from bench.io import check_writable_dir
        from bench.runkey import RunKey

        check_writable_dir(results_dir, "--results-dir")
        for cfg in configs:  # a file where a run's folders go: refused now, not after that run's work
            RunKey.of(cfg, results_dir).check_outputs()
    jobs = jobs or available_cores()
    # A profile's own torch_threads wins over the share of the cores (bench.runner.torch_threads).
    threads = sorted({cfg.profile.torch_threads or threads_per_job(jobs) for cfg in configs}) or [threads_per_job(jobs)]
    log(f"sweep {', '.join(names)}: {len(p.runs)} to run, {len(p.skipped)} with records, launcher {launcher}"
        + (f", {_count(min(jobs, max(1, len(local_groups(p.runs)))), 'job')} x {'/'.join(map(str, threads))} "
           f"thread{'s' if threads != [1] else ''}" if launcher == "local" else ""))
    for gap in p.unavailable + p.invalid:  # said now, not only in the summary hours later
        log(f"  not run: {gap}")
    if p.runs:
        from bench.estimate import estimate

        log(estimate(p.runs).line(min(jobs, max(1, len(local_groups(p.runs)))) if launcher == "local" else jobs))
    if launcher == "local":
        done = run_local(p.runs, run_fn, jobs, log)
    elif launcher == "slurm":
        done = run_slurm(p.runs, run_fn, slurm, log)
    else:
        done = run_ray(p.runs, run_fn, jobs, ray, log)
    order = {s.key: i for i, s in enumerate(p.skipped + p.runs)}
    outcomes = sorted(skipped + done, key=lambda o: order[o.spec.key])
    return Summary(names, launcher, profile, seeds, tuple(outcomes), p.unavailable, time.time() - t0, p.invalid,
                   labels=labels)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _labels(specs: Sequence[RunSpec]) -> tuple[str, ...]:
    """The profile labels of ``specs`` (one per distinct set of overrides; settings are checked by then)."""
    out: dict[str, None] = {}
    for spec in specs:
        try:
            out[spec.run_key().label] = None
        except UserError:
            continue
    return tuple(out)


def logging_overrides(tensorboard: bool = False, wandb: bool = False, wandb_project: str = "",
                      wandb_entity: str = "") -> dict[str, Any]:
    """Experiment-logging settings, off by default, handed to the run function as ``logging.*`` overrides
    (the trainer honours them; this module only plumbs them through)."""
    out: dict[str, Any] = {}
    if tensorboard:
        out["logging.tensorboard"] = True
    if wandb:
        out["logging.wandb"] = True
        if wandb_project:
            out["logging.wandb_project"] = wandb_project
        if wandb_entity:
            out["logging.wandb_entity"] = wandb_entity
    return out


__all__ = ["RunSpec", "Outcome", "Plan", "Summary", "SlurmOptions", "RayOptions", "check_ray_address", "check_ray_reachable", "plan", "sweep", "execute",
           "run_local", "run_slurm", "run_ray", "logging_overrides", "LAUNCHERS"]