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
* the bf16 forward + backward again with the U-Net in ``channels_last`` (oneDNN's preferred layout), with
  diffusers' classic attention processor (bmm + softmax) instead of the fused SDPA kernel, with the frozen
  U-Net's weights stored in bf16 (no autocast casts), and (``--compile``) under ``torch.compile``;
* where the time goes: torch.profiler self-time per op category for the bf16 forward + backward, and for
  the categories whose FLOPs the counter sees (conv, matmul, attention) the rate each achieves.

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


def timing(seconds: float, gflop: float, batch: int, peak_gflops: float) -> dict:
    """One timed row: seconds, per frame, achieved GFLOP/s and its fraction of the peak."""
    rate = gflop / seconds
    return {"seconds": round(seconds, 3), "ms_per_frame": round(1000 * seconds / batch, 1), "gflops": round(rate, 1),
            "of_peak": round(rate / peak_gflops, 3)}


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


def cpu_attention_formulas() -> dict:
    """FLOP formulas for the CPU's fused attention kernels, which torch's counter registers only for the
    CUDA ones (without them the CPU count misses every attention FLOP: measured, SD's fwd + bwd at batch 16
    read 1640 GFLOP).  Same formulas as the CUDA flash kernels' (4 b h s_q s_k d forward, 2.5x backward)."""
    from torch.utils import flop_counter as fc

    aten = torch.ops.aten

    def forward(q, k, v, *_args, out_shape=None, **_kw):
        return fc.sdpa_flop_count(q, k, v)

    def backward(grad_out, q, k, v, *_args, out_shape=None, **_kw):
        return fc.sdpa_backward_flop_count(grad_out, q, k, v)

    return {aten._scaled_dot_product_flash_attention_for_cpu: forward,
            aten._scaled_dot_product_flash_attention_for_cpu_backward: backward}


def count_flops(fn, by_op: bool = False):
    """Total FLOPs of one call of ``fn``; with ``by_op`` also {aten op name: FLOPs}."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False, custom_mapping=cpu_attention_formulas()) as counter:
        fn()
    total = int(counter.get_total_flops())
    if not by_op:
        return total
    ops = {str(op).split(".", 1)[-1]: int(n) for op, n in counter.get_flop_counts().get("Global", {}).items()}
    return total, ops


CATEGORIES = (("conv", ("conv", "mkldnn_convolution", "_convolution", "convolution_backward")),
              ("matmul", ("addmm", "mm", "bmm", "matmul", "linear", "baddbmm", "mkldnn_matmul")),
              ("attention", ("scaled_dot_product", "_scaled_dot_product", "_flash_attention", "softmax",
                             "_softmax", "_softmax_backward_data")),
              ("group/layer norm", ("group_norm", "layer_norm", "native_group_norm", "native_layer_norm")),
              ("dtype casts / copies", ("copy_", "to", "_to_copy", "contiguous", "clone")),
              ("elementwise", ("add", "mul", "silu", "gelu", "sigmoid", "div", "sub", "add_", "mul_", "fill_",
                               "silu_backward", "gelu_backward", "sigmoid_backward")))


def category(op_name: str) -> str:
    name = op_name.lower().replace("aten::", "")
    return next((c for c, keys in CATEGORIES if any(name == k or (len(k) > 3 and name.startswith(k))
                                                    for k in keys)), "other")


def where_time_goes(fn) -> dict:
    """Self CPU time per op category (ms) of one call of ``fn``."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    cats: dict[str, float] = defaultdict(float)
    for ev in prof.key_averages():
        cats[category(ev.key)] += ev.self_cpu_time_total / 1000.0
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
    ap.add_argument("--compile", action="store_true",
                    help="also time the bf16 forward + backward under torch.compile (minutes of compilation)")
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

    def fwd_bwd_of(features, latents, dtype=torch.float32):
        """The U-Net forward + backward at ``--batch``: the gradient flows to the context, as in ORCA's
        learnable-condition step (frozen weights: no weight gradients)."""
        def fwd_bwd():
            ctx = null.to(dtype).expand(args.batch, -1, -1).clone().requires_grad_(True)
            features(latents, ctx).float().pow(2).mean().backward()
            return ctx.grad

        return fwd_bwd

    fwd_bwd = fwd_bwd_of(enc.features, zb)
    name = f"unet down+mid forward+backward (batch {args.batch})"
    paths = {"sd feature extraction (vae + unet down+mid)": (extract, args.infer_batch), name: (fwd_bwd, args.batch)}
    result["paths"], flops_by_op = {}, {}
    for path, (fn, batch) in paths.items():
        flops, flops_by_op[path] = count_flops(fn, by_op=True)
        row = {"batch": batch, "gflop": round(flops / 1e9, 1), "gflop_per_frame": round(flops / 1e9 / batch, 2)}
        for p, dt in (("fp32", "float32"), ("bf16", "bfloat16")):
            with autocast(p):
                s = best_seconds(fn, args.repeats)
            row[p] = timing(s, flops / 1e9, batch, peak[f"{dt} x{nt}"])
        result["paths"][path] = row
        say(f"{path}: {row}")
    row, bf16_peak = result["paths"][name], peak[f"bfloat16 x{nt}"]

    def variant(label, fn, precision="bf16"):
        """Times ``fn`` (the same FLOPs as the bf16 forward + backward) into ``row[label]``."""
        with autocast(precision):
            s = best_seconds(fn, args.repeats)
        row[label] = {**timing(s, row["gflop"], args.batch, bf16_peak),
                      "speedup_over_bf16_autocast": round(row["bf16"]["seconds"] / s, 3)}
        say(f"{label}: {row[label]}")

    # Memory layout: oneDNN's bf16 convolutions prefer NHWC; the U-Net in channels_last, same FLOPs.
    enc.unet.to(memory_format=torch.channels_last)
    variant("bf16 channels_last", fwd_bwd_of(enc.features, zb.contiguous(memory_format=torch.channels_last)))
    enc.unet.to(memory_format=torch.contiguous_format)
    # Attention: diffusers' default SDPA processor (a fused flash kernel on the CPU) vs the classic one
    # (baddbmm + softmax + bmm), whose backward is plain matmuls; the same attention FLOPs, counted either way.
    from diffusers.models.attention_processor import AttnProcessor

    default = enc.unet.attn_processors
    enc.unet.set_attn_processor(AttnProcessor())
    variant("bf16 classic attention", fwd_bwd)
    enc.unet.set_attn_processor(default)

    if not args.no_profile:
        with autocast("bf16"):
            fwd_bwd()
            result["bf16_forward_backward_time_by_op"] = where = where_time_goes(fwd_bwd)
        flops_by_cat: dict[str, int] = defaultdict(int)
        for op, n in flops_by_op[name].items():
            flops_by_cat[category(op)] += n
        # The rate each FLOP-bearing category reaches (counted FLOPs / its profiled self time): what holds
        # the whole back.  Profiling adds overhead, so these rates are a little under the unprofiled ones.
        achieved = {}
        for c, n in sorted(flops_by_cat.items(), key=lambda x: -x[1]):
            ms = where["categories"].get(c, {}).get("ms")
            if ms:
                rate = n / 1e9 / (ms / 1e3)
                achieved[c] = {"gflop": round(n / 1e9, 1), "gflops": round(rate, 1), "of_peak": round(rate / bf16_peak, 3)}
        where["achieved_by_category"] = achieved
        say(f"bf16 fwd+bwd by op: {where}")
    from encoders.sd15 import merge_block_maps

    layers = tuple(enc.layers)

    def unet_features(z_t, ctx):  # enc.features from already noised latents, without its trace cache
        return merge_block_maps(enc._unet_blocks(z_t, ctx, layers))

    if args.compile:
        # Inductor fuses the elementwise ops and casts around the kernels; the hooks that read the blocks
        # trace with it.  Compilation time is recorded cold (a fresh inductor cache): a process pays it once.
        import tempfile

        os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="flops-inductor-")
        fwd_bwd_compiled = fwd_bwd_of(torch.compile(unet_features), enc.noisy_latents(zb))
        t0 = time.time()
        with autocast("bf16"):
            fwd_bwd_compiled()
        row["torch.compile seconds"] = round(time.time() - t0, 1)
        variant("bf16 torch.compile", fwd_bwd_compiled)
    # Last, as it converts the model: the frozen U-Net's weights in bf16, no autocast (no per-call casts).
    enc.unet.to(torch.bfloat16)
    variant("bf16 weights, no autocast",
            fwd_bwd_of(unet_features, enc.noisy_latents(zb).to(torch.bfloat16), torch.bfloat16), precision="fp32")
    result["seconds"] = round(time.time() - t_start, 1)
    write_json(args.out, result)  # atomic: a killed benchmark never leaves half a result
    say(f"wrote {args.out} ({result['seconds']} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
