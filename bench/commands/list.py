"""bench list [tasks|encoders|conditions|methods|profiles]"""
from __future__ import annotations

from bench.errors import unknown_name

KINDS = ("tasks", "encoders", "conditions", "methods", "profiles")


def add_parser(sub):
    p = sub.add_parser("list", help="list registered tasks, encoders, conditions, methods or profiles")
    p.add_argument("kind", nargs="?", default="all", help=f"one of: {', '.join(KINDS)} (default: all)")
    return p


def _rows(kind: str) -> list[str]:
    from bench.profiles import PROFILES
    from bench.registry import CONDITIONS, ENCODERS, METHODS, TASKS

    if kind == "tasks":
        rows = [f"{t.name:24s} {t.suite:10s} horizon {t.horizon:<5d} camera {t.camera!s:12s} {t.metric_name()}"
                for t in TASKS]
        multi = [TASKS.get(n) for n in TASKS.unlisted()]  # runs over listed tasks, no simulator of their own
        return rows + [f"{t.name:24s} {t.suite:10s} multi-task run over {', '.join(t.members)}" for t in multi]
    if kind == "encoders":
        return [f"{e.name:16s} {type(e).backbone:12s} {'context' if type(e).takes_context else ''}" for e in ENCODERS]
    if kind == "conditions":
        return [f"{c.name:16s} {'static' if type(c).static else 'learnable'}" for c in CONDITIONS]
    if kind == "methods":
        return [f"{m.name:20s} encoder {m.encoder:12s} condition {m.condition or '-':14s} {m.label}" for m in METHODS]
    return [f"{p.name:8s} models {p.model_size}, {p.image_size}px, {p.epochs} epochs" for p in PROFILES.values()]


def run(args) -> int:
    if args.kind != "all" and args.kind not in KINDS:
        raise unknown_name("list kind", args.kind, KINDS)
    for kind in KINDS if args.kind == "all" else (args.kind,):
        if args.kind == "all":
            print(f"{kind}:")
        for row in _rows(kind):
            print(("  " if args.kind == "all" else "") + row)
    return 0
