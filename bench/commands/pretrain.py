"""bench pretrain NAME [NAME ...] | all | corpus: train the small backbones the ``small`` profile loads.

Each recipe trains one backbone family with its own objective on the pretraining corpus (frames of the twelve
tasks, pretraining/corpus.py), seeded, resuming after a kill, and writes ``weights/<name>/`` in the layout the
real loader reads, with a model card, checksums and its loss curve.  ``corpus`` only builds the corpus.
Recipes run in dependency order (sd15-small reads clip-small's text tower).  Finished weights whose card
names the same recipe settings are kept unless ``--force``.  A killed run resumes from its resume point in the
cache, one per (recipe settings, pretraining and encoder code, the weights the recipe reads), so an edited
recipe never resumes the old code's run; it is removed once the weights are written.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import time


def add_parser(sub):
    p = sub.add_parser("pretrain", help="pretrain the small backbones (weights/<name>/) or build the corpus",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("names", nargs="*", help="recipes (see --list), 'all', or 'corpus'")
    p.add_argument("--list", action="store_true", help="list the recipes and whether their weights exist")
    p.add_argument("--steps", type=int, default=None, help="override the recipe's steps (a new, smaller model)")
    p.add_argument("--out", default=None, help="weights root (default: weights/ of the repository)")
    p.add_argument("--force", action="store_true", help="retrain even if the weights exist")
    return p


def order(names: list[str]) -> list[str]:
    from bench.registry import RECIPES

    done: list[str] = []

    def visit(n: str):
        cfg = RECIPES.get(n)
        for dep in type(cfg).requires:
            visit(dep)
        if n not in done:
            done.append(n)

    for n in names:
        visit(n)
    return [n for n in done if n in names] if names else done


def run(args) -> int:
    from pathlib import Path

    from bench.errors import UserError
    from bench.registry import RECIPES
    from pretraining.weights import CARD, WEIGHTS_ROOT, write_card

    if args.out is not None:  # an empty one would fall back to weights/ unasked
        from bench.io import require_path

        require_path(args.out, "--out")
    root = Path(args.out) if args.out else WEIGHTS_ROOT
    if args.list and (args.names or args.steps is not None or args.force):
        extra = "names" if args.names else ("--steps" if args.steps is not None else "--force")
        raise UserError(f"--list takes no {extra}: it lists every recipe", "run `bench pretrain --list` alone, "
                        "or drop --list to train")
    if args.list or not args.names:
        for name in RECIPES.names():
            card = root / name / CARD
            print(f"{name:14s} {'trained' if card.exists() else 'missing'}  {type(RECIPES.get(name)).description}")
        return 0
    if args.steps is not None and args.steps < 1:
        raise UserError(f"--steps {args.steps}", "give a positive number of steps")
    if args.names == ["corpus"]:
        given = [f for f, v in (("--steps", args.steps), ("--out", args.out), ("--force", args.force)) if v]
        if given:  # the corpus has one place (the cache) and no steps: a flag here would be ignored
            raise UserError(f"{given[0]} does not apply to the corpus", f"drop {given[0]} (`bench pretrain corpus` "
                            "builds the frames the recipes train on, in the cache)")
        from pretraining.corpus import TASK_NAMES, load_task_corpus

        for t in TASK_NAMES:
            c = load_task_corpus(t)
            print(f"corpus {t}: {len(c.frames)} frames ({len(c.split('train'))} train, {len(c.split('val'))} val, "
                  f"{len(c.split('test'))} test)", flush=True)
        return 0
    for word in ("all", "corpus"):
        if word in args.names and len(args.names) > 1:
            raise UserError(f"{word!r} stands alone", f"run `bench pretrain {word}`, or name recipes without it")
    names = RECIPES.names() if args.names == ["all"] else args.names
    for n in names:
        RECIPES.get(n)  # unknown names fail before any work
    from bench.io import check_writable_dir

    for name in order(names):  # a recipe reads the weights it requires: there, or trained by this command
        for dep in type(RECIPES.get(name)).requires:
            if dep not in names and not (root / dep / CARD).is_file():
                raise UserError(f"{name} needs {dep}'s weights, which are not in {str(root / dep)!r}",
                                f"train it first or with it: bench pretrain {dep} {name}"
                                + (f" --out {args.out}" if args.out else ""))
    check_writable_dir(root, "--out")
    from bench import provenance

    commit = provenance.git_commit()  # before any weights are written: retrained shipped ones would read as -dirty
    for name in order(names):
        cfg = RECIPES.get(name)
        if args.steps is not None:
            cfg = dataclasses.replace(cfg, steps=args.steps)
        out = root / name
        card_path = out / CARD
        if card_path.exists() and not args.force and json.loads(card_path.read_text()).get("recipe") == cfg.to_dict():
            print(f"pretrain {name}: weights exist ({out}); --force retrains")
            continue
        t0 = time.time()
        summary = cfg.run(out)
        log = summary.pop("log", [])
        from pretraining.trainer import plot_losses, write_log

        keys = tuple(k for k in (log[-1] if log else {}) if k not in ("step", "seconds", "scale"))
        plot_losses(log, out / "loss.png", f"{name}: training loss", keys)
        write_log(log, out / "loss.json")
        write_card(out, name, cfg.to_dict(), log, summary, {"module": "pretraining/corpus.py", "size": cfg.size},
                   type(cfg).description, commit=commit)
        # The weights are the result now; a finished resume point kept would only be re-exported by a later run.
        shutil.rmtree(cfg.workdir(out), ignore_errors=True)
        print(f"pretrain {name}: done in {time.time() - t0:.0f} s -> {out}", flush=True)
    return 0
