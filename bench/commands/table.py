"""bench table NAME...: render a table from records (Markdown, LaTeX, CSV, learning curves, bar charts),
each method beside SCR (paired), optionally beside the paper's reported numbers."""
from __future__ import annotations

import sys

from bench.commands.run import PROFILE_HELP
from bench.errors import UserError


def add_parser(sub):
    p = sub.add_parser(
        "table", help="render a table from records into results/tables/<profile>/",
        description="Examples: bench table table1; bench table table2 --format all --compare paper; "
                    "bench table all --profile paper; bench table --list")
    p.add_argument("tables", nargs="*", metavar="NAME", help="grid name(s) (table1 ... table5, appendix grids) or all")
    p.add_argument("--profile", default="tiny", help=PROFILE_HELP)
    p.add_argument("--format", default="markdown",
                   help="markdown (default), latex, csv, or all (all three plus the learning-curve and bar PNGs)")
    p.add_argument("--compare", default=None, metavar="paper",
                   help="also render measured vs the paper's numbers (results/paper) with the difference")
    p.add_argument("--results-dir", default="results")
    p.add_argument("--list", action="store_true", help="list the grids and the paper tables they mirror")
    p.add_argument("--quiet", action="store_true", help="write the files, print only their paths")
    return p


def run(args) -> int:
    from bench.errors import unknown_name
    from bench.grids import GRIDS, resolve
    from bench.profiles import get_profile
    from bench.tables import FORMATS, RENDERERS, build_table, compare_markdown, has_paired, paired_markdown, write_outputs

    if args.list:
        for g in GRIDS:
            print(f"{g.name:14s} {g.paper_table or 'own':8s} {len(g.methods)} methods x {len(g.tasks)} tasks  "
                  f"{g.caption.split(':')[0]}")
        return 0
    if not args.tables:
        raise UserError("no table given", "name one, e.g. `bench table table1`, or see `bench table --list`")
    fmt = args.format
    if fmt != "all" and fmt not in FORMATS:
        raise unknown_name("format", fmt, FORMATS + ("all",))
    if args.compare not in (None, "paper"):
        raise unknown_name("comparison", args.compare, ("paper",))
    from pathlib import Path

    from bench.io import check_writable_dir
    from bench.records import check_profile_label, record_labels

    if not (Path(args.results_dir) / "runs").is_dir():  # a misspelled folder would render an empty table, exit 0
        raise UserError(f"no results folder {str(args.results_dir)!r}" if not Path(args.results_dir).is_dir()
                        else f"{str(args.results_dir)!r} holds no runs/ folder (no records to render)",
                        "give --results-dir a folder that holds runs/ (results/ of the repository by default), "
                        "or make records first (`bench run ...`, `bench sweep ...`)")
    check_writable_dir(args.results_dir, "--results-dir")  # the tables are written under it
    profile = check_profile_label(args.results_dir, args.profile)  # a profile, or an override label with records
    formats = FORMATS if fmt == "all" else (fmt,)
    if args.compare:  # before any table is written; `all` compares the paper's grids and skips one's own
        from bench.table_compare import check_comparable

        for grid in resolve([n for n in args.tables if n != "all"]):
            check_comparable(grid)
    for grid in resolve(args.tables):
        table = build_table(grid, args.results_dir, profile)
        compare = args.compare if grid.in_paper else None
        paths = write_outputs(table, formats, args.results_dir, compare=compare, figure=fmt == "all")
        if not args.quiet:
            print(RENDERERS["markdown" if fmt == "all" else fmt](table))
            if has_paired(table):
                print(paired_markdown(table))
            if compare:
                print(compare_markdown(table))
        print("wrote " + ", ".join(str(p) for p in paths))
        if table.seeds_range()[1] == 0:  # records made with --set live under their own label
            others = [label for label in record_labels(args.results_dir) if label.startswith(f"{profile}-")]
            if others:
                print(f"note: no records of {grid.name} under profile {profile!r}; runs made with result-changing "
                      f"--set settings are under their own labels: {', '.join(others)} (e.g. `bench table "
                      f"{grid.name} --profile {others[0]}`)", file=sys.stderr)
    return 0
