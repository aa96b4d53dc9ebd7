"""bench figure NAME: the paper's figures that are drawn from records (tables have `bench table`)."""
from __future__ import annotations

from bench.commands._lists import name_list
from bench.errors import UserError

#: Figure name -> what it shows.  Cross-attention figures (Fig. 1 b/c, 5, A, B) need a model: `bench attention`.
FIGURES = {"fig3a": "Fig. 3(a): null condition (SCR) vs Text (Simple) / Text (Caption), per task"}


def add_parser(sub):
    p = sub.add_parser("figure", help="draw a paper figure from records (PNG + its numbers as CSV)",
                       description="Example: bench figure fig3a --profile tiny.  Attention-map figures: "
                                   "`bench attention` (--scores pre-softmax for Fig. A).")
    p.add_argument("name", nargs="?", help=f"figure: {', '.join(FIGURES)}")
    p.add_argument("--profile", default="tiny", help="profile label of the records (tiny, small, paper, tiny-<hash>)")
    p.add_argument("--results-dir", default="results")
    p.add_argument("--tasks", help="comma-separated tasks (default: Table 1 and Table 2's tasks with records)")
    p.add_argument("--out", help="PNG path (default <results>/figures/<profile>/<name>.png)")
    p.add_argument("--list", action="store_true", help="list the figures")
    return p


def run(args) -> int:
    from bench.errors import unknown_name

    if args.list:
        if args.name:
            raise UserError(f"--list lists every figure; it takes no name ({args.name!r})",
                            "run `bench figure --list` alone, or drop --list to draw one")
        for name, what in FIGURES.items():
            print(f"{name:8s} {what}")
        return 0
    if not args.name:
        raise UserError("no figure given", f"name one: {', '.join(FIGURES)} (or --list)")
    if args.name not in FIGURES:
        raise unknown_name("figure", args.name, FIGURES)
    from bench.fig3a import write_fig3a
    from bench.records import check_profile_label
    from bench.registry import TASKS

    check_profile_label(args.results_dir, args.profile)  # a profile, or an override label with records

    tasks = name_list(args.tasks, "--tasks", "task", "walker-stand,hammer", "every task with records")
    for t in tasks or []:
        TASKS.get(t)
    if args.out:
        from bench.io import check_writable_file

        check_writable_file(args.out, "--out", suffix=".png")
    path, frame = write_fig3a(args.results_dir, args.profile, tasks, args.out)
    print(f"wrote {path} ({frame['task'].nunique()} tasks, {len(frame)} bars) and {path.with_suffix('.csv')}")
    return 0
