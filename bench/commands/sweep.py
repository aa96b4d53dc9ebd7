"""bench sweep TABLE...: run every missing (task, method, seed) of a table's grid through a launcher."""
from __future__ import annotations


from bench.commands.run import PROFILE_HELP, add_device_argument


def add_parser(sub):
    p = sub.add_parser(
        "sweep", help="run a table's grid (tasks x methods x seeds); skips runs whose record exists",
        description="Examples: bench sweep table1 --jobs 2; bench sweep table2 --launcher slurm "
                    "--slurm-partition gpu --slurm-gpus 1; bench sweep table4 --launcher ray --ray-address auto")
    p.add_argument("tables", nargs="+", metavar="TABLE", help="grid name(s) (table1 ... table5, appendix grids) or all")
    p.add_argument("--launcher", default="local", help="local (process pool, default), slurm (submitit) or ray")
    p.add_argument("--profile", default="tiny", help=PROFILE_HELP)
    p.add_argument("--seeds", default=None, help="comma-separated seeds (default: the profile's seeds)")
    p.add_argument("--jobs", type=int, default=None,
                   help="runs at once (local and local Ray; default: the CPU cores; each gets cores/jobs threads)")
    add_device_argument(p)
    p.add_argument("--results-dir", default="results")
    p.add_argument("--tasks", default=None, help="comma-separated subset of the grid's tasks")
    p.add_argument("--methods", default=None, help="comma-separated subset of the grid's methods")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a setting of every run")
    p.add_argument("--config", help="a JSON/YAML file of {section: {key: value}} overrides")
    p.add_argument("--force", action="store_true", help="redo runs whose ok record exists")
    p.add_argument("--dry-run", action="store_true", help="print the runs that would start, start none")
    g = p.add_argument_group("experiment logging (off by default; passed to every run as logging.* settings)")
    g.add_argument("--tensorboard", action="store_true", help="write TensorBoard event files")
    g.add_argument("--wandb", action="store_true", help="log to Weights & Biases")
    g.add_argument("--wandb-project", default="", help="W&B project")
    g.add_argument("--wandb-entity", default="", help="W&B entity (never hard-coded)")
    s = p.add_argument_group("slurm (submitit)")
    s.add_argument("--slurm-partition", default="")
    s.add_argument("--slurm-gpus", type=int, default=0, help="GPUs per job")
    s.add_argument("--slurm-cpus", type=int, default=4, help="CPUs per job (= torch threads)")
    s.add_argument("--slurm-time", type=int, default=240, help="time limit per job, minutes")
    s.add_argument("--slurm-mem-gb", type=int, default=0)
    s.add_argument("--slurm-array-parallelism", type=int, default=0, help="most jobs running at once (0: no limit)")
    s.add_argument("--slurm-folder", default="", help="job scripts and logs (default: RESULTS/slurm)")
    s.add_argument("--submitit-cluster", default=None,
                   help="submitit cluster: default picks slurm; 'local' runs jobs as local processes")
    s.add_argument("--no-wait", action="store_true", help="submit and exit; records appear as jobs finish")
    r = p.add_argument_group("ray")
    r.add_argument("--ray-address", default="", help="an existing cluster ('auto', 'ray://host:10001'); "
                                                     "default: start a local one")
    r.add_argument("--ray-cpus-per-run", type=int, default=0,
                   help="CPUs (= torch threads) per run (default: 1 CPU; a local cluster gives cores/jobs threads)")
    r.add_argument("--ray-gpus-per-run", type=float, default=0.0)
    r.add_argument("--ray-timeout", type=float, default=0.0, help="seconds before unfinished runs are given up")
    # each launcher's own flags with their defaults: one given with another launcher is refused, not ignored
    p.set_defaults(_launcher_flags={name: {a.dest: a.default for a in group._group_actions}
                                    for name, group in (("slurm", s), ("ray", r))})
    return p


#: submitit's AutoExecutor clusters (``--submitit-cluster``).
SUBMITIT_CLUSTERS = ("slurm", "local", "debug")


def check_flags_apply(args) -> None:
    """A launcher's flags only with that launcher; W&B's project and entity only with --wandb."""
    from bench.errors import UserError, unknown_name
    from bench.sweep import LAUNCHERS

    if args.launcher not in LAUNCHERS:  # named first: "--slurm-gpus with launcher slrum" would mislead
        raise unknown_name("launcher", args.launcher, LAUNCHERS)
    for launcher, flags in getattr(args, "_launcher_flags", {}).items():
        given = [d for d, default in flags.items() if getattr(args, d) != default]
        if given and args.launcher != launcher:
            flag = "--" + given[0].replace("_", "-")
            raise UserError(f"{flag} is a {launcher} setting, but the launcher is {args.launcher}",
                            f"add --launcher {launcher}, or drop {flag}")
    if args.jobs is not None and args.launcher == "slurm":  # each Slurm job is one run, on its own node
        raise UserError("--jobs sets local or Ray worker processes, but the launcher is slurm",
                        "drop --jobs (--slurm-array-parallelism caps how many jobs run at once)")
    if args.submitit_cluster not in (None, *SUBMITIT_CLUSTERS):
        raise unknown_name("submitit cluster", args.submitit_cluster, SUBMITIT_CLUSTERS)
    extra = [f for f, v in (("--wandb-project", args.wandb_project), ("--wandb-entity", args.wandb_entity)) if v]
    if extra and not args.wandb:
        raise UserError(f"{extra[0]} without --wandb", "add --wandb to log to Weights & Biases, or drop it")


def run(args) -> int:
    from bench.commands.run import collect_overrides, default_seeds, parse_seeds
    from bench.profiles import get_profile
    from bench.commands._lists import name_list
    from bench.sweep import RayOptions, SlurmOptions, logging_overrides, sweep

    from bench.errors import UserError

    profile = get_profile(args.profile)
    if args.jobs is not None and args.jobs < 1:
        raise UserError(f"bad --jobs {args.jobs}", "give --jobs 1 or more (default: the CPU cores)")
    for flag, value, least in (("--slurm-gpus", args.slurm_gpus, 0), ("--slurm-cpus", args.slurm_cpus, 1),
                               ("--slurm-time", args.slurm_time, 1), ("--slurm-mem-gb", args.slurm_mem_gb, 0),
                               ("--slurm-array-parallelism", args.slurm_array_parallelism, 0),
                               ("--ray-cpus-per-run", args.ray_cpus_per_run, 0),
                               ("--ray-gpus-per-run", args.ray_gpus_per_run, 0), ("--ray-timeout", args.ray_timeout, 0)):
        if not value >= least:  # before a cluster is asked for anything
            raise UserError(f"bad {flag} {value}", f"give {flag} {least} or more (see `bench sweep --help`)")
    check_flags_apply(args)
    if args.slurm_folder:  # job scripts and logs: a file there is a submitit traceback after planning
        from bench.io import check_writable_dir

        check_writable_dir(args.slurm_folder, "--slurm-folder")
    if args.ray_address:
        from bench.sweep import check_ray_address, check_ray_reachable

        check_ray_address(args.ray_address)
        if not args.dry_run:
            check_ray_reachable(args.ray_address)
    tasks = name_list(args.tasks, "--tasks", "task", "walker-stand,reacher-easy", "the whole grid")
    methods = name_list(args.methods, "--methods", "method", "scr,orca", "the whole grid")
    overrides = collect_overrides(args)
    overrides.update(logging_overrides(args.tensorboard, args.wandb, args.wandb_project, args.wandb_entity))
    if args.launcher == "local" and not args.dry_run:  # runs start here: CUDA must be here (slurm/ray: on the nodes)
        from bench.build import SECTIONS
        from bench.config import split_sections
        from bench.device import resolve_device

        resolve_device(str(split_sections(dict(overrides), SECTIONS)["profile"].get("device", profile.device)))
    seeds = parse_seeds(args.seeds, default_seeds(profile, overrides))
    summary = sweep(
        args.tables, launcher=args.launcher, profile=profile.name, seeds=seeds,
        jobs=args.jobs, results_dir=args.results_dir, tasks=tasks, methods=methods,
        overrides=overrides or None, force=args.force, dry_run=args.dry_run,
        slurm=SlurmOptions(partition=args.slurm_partition, gpus=args.slurm_gpus, cpus=args.slurm_cpus,
                           time=args.slurm_time, mem_gb=args.slurm_mem_gb,
                           array_parallelism=args.slurm_array_parallelism, folder=args.slurm_folder,
                           cluster=args.submitit_cluster, wait=not args.no_wait),
        ray=RayOptions(address=args.ray_address, cpus_per_run=args.ray_cpus_per_run,
                       gpus_per_run=args.ray_gpus_per_run, timeout_s=args.ray_timeout),
    )
    print(summary.format())
    return 0 if summary.ok else 1
