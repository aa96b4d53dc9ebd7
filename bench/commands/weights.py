"""bench weights [NAME ...]: where every encoder looks for real weights, and whether they are there."""
from __future__ import annotations


def add_parser(sub):
    p = sub.add_parser("weights", help="show where each encoder looks for its weights and whether they are found")
    p.add_argument("names", nargs="*", help="encoders to check (default: all)")
    p.add_argument("--json", action="store_true", help="print the reports as JSON")
    p.add_argument("--profile", default=None,
                   help="check the weights this profile loads (small: the backbones shipped in weights/, their "
                        "checksums verified); default: the real weights, as the paper profile loads them")
    return p


def reports(names: list[str] | None = None, profile: str | None = None) -> list[dict]:
    from bench.registry import ENCODERS

    configs = [ENCODERS.get(n) for n in names] if names else list(ENCODERS)
    if profile is not None:
        from bench.build import profile_encoder
        from bench.errors import UserError
        from bench.profiles import get_profile

        prof = get_profile(profile)
        if prof.model_size != "full":
            raise UserError(f"profile {prof.name!r} loads no weights (its models are seeded random ones)",
                            "check --profile small (the weights shipped here) or paper (the real ones)")
        configs = [profile_encoder(c.name, prof) for c in configs]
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

    rows = reports(args.names, args.profile)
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
    if args.profile is None:
        print(f"{len(rows) - missing}/{len(rows)} encoders have their real weights (what the paper profile loads; "
              "`bench weights --profile small` checks the backbones pretrained here; the tiny profile needs none)")
    else:
        print(f"{len(rows) - missing}/{len(rows)} encoders have the weights profile {args.profile!r} loads")
    return 0
