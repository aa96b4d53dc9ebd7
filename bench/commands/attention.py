"""bench attention: cross-attention maps of the U-Net per context token over a demo episode (a PNG)."""
from __future__ import annotations

from bench.commands._lists import name_list
from bench.commands.run import PROFILE_HELP
from bench.errors import UserError


def add_parser(sub):
    p = sub.add_parser(
        "attention", help="plot the U-Net's cross-attention maps per token over a demo episode",
        description="Examples: bench attention --task relocate --method orca --run results/checkpoints/...pt; "
                    "bench attention --task button-press-topdown --method text-caption (tiny models, no run); "
                    "bench attention --task relocate --method scr --scores both (Fig. A: <bos>/<eos> weights and "
                    "pre-softmax scores)")
    p.add_argument("--task", help="a task (taken from the run when --run is given)")
    p.add_argument("--method", help="an SD-based method (taken from the run when --run is given)")
    p.add_argument("--run", help="a run's checkpoint (results/checkpoints/...pt) or its record JSON; "
                                 "without it the condition is freshly built (untrained if learnable)")
    p.add_argument("--seed", type=int, default=None, help="the run seed (default 0; taken from the run with --run)")
    p.add_argument("--profile", default=None, help=PROFILE_HELP + "; not with --run (the run names its own)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a setting")
    p.add_argument("--episode", type=int, default=0, help="which demo episode (default 0)")
    p.add_argument("--columns", type=int, default=6, help="frames shown, evenly spaced over the episode")
    p.add_argument("--visual-tokens", help="ORCA: 1-based visual-prompt tokens to show, e.g. 3,11 "
                                           "(default: the 2 whose maps change most over time)")
    p.add_argument("--words", help="text conditions: words to show, e.g. button,press (default: content words)")
    p.add_argument("--resolution", type=int, default=None, help="map side the layers are averaged at "
                                                                  "(default: the largest, the latent grid)")
    p.add_argument("--scores", default="softmax", choices=("softmax", "pre-softmax", "both"),
                   help="what the maps show: softmax weights (default), pre-softmax scores q.k/sqrt(d) (the raw "
                        "attention scores of the paper's Fig. A), or both, row by row")
    p.add_argument("--out", help="PNG path (default results/figures/attention/<profile>-<task>-<method>-seed<s>.png)")
    return p


def _ints(text: str | None, flag: str):
    if text is None:
        return None
    try:
        values = [int(v) for v in name_list(text, flag, "token", "3,11")]
    except ValueError as e:
        raise UserError(f"bad {flag} {text!r}", f"give comma-separated integers, e.g. {flag} 3,11") from e
    if min(values) < 1:  # name_list refused an empty list
        raise UserError(f"bad {flag} {text!r}", f"tokens count from 1: give e.g. {flag} 3,11")
    return values


def run(args) -> int:
    from bench.attention import run_figure
    from bench.config import parse_assignments

    if args.columns < 1:
        raise UserError(f"bad --columns {args.columns}", "show at least one frame")
    if args.run and args.seed is not None:
        raise UserError("--seed with --run", "drop --seed: a run's checkpoint holds its own seed")
    if args.run and args.profile is not None:  # it would be ignored, a misspelled one too
        raise UserError("--profile with --run", "drop --profile: a run's checkpoint holds its own profile")
    if args.resolution is not None and args.resolution < 1:
        raise UserError(f"bad --resolution {args.resolution}", "give a map side of 1 or more, e.g. 8 (or leave it out)")
    from bench.io import check_writable_dir, check_writable_file

    if args.out:
        check_writable_file(args.out, "--out", suffix=".png")
    else:  # the default place (bench.attention.run_figure), relative to the current folder
        from bench.attention import DEFAULT_FOLDER

        check_writable_dir(DEFAULT_FOLDER, "the default --out's folder")
    path, notes = run_figure(
        args.task, args.method, seed=args.seed or 0, profile=args.profile or "tiny", overrides=parse_assignments(args.set),
        run=args.run, columns=args.columns, episode=args.episode,
        visual_tokens=_ints(args.visual_tokens, "--visual-tokens"),
        words=name_list(args.words, "--words", "word", "button,press"),
        out=args.out, resolution=args.resolution, scores=args.scores)
    for note in notes:
        print(f"note: {note}")
    print(path)
    return 0
