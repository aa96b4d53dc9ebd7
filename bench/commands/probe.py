"""bench probe: linear probes of frozen features to the simulator state, pretrained vs random twins.

Writes results/probe/probe.{csv,md,json,png} (a subset of ``--rows``: results/probe/<rows>/).  See
bench/probe.py for the protocol.
"""
from __future__ import annotations

DEFAULTS = {"profile": "small", "rows": "all", "seeds": "0,1", "train_frames": "300"}


def add_parser(sub):
    p = sub.add_parser("probe", help="ridge probes from frozen features to the simulator state (pretrained vs random)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--profile", default=DEFAULTS["profile"], help=f"profile whose encoder weights are probed (default {DEFAULTS['profile']})")
    p.add_argument("--task", action="append", default=None, help="tasks (repeatable; default all twelve)")
    p.add_argument("--rows", default=DEFAULTS["rows"], help="all | backbones | sd (SD per layer and timestep) | encoder names "
                   "(their pretrained and random rows), comma-separated")
    p.add_argument("--seeds", default=DEFAULTS["seeds"], help=f"seeds of the random twins (default {DEFAULTS['seeds']})")
    p.add_argument("--train-frames", default=DEFAULTS["train_frames"], metavar="N|all",
                   help="probe training frames per task, evenly spaced over the recipes' split, or all of it (about "
                        f"1,100-1,250 a task) (default {DEFAULTS['train_frames']})")
    p.add_argument("--out", default=None,
                   help="output folder (default results/probe for --rows all, else results/probe/<rows>)")
    p.add_argument("--update", default=None, metavar="ENCODERS",
                   help="re-probe only these encoders' rows (comma-separated, e.g. siglip after retraining it) and "
                        "keep every other row of the table already in the output folder, which must have been "
                        "made with the same --rows, --task, --seeds and --train-frames")
    p.add_argument("--weights", action="append", default=[], metavar="ENCODER=PATH",
                   help="probe these weights for ENCODER instead of the profile's, e.g. siglip=/tmp/w/siglip-small "
                        "after `bench pretrain siglip-small --out /tmp/w` (repeatable; needs --out)")
    return p


def regenerate_command(args) -> str:
    """The ``bench probe`` command line that writes this output again: every flag that differs from its default,
    in the parser's order (a caption's "Regenerate:" line, so a table made with --seeds 0 does not claim the
    default seeds)."""
    import shlex

    parts = ["bench", "probe"]
    given = (("profile", [args.profile]), ("task", args.task or []), ("rows", [args.rows]), ("seeds", [args.seeds]),
             ("train_frames", [args.train_frames]), ("out", [args.out]), ("weights", args.weights))
    for flag, values in given:
        parts += [a for v in values if v is not None and v != DEFAULTS.get(flag)
                  for a in (f"--{flag.replace('_', '-')}", v)]
    return " ".join(shlex.quote(p) for p in parts)


def parse_train_frames(text: str) -> int | None:
    """``--train-frames``: a count of at least 10, or "all" (None)."""
    from bench.errors import UserError

    value = text.strip().lower()
    if value == "all":
        return None
    if not value.isdigit() or int(value) < 10:
        raise UserError(f"bad --train-frames {text!r}", "give a count of 10 or more, e.g. 300, or all")
    return int(value)


def with_weights(prof, given: list[str], rows, out):
    """(``prof`` with each ``--weights ENCODER=PATH`` as that encoder's weights, {encoder: absolute path});
    UserError on a malformed item, an encoder no probed row reads, or no ``--out`` (results/probe holds the
    numbers of the shipped weights)."""
    import dataclasses
    from pathlib import Path

    from bench.errors import UserError

    if not given:
        return prof, {}
    if out is None:
        raise UserError("--weights without --out", "give --out DIR: results/probe keeps the shipped weights' numbers")
    probed = sorted({r.encoder for r in rows})
    settings, paths = dict(prof.encoder_settings), {}
    for item in given:
        name, sep, path = item.partition("=")
        if not sep or not name.strip() or not path.strip():
            raise UserError(f"bad --weights {item!r}", "give ENCODER=PATH, e.g. --weights siglip=/tmp/w/siglip-small")
        name = name.strip()
        if name not in probed:
            raise UserError(f"--weights {item!r}: no probed row reads encoder {name!r}",
                            f"name one of {', '.join(probed)}, or add its rows to --rows")
        paths[name] = str(Path(path.strip()).expanduser().resolve())
        settings[name] = {**settings.get(name, {}), "weights": paths[name]}
    return dataclasses.replace(prof, encoder_settings=settings), dict(sorted(paths.items()))


CSV_FIELDS = ["row", "family", "task", "seed", "dims", "train_frames", "r2", "val_r2", "alpha"]


def kept_results(out, rows, encoders: list[str], header: dict) -> tuple[list[dict], dict]:
    """``--update``: (the results of ``out``'s table for every row whose encoder is not in ``encoders``, its
    probe.json); raw pixels are always re-probed: they are cheap.  UserError, before any work, when the folder
    holds no table, one made with other tasks, seeds, frame count or profile than ``header``, or one with other
    rows than ``rows``."""
    import csv
    import json

    from bench.errors import UserError
    from bench.probe import PIXELS_ROW

    probed = sorted({r.encoder for r in rows})
    unknown = [e for e in encoders if e not in probed]
    if unknown:
        raise UserError(f"--update {','.join(unknown)}: no probed row reads that encoder",
                        f"name encoders of --rows: {', '.join(probed)}")
    table, meta = out / "probe.csv", out / "probe.json"
    if not (table.is_file() and meta.is_file()):
        raise UserError(f"--update: {out} holds no probe table (probe.csv and probe.json)",
                        "run the full command first (without --update), or give the folder of the table to update")
    made = json.loads(meta.read_text())
    for key in ("profile", "tasks", "seeds", "train_frames"):
        if key not in made:
            raise UserError(f"--update: {out}'s table does not record its {key} (made by an older bench probe)",
                            "run the full command (without --update) once to remake it")
        if made[key] != header[key]:
            raise UserError(f"--update: {out}'s table has {key} {made[key]!r}, this command {header[key]!r}",
                            "give the flags of the table's own Regenerate line (probe.md's caption), plus --update")
    with table.open(newline="") as f:
        stored = list(csv.DictReader(f))
    extra = sorted({r["row"] for r in stored} - {r.label for r in rows} - {PIXELS_ROW})
    if extra:
        raise UserError(f"--update: {out}'s table has rows this command does not probe: {', '.join(extra)}",
                        "give the --rows of the table's own Regenerate line (probe.md's caption)")
    wanted = {r.label for r in rows if r.encoder not in encoders}
    types = {"seed": int, "dims": int, "train_frames": int, "r2": float, "val_r2": float, "alpha": float}
    kept = [{k: types[k](v) if k in types and v != "" else v for k, v in r.items()} for r in stored
            if r["row"] in wanted]
    missing = sorted(wanted - {r["row"] for r in kept})
    if missing:
        raise UserError(f"--update: {out}'s table lacks rows {', '.join(missing)}",
                        "run the full command (without --update) to make every row")
    return kept, made


def output_folder(rows: list[str], out: str | None):
    """``--out``, else results/probe for every row and results/probe/<rows> for a subset, so that probing a
    few rows never overwrites the full committed table; ``rows`` as ``name_list`` read them (stripped)."""
    from pathlib import Path

    from bench.provenance import REPO_ROOT

    default = REPO_ROOT / "results" / "probe"
    return Path(out) if out else default if rows == ["all"] else default / "+".join(rows)


def run(args) -> int:
    import csv
    import io
    from pathlib import Path

    import torch

    from bench import probe
    from bench.commands._lists import name_list
    from bench.errors import UserError
    from bench.io import write_json, write_text
    from bench.profiles import get_profile
    from bench.provenance import git_commit, machine, package_versions
    from bench.registry import TASKS
    from pretraining.corpus import TASK_NAMES

    prof = get_profile(args.profile)
    if prof.model_size != "full":
        raise UserError(f"profile {prof.name!r} has no pretrained weights to probe",
                        "use --profile small (weights made by `bench pretrain all`)")
    tasks = name_list(args.task, "--task", "task", "walker-stand,hammer", "every corpus task") or list(TASK_NAMES)
    for t in tasks:
        TASKS.get(t)
        if t not in TASK_NAMES:  # a registered task the corpus has no frames of (LIBERO, a multi-task run)
            raise UserError(f"the pretraining corpus has no frames of task {t!r}",
                            f"probe one of the corpus's tasks: {', '.join(TASK_NAMES)}")
    if args.out is not None:  # an empty one would fall back to results/probe unasked
        from bench.io import require_path

        require_path(args.out, "--out")
    try:
        seeds = tuple(int(s) for s in args.seeds.split(","))
    except ValueError:
        raise UserError(f"bad --seeds {args.seeds!r}", "give comma-separated integers, e.g. 0,1") from None
    from bench.profiles import MAX_SEED, bad_seeds

    if bad_seeds(seeds):
        raise UserError(f"bad --seeds {args.seeds!r}: {bad_seeds(seeds)}",
                        f"give distinct integers from 0 to {MAX_SEED}, e.g. 0,1")
    groups = {"all": probe.sd_rows() + probe.backbone_rows(), "backbones": probe.sd_rows()[:3] + probe.backbone_rows(),
              "sd": probe.sd_rows()}
    rows = []
    asked = name_list(args.rows, "--rows", "row", "sd,clip")
    for item in asked:
        picked = groups.get(item) or [r for r in probe.backbone_rows() if r.encoder == item]
        if not picked:
            names = ", ".join(sorted({r.encoder for r in probe.backbone_rows()}))
            raise UserError(f"unknown --rows {item!r}", f"use all, backbones, sd or encoder names ({names}), "
                            "comma-separated")
        rows += [r for r in picked if r not in rows]
    train_frames = parse_train_frames(args.train_frames)
    from bench.build import profile_encoder

    prof, given = with_weights(prof, args.weights, rows, args.out)
    for row in rows:  # missing weights fail before any work
        report = profile_encoder(row.encoder, prof).weights_report()
        if not report.get("found"):
            raise UserError(f"no weights for {row.label}: {report.get('problem', report.get('looks_in'))}",
                            f"check the path given to --weights {row.encoder}=..." if row.encoder in given else
                            "run `bench pretrain all` (or git checkout -- weights/)" if prof.name == "small" else
                            f"the probe reads the small backbones pretrained here: use --profile small (profile "
                            f"{prof.name!r} needs weights this project cannot make)")
    from bench.io import check_writable_dir

    out = check_writable_dir(output_folder(asked, args.out), "--out")
    header = {"profile": prof.name, "tasks": tasks, "seeds": list(seeds), "train_frames": train_frames or "all"}
    update = name_list(args.update, "--update", "encoder", "siglip,clip")
    kept, previous = kept_results(out, rows, update, header) if update else ([], {})
    torch.set_num_threads(max(1, torch.get_num_threads()))
    fresh = probe.run_probes([r for r in rows if not update or r.encoder in update], tasks, prof, seeds,
                             progress=lambda m: print(m, flush=True), train_frames=train_frames)
    # the full command's row order
    rank = {label: i for i, label in enumerate([probe.PIXELS_ROW] + [r.label for r in rows])}
    results = sorted(fresh + kept, key=lambda r: rank[r["row"]])
    summary = probe.summarise(results, tasks)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS)
    w.writeheader()
    for r in results:
        w.writerow({k: r.get(k, "") for k in w.fieldnames})
    write_text(out / "probe.csv", buf.getvalue())
    win_lines = []
    for a, b in probe.PAIRS + [("SD 1.5 small (d+m, t=0)", "SD 1.5 small, random U-Net (trained VAE)")]:
        if a in summary and b in summary:
            k, n = probe.wins(summary, a, b)
            twin_seeds = {r["seed"] for r in results if r["row"] == b}
            every = (f", every one of its {len(twin_seeds)} seeds on {probe.wins_over_every_seed(results, a, b)[0]}"
                     if len(twin_seeds) > 1 else "")
            win_lines.append(f"- {a} beats {b} on {k} of {n} tasks{every}{probe.seed_spread(results, b)}")
    caption = (f"Held-out R^2 (per dimension, floored at 0) of ridge probes to the state a frame shows (DMC: its "
               f"observation without velocities; else qpos) (profile `{prof.name}`: small backbones pretrained here, "
               f"never the paper's models); {train_frames or 'all the'} training frames a task"
               + ("" if train_frames else " (about 1,100-1,250)")
               + f"; random twins averaged over seeds {','.join(map(str, seeds))}. "
               + (f"Weights given: {', '.join(sorted(args.weights))}. " if args.weights else "")
               + f"Regenerate: `{regenerate_command(args)}`.")
    write_text(out / "probe.md", probe.markdown(summary, tasks, caption) + "\n" + "\n".join(win_lines) + "\n")
    pairs = [p for p in probe.PAIRS if p[0] in summary and p[1] in summary]
    if pairs:
        probe.figure(summary, pairs, out / "probe.png")
    write_json(out / "probe.json", {**header, "summary": summary, "weights": given, "git_commit": git_commit(),
                                    "versions": package_versions(), "machine": machine(), "protocol": probe.__doc__,
                                    # --update: the rows this write measured; the kept rows' own provenance
                                    **({"updated": {"encoders": update, "previous": {
                                        k: previous.get(k) for k in ("git_commit", "machine", "updated")}}}
                                       if update else {})})
    print("\n".join(win_lines))
    print(f"probe: wrote {out}/probe.md, .csv, .json, .png")
    return 0
