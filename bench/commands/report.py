"""bench report: one static HTML page of every table, figure and provenance that results/ holds."""
from __future__ import annotations


def add_parser(sub):
    p = sub.add_parser(
        "report", help="build one static HTML page from results/ (tables, figures, probe, attention, provenance)",
        description="Examples: bench report; bench report --profile paper --out /tmp/report/index.html")
    p.add_argument("--profile", default="tiny",
                   help="whose records to show: a profile or an override label under results/runs (default tiny)")
    p.add_argument("--out", default=None, help="the page (default <results-dir>/report/index.html); its images "
                                               "go to <name>_files/ beside it")
    p.add_argument("--results-dir", default="results")
    return p


def run(args) -> int:
    from bench.io import require_path
    from bench.records import check_profile_label
    from bench.report import build_report

    if args.out is not None:  # "" would fall back to the default page unasked
        require_path(args.out, "--out", "give --out a path ending in .html, or leave --out out")
    profile = check_profile_label(args.results_dir, args.profile)  # a profile, or an override label with records
    if args.out:
        from bench.io import check_writable_file

        check_writable_file(args.out, "--out", suffix=".html")
    print(build_report(args.results_dir, profile, args.out))
    return 0
