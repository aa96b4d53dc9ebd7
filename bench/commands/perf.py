"""bench perf: per-frame latency of every encoder at tiny and full size (random full weights) vs Table F."""
from __future__ import annotations

from bench.commands._lists import name_list
from bench.errors import UserError


def add_parser(sub):
    p = sub.add_parser("perf", help="per-frame encoder latency at tiny and full size, with SCR/VC-1 and U-Net ratios")
    p.add_argument("--sizes", default="tiny,full", help="comma list of tiny, full (default: both)")
    p.add_argument("--encoders", default=None, help="comma list of pixel encoders (default: vc1,clip,dinov2-base,"
                                                    "siglip,theia,sd-vae,cnn)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1 ...")
    p.add_argument("--dtype", default="float32", choices=("float32", "float16", "bfloat16"))
    p.add_argument("--precision", default="fp32", choices=("fp32", "bf16"),
                   help="autocast as profile.precision runs it (bf16: AMX / AVX512-BF16 CPUs, GPUs)")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--image-size", type=int, default=256)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-sd", action="store_true", help="skip the SD rows (scr, U-Net, orca)")
    p.add_argument("--no-orca", action="store_true", help="skip the ORCA row")
    p.add_argument("--json", default="", help="also write the result to this JSON file")
    return p


def check_encoders(names) -> None:
    """``--encoders`` names registered pixel encoders that run without a condition (SD 1.5 has its own rows)."""
    from bench.registry import ENCODERS

    if not names:
        raise UserError("--encoders names no encoder", "give a comma list, e.g. --encoders vc1,clip")
    for name in names:
        cfg = ENCODERS.get(name)  # an unknown name: one error listing the registered ones
        if not cfg.uses_pixels:
            raise UserError(f"encoder {name!r} reads the true state, not frames: it has no per-frame latency",
                            "drop it from --encoders")
        if cfg.takes_context:
            raise UserError(f"encoder {name!r} needs a condition's context, which --encoders does not give",
                            "drop it: the SD 1.5 rows (scr, vae encoder, unet, orca) are timed unless --no-sd")


def run(args) -> int:
    import sys

    import torch

    from bench.io import write_json
    from bench.perf import DEFAULT_ENCODERS, render, run_perf

    sizes = tuple(name_list(args.sizes, "--sizes", "size", "tiny,full"))
    bad = [s for s in sizes if s not in ("tiny", "full")]
    if bad:
        raise UserError(f"unknown size(s) {bad}", "use --sizes tiny,full")
    for flag, value, least in (("--batch", args.batch, 1), ("--image-size", args.image_size, 8),
                               ("--warmup", args.warmup, 0), ("--repeats", args.repeats, 1)):
        if value < least:
            raise UserError(f"bad {flag} {value}", f"give {flag} {least} or more")
    import re

    if not re.fullmatch(r"cpu|cuda(:\d+)?", args.device):
        raise UserError(f"unknown device {args.device!r}", "use cpu, cuda or cuda:N")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"device {args.device!r} asked for but CUDA is not available", "use --device cpu")
    if args.device == "cpu" and args.dtype != "float32":
        raise UserError(f"{args.dtype} weights on the CPU are not a meaningful latency",
                        "use --dtype float32 on the CPU; --precision bf16 for bf16 autocast")
    # "" is not "every encoder"
    encoders = tuple(name_list(args.encoders, "--encoders", "encoder", "vc1,clip", "the default set") or DEFAULT_ENCODERS)
    check_encoders(encoders)
    if args.json:
        from bench.io import check_writable_file

        check_writable_file(args.json, "--json", suffix=".json")
    res = run_perf(sizes, encoders, args.device, args.batch, args.image_size, args.warmup, args.repeats, args.dtype,
                   sd=not args.no_sd, orca=not args.no_orca, say=lambda s: print(s, file=sys.stderr, flush=True),
                   precision=args.precision)
    print(render(res))
    if args.json:
        write_json(args.json, res.to_dict())
    return 0
