"""fp32 vs bf16 autocast for the frozen encoders and ORCA's learnable-condition step, measured in one run.

    python benchmarks/precision.py [--size full|tiny] [--batch 4] [--repeats 2] [--tiny-bc]
                                   [--out results/perf/precision.json]

At full size with *random* weights (timing does not depend on the values; agreement is indicative only:
trained weights have other activation statistics), on rendered Adroit pen frames at 256 px:

* time per frame, fp32 vs ``torch.autocast(bf16)`` (bench/precision.py): VAE encoder, truncated U-Net
  forward (down + mid, null context), DINOv2-base, and ORCA's training step (condition + U-Net forward and
  backward to the condition's parameters; the step ``profile.upstream_*`` runs);
* agreement of bf16 with fp32, cosine similarity per frame (min and mean) per layer: VAE latents, each
  U-Net block SCR reads (the same fp32 latents fed to both, SD's shared noise draw so that only precision
  differs), the merged feature map, DINOv2-base patch features, and the ORCA context;
* ``--tiny-bc``: behaviour cloning in the tiny profile (pen; scr and orca), fp32 vs bf16: final training
  loss and best evaluation.

Torch threads: all cores (``torch.get_num_threads()``), as a paper-profile run uses.  The CPU's bf16
support (AMX / AVX512-BF16 flags) and the load average at the start are recorded.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from bench.precision import autocast  # noqa: E402
from bench.io import write_json  # noqa: E402
from bench.perf import time_call  # noqa: E402

PRECISIONS = ("fp32", "bf16")


def cpu_flags() -> list[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return []
    flags = next((l.split(":", 1)[1].split() for l in text.splitlines() if l.startswith("flags")), [])
    return sorted(f for f in flags if "bf16" in f or f.startswith("amx") or f == "avx512f")


def seconds(fn, repeats: int, warmup: int = 1) -> float:
    """Median of ``repeats`` timed calls."""
    return time_call(fn, "cpu", warmup, repeats)[0]


def cosine(a: torch.Tensor, b: torch.Tensor) -> dict:
    c = torch.nn.functional.cosine_similarity(a.float().flatten(1), b.float().flatten(1), dim=1)
    return {"min": round(float(c.min()), 6), "mean": round(float(c.mean()), 6)}


def pen_frames(n: int, size: int) -> torch.Tensor:
    """``n`` rendered Adroit pen frames (different start states), uint8 (n, size, size, 3)."""
    import numpy as np

    from bench.registry import TASKS

    env = TASKS.get("pen").make_env()
    try:
        frames = [env.reset(100_000 + i) and env.render(size) for i in range(n)]
    finally:
        env.close()
    return torch.from_numpy(np.stack(frames))


def build(size: str):
    """(SD 1.5 encoder with the null context, ORCA condition, its agent) at ``size``, random weights."""
    from bench.build import _build_encoder, build_agent, build_condition, resolve_run
    from bench.data import frame_features
    from encoders._common import random_full_weights

    profile = "paper" if size == "full" else "tiny"
    # SD's shared noise draw: bf16 latents would otherwise get unrelated per-frame noise (seeded by bytes).
    cfg = resolve_run("pen", "orca", 0, profile, {"encoder.noise": "shared"}, check_weights=False)
    with random_full_weights():
        enc = _build_encoder(cfg)
        cond = build_condition(cfg, enc, lambda: torch.zeros(1, 64, 64, 3, dtype=torch.uint8))
    probe = torch.zeros(1, cfg.profile.image_size, cfg.profile.image_size, 3, dtype=torch.uint8)
    with torch.no_grad():
        shape = tuple(frame_features(enc, cond, probe).shape[1:])
    agent = build_agent(cfg, enc, cond, shape, action_dim=24)
    with torch.no_grad():
        null = enc.text.encode_text("")
    return cfg, enc, cond, agent, null


def measure(size: str, batch: int, repeats: int, say) -> dict:
    cfg, enc, cond, agent, null = build(size)
    frames = pen_frames(batch, cfg.profile.image_size)
    venc = cond.visual_encoder
    ctx = null.expand(batch, -1, -1)
    out: dict = {"timing_ms_per_frame": {}, "agreement": {}}
    with torch.no_grad():
        z = enc.prepare(frames)  # fp32 latents: both precisions' U-Nets read the same input
        dino_in = venc.prepare(frames)
        cond_in = cond.prepare(frames)

    def train_step(precision: str):
        agent.precision = precision
        cond.zero_grad(set_to_none=True)
        feats = agent.features(z, cond_in)
        feats.pow(2).mean().backward()

    paths = {
        "vae encoder": lambda: enc.encode_pixels(frames),
        "unet down+mid": lambda: enc.features(z, ctx),
        "dinov2-base": lambda: venc.features(dino_in),
    }
    for name, fn in paths.items():
        row = {}
        for p in PRECISIONS:
            with torch.no_grad(), autocast(p):
                row[p] = round(1000 * seconds(fn, repeats) / batch, 2)
        row["speedup"] = round(row["fp32"] / row["bf16"], 2)
        out["timing_ms_per_frame"][name] = row
        say(f"{name}: {row}")
    import resource

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
    row = {}
    for p in PRECISIONS:
        row[p] = round(1000 * seconds(lambda: train_step(p), repeats) / batch, 2)
        # Process peak so far: the growth over the inference paths is the step's activations (upper bound).
        row[f"peak_rss_gib_after_{p}"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20, 2)
    row["peak_rss_gib_before"] = round(rss0, 2)
    row["speedup"] = round(row["fp32"] / row["bf16"], 2)
    out["timing_ms_per_frame"]["orca training step (fwd+bwd)"] = row
    say(f"orca training step: {row}")

    with torch.no_grad():
        res = {}
        with autocast("bf16"):
            z16 = enc.encode_pixels(frames)
        res["vae latents"] = cosine(z16, z)
        ref = enc.block_outputs(z, ctx)
        with autocast("bf16"):
            low = enc.block_outputs(z, ctx)
        for layer in ref:
            res[f"unet {layer}"] = cosine(low[layer], ref[layer])
        from encoders.sd15 import merge_block_maps

        res["merged features (policy input)"] = cosine(merge_block_maps(low), merge_block_maps(ref))
        with autocast("bf16"):
            d16 = venc.features(dino_in)
            c16 = cond(cond_in, batch)
            e2e = enc.features(enc.prepare(frames), ctx)
        res["dinov2-base features"] = cosine(d16, venc.features(dino_in))
        res["orca context"] = cosine(c16, cond(cond_in, batch))
        res["scr end to end (vae + unet in bf16)"] = cosine(e2e, merge_block_maps(ref))
    out["agreement"] = res
    for k, v in res.items():
        say(f"cosine {k}: {v}")
    return out


def tiny_bc(say) -> dict:
    """Tiny behaviour cloning, fp32 vs bf16: final loss and best evaluation per method (pen, seed 0)."""
    import tempfile

    from bench.runner import run_one

    out = {}
    with tempfile.TemporaryDirectory() as d:
        for method in ("scr", "orca"):
            for p in PRECISIONS:
                rec = run_one("pen", method, 0, "tiny", {"profile.precision": p}, results_dir=d, force=True)
                out[f"{method} {p}"] = {"status": rec["status"], "final_loss": rec.get("train", {}).get("loss", [None])[-1],
                                        "best": rec.get("best"), "seconds_total": rec.get("timings", {}).get("seconds_total"),
                                        "ms_per_frame_batch1": rec.get("timings", {}).get("ms_per_frame_batch1")}
                say(f"tiny bc {method} {p}: {out[f'{method} {p}']}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", choices=("full", "tiny"), default="full")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--tiny-bc", action="store_true", help="also run tiny behaviour cloning in both precisions")
    ap.add_argument("--out", default="results/perf/precision.json")
    args = ap.parse_args(argv)
    say = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    from bench.perf import machine_info

    result = {"machine": {**machine_info("cpu"), "cpu_flags": cpu_flags()},
              "settings": {"size": args.size, "batch": args.batch, "repeats": args.repeats, "weights": "random",
                           "frames": "Adroit pen renders", "noise": "shared (only precision differs)"}}
    t0 = time.time()
    result.update(measure(args.size, args.batch, args.repeats, say))
    if args.tiny_bc:
        result["tiny_bc"] = tiny_bc(say)
    result["seconds"] = round(time.time() - t0, 1)
    write_json(args.out, result)  # atomic: a killed benchmark never leaves half a result
    say(f"wrote {args.out} ({result['seconds']} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
