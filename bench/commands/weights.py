"""bench weights [NAME ...]: where every encoder looks for real weights, and whether they are there."""
from __future__ import annotations


def add_parser(sub):
    p = sub.add_parser("weights", help="show where each encoder looks for its weights and whether they are found")
    p.add_argument("names", nargs="*", help="encoders to check (default: all)")
    p.add_argument("--json", action="store_true", help="print the reports as JSON")
    return p


def reports(names: list[str] | None = None) -> list[dict]:
    from bench.registry import ENCODERS

    configs = [ENCODERS.get(n) for n in names] if names else list(ENCODERS)
    out = []
    for cfg in configs:
        r = dict(cfg.weights_report())
        r.setdefault("encoder", cfg.name)
        r["setting"] = (f"--set encoder.weights / {cfg.weights_env_var()}"
                        + (f" = {cfg.weights_setting()!r}" if cfg.weights_setting() else " (unset)"))
        out.append(r)
    return out


def run(args) -> int:
    import json

    rows = reports(args.names)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    width = max(len(r["encoder"]) for r in rows)
    for r in rows:
        print(f"{r['encoder']:{width}s}  {'found  ' if r['found'] else 'MISSING'}  {r['looks_in']}")
        print(f"{'':{width}s}           setting: {r['setting']}")
        if not r["found"]:
            if r.get("problem"):
                print(f"{'':{width}s}           problem: {r['problem']}")
            if r.get("fix"):
                print(f"{'':{width}s}           fix: {r['fix']}")
    missing = sum(not r["found"] for r in rows)
    print(f"{len(rows) - missing}/{len(rows)} encoders have their real weights (what the paper profile loads; the "
          "small profile loads the backbones pretrained here, in weights/: `bench pretrain --list`; the tiny profile "
          "needs none)")
    return 0
