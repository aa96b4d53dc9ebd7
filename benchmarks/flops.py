"""FLOP efficiency on this machine: dense matmul peak, and achieved / peak on SD's hot paths.

    python benchmarks/flops.py [--size full|tiny] [--batch 16] [--infer-batch 4] [--repeats 2]
                               [--out results/perf/flops.json]

* peak: the best rate of a dense ``n x n`` matmul (fp32 and bf16, 1 and 2 torch threads), GFLOP/s;
* FLOPs of the hot paths counted with ``torch.utils.flop_counter.FlopCounterMode`` (matmuls, convolutions
  and attention; the elementwise ops, norms and softmax it does not count are overhead here):
  - SD feature extraction (VAE encoder + truncated U-Net, null context) at ``--infer-batch``, inference;
  - the truncated U-Net forward + backward at ``--batch`` (16): the gradient flows to the context, as
    in ORCA's learnable-condition step (frozen weights: no weight gradients);
* achieved = counted FLOPs / measured seconds, in fp32 and bf16 autocast, against the peak of the same
  dtype and thread count;
* the bf16 forward + backward again with the U-Net in ``channels_last`` (oneDNN's preferred layout), and
  with diffusers' classic attention processor (bmm + softmax) instead of the fused SDPA kernel;
* where the time goes: torch.profiler self-time per op category for the bf16 forward + backward.

Random full-size weights (speed does not depend on the values).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from bench.precision import autocast  # noqa: E402
from bench.io import write_json  # noqa: E402
from bench.perf import time_call  # noqa: E402


def best_seconds(fn, repeats: int, warmup: int = 1) -> float:
    """Fastest of ``repeats`` timed calls (peak rates: the least disturbed call)."""
    return time_call(fn, "cpu", warmup, repeats)[1]


def matmul_peak(n: int, threads: tuple[int, ...], seconds: float = 1.0) -> dict:
    """GFLOP/s of an n x n x n matmul per (dtype, threads): best of calls spread over ~``seconds``."""
    out = {}
    before = torch.get_num_threads()
    for dtype in (torch.float32, torch.bfloat16):
        a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
        for t in threads:
            torch.set_num_threads(t)
            flops = 2 * n ** 3
            once = best_seconds(lambda: a @ b, 1)
            reps = max(3, int(seconds / max(once, 1e-4)))
            s = best_seconds(lambda: a @ b, reps)
            out[f"{str(dtype).split('.')[-1]} x{t}"] = round(flops / s / 1e9, 1)
    torch.set_num_threads(before)
    return out


def count_flops(fn) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


CATEGORIES = (("conv", ("conv", "mkldnn_convolution", "_convolution", "convolution_backward")),
              ("matmul", ("addmm", "mm", "bmm", "matmul", "linear", "baddbmm", "mkldnn_matmul")),
              ("attention", ("scaled_dot_product", "_scaled_dot_product", "_flash_attention", "softmax",
                             "_softmax", "_softmax_backward_data")),
              ("group/layer norm", ("group_norm", "layer_norm", "native_group_norm", "native_layer_norm")),
              ("dtype casts / copies", ("copy_", "to", "_to_copy", "contiguous", "clone")),
              ("elementwise", ("add", "mul", "silu", "gelu", "sigmoid", "div", "sub", "add_", "mul_", "fill_",
                               "silu_backward", "gelu_backward", "sigmoid_backward")))


def where_time_goes(fn) -> dict:
    """Self CPU time per op category (ms) of one call of ``fn``."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    cats: dict[str, float] = defaultdict(float)
    for ev in prof.key_averages():
        name = ev.key.lower().replace("aten::", "")
        cat = next((c for c, keys in CATEGORIES if any(name == k or (len(k) > 3 and name.startswith(k))
                                                       for k in keys)), "other")
        cats[cat] += ev.self_cpu_time_total / 1000.0
    total = sum(cats.values())
    top = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:12]
    return {"categories": {k: {"ms": round(v, 1), "share": round(v / total, 3)}
                           for k, v in sorted(cats.items(), key=lambda x: -x[1])},
            "top_ops": {e.key: round(e.self_cpu_time_total / 1000.0, 1) for e in top}}


def build_sd(size: str):
    from bench.registry import ENCODERS
    from encoders._common import random_full_weights

    with random_full_weights():
        enc = ENCODERS.get("sd15").build(size, seed=0).eval()
    with torch.no_grad():
        null = enc.text.encode_text("")
    return enc, null


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", choices=("full", "tiny"), default="full")
    ap.add_argument("--batch", type=int, default=16, help="batch of the U-Net forward + backward")
    ap.add_argument("--infer-batch", type=int, default=4, help="batch of the feature extraction")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--matmul-n", type=int, default=2048)
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--out", default="results/perf/flops.json")
    args = ap.parse_args(argv)
    say = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    from bench.perf import machine_info

    threads = tuple(sorted({1, torch.get_num_threads()}))
    result = {"machine": machine_info("cpu"), "settings": vars(args)}
    t_start = time.time()
    say("matmul peak ...")
    result["peak_gflops"] = peak = matmul_peak(args.matmul_n, threads)
    say(f"peak GFLOP/s: {peak}")
    nt = torch.get_num_threads()

    enc, null = build_sd(args.size)
    side = 256 if args.size == "full" else 64
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (args.infer_batch, side, side, 3), dtype=torch.uint8, generator=g)
    with torch.no_grad():
        z = enc.prepare(frames)
    zb = z[:1].expand(args.batch, -1, -1, -1).contiguous()

    def extract():
        with torch.no_grad():
            return enc.features(enc.encode_pixels(frames), null.expand(args.infer_batch, -1, -1))

    def fwd_bwd():
        ctx = null.expand(args.batch, -1, -1).clone().requires_grad_(True)
        enc.features(zb, ctx).float().pow(2).mean().backward()
        return ctx.grad

    paths = {"sd feature extraction (vae + unet down+mid)": (extract, args.infer_batch),
             f"unet down+mid forward+backward (batch {args.batch})": (fwd_bwd, args.batch)}
    result["paths"] = {}
    for name, (fn, batch) in paths.items():
        flops = count_flops(fn)
        row = {"batch": batch, "gflop": round(flops / 1e9, 1), "gflop_per_frame": round(flops / 1e9 / batch, 2)}
        for p, dt in (("fp32", "float32"), ("bf16", "bfloat16")):
            with autocast(p):
                s = best_seconds(fn, args.repeats)
            rate = flops / s / 1e9
            row[p] = {"seconds": round(s, 3), "ms_per_frame": round(1000 * s / batch, 1), "gflops": round(rate, 1),
                      "of_peak": round(rate / peak[f"{dt} x{nt}"], 3)}
        result["paths"][name] = row
        say(f"{name}: {row}")
    # Memory layout: oneDNN's bf16 convolutions prefer NHWC; the U-Net in channels_last, same FLOPs.
    name = f"unet down+mid forward+backward (batch {args.batch})"
    enc.unet.to(memory_format=torch.channels_last)
    zb = zb.contiguous(memory_format=torch.channels_last)
    with autocast("bf16"):
        s = best_seconds(fwd_bwd, args.repeats)
    rate = result["paths"][name]["gflop"] / s
    result["paths"][name]["bf16 channels_last"] = {"seconds": round(s, 3), "ms_per_frame": round(1000 * s / args.batch, 1),
                                                   "gflops": round(rate, 1), "of_peak": round(rate / peak[f"bfloat16 x{nt}"], 3)}
    say(f"bf16 channels_last: {result['paths'][name]['bf16 channels_last']}")
    enc.unet.to(memory_format=torch.contiguous_format)
    zb = zb.contiguous()
    # Attention: diffusers' default SDPA processor (a fused flash kernel on the CPU) vs the classic one
    # (baddbmm + softmax + bmm), whose backward is plain matmuls.
    from diffusers.models.attention_processor import AttnProcessor

    default = enc.unet.attn_processors
    enc.unet.set_attn_processor(AttnProcessor())
    with autocast("bf16"):
        s = best_seconds(fwd_bwd, args.repeats)
    rate = result["paths"][name]["gflop"] / s  # FlopCounter counts the same attention FLOPs either way
    result["paths"][name]["bf16 classic attention"] = {
        "seconds": round(s, 3), "ms_per_frame": round(1000 * s / args.batch, 1), "gflops": round(rate, 1),
        "of_peak": round(rate / peak[f"bfloat16 x{nt}"], 3)}
    say(f"bf16 classic attention: {result['paths'][name]['bf16 classic attention']}")
    enc.unet.set_attn_processor(default)
    if not args.no_profile:
        with autocast("bf16"):
            fwd_bwd()
            result["bf16_forward_backward_time_by_op"] = where_time_goes(fwd_bwd)
        say(f"bf16 fwd+bwd by op: {result['bf16_forward_backward_time_by_op']}")
    result["seconds"] = round(time.time() - t_start, 1)
    write_json(args.out, result)  # atomic: a killed benchmark never leaves half a result
    say(f"wrote {args.out} ({result['seconds']} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
