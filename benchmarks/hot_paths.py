"""The tiny profile's hot paths, before and after their fixes, measured in one run on this machine.

    python benchmarks/hot_paths.py [--repeats 100] [--out results/perf/hot_paths.json]

* MetaWorld rendering at 64 px: the simulator's own model vs the low-detail render copy
  (suites/mesh_lod.py), ms per frame per task;
* the tiny SD 1.5 encoder (VAE + U-Net blocks, null condition) per call at batch 1 and 2, the batch sizes
  of online evaluation: eager diffusers vs the verified traces of encoders/tracing.py.

One torch thread and one raster thread, as sweep workers run.  Ratios only mean something within one run.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("LP_NUM_THREADS", "1")

METAWORLD = ("assembly", "bin-picking", "button-press-topdown", "drawer-open", "hammer")


def per_call_ms(fn, repeats: int, rounds: int = 5) -> float:
    """Median over rounds of the mean time of ``repeats`` calls, after a warm-up."""
    for _ in range(5):
        fn()
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        times.append((time.perf_counter() - t0) / repeats * 1e3)
    return statistics.median(times)


def rendering(repeats: int) -> dict:
    import numpy as np

    from bench.registry import TASKS
    from suites.render import CameraFrames

    out = {}
    for name in METAWORLD:
        env = TASKS.get(name).make_env()
        env.reset(100_000)
        model, data = env.raw.model, env.raw.data
        full = CameraFrames(model, data, env.spec.camera, env.spec.orientation)
        lod = CameraFrames(model, data, env.spec.camera, env.spec.orientation, lod_xml=env.raw.fullpath)
        a, b = full.render(64).astype(int), lod.render(64).astype(int)
        out[name] = {"full_ms": per_call_ms(lambda: full.render(64), repeats),
                     "lod_ms": per_call_ms(lambda: lod.render(64), repeats),
                     "mean_abs_grey_diff": float(np.abs(a - b).mean())}
        out[name]["speedup"] = out[name]["full_ms"] / out[name]["lod_ms"]
        full.close(), lod.close(), env.close()
    return out


def sd_features(repeats: int) -> dict:
    import torch

    from bench.build import build_condition, build_encoder, resolve_run
    from bench.data import frame_features

    cfg = resolve_run("drawer-open", "scr", 0, "tiny")
    encoder = build_encoder(cfg)
    condition = build_condition(cfg, encoder, lambda: None)
    out = {}
    for batch in (1, 2):
        frames = torch.randint(0, 256, (batch, 64, 64, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
        row = {}
        with torch.no_grad():
            for label, flag in (("eager_ms", "1"), ("traced_ms", "0")):
                os.environ["ORCA_NO_TRACE"] = flag
                row[label] = per_call_ms(lambda: frame_features(encoder, condition, frames), repeats)
            os.environ["ORCA_NO_TRACE"] = "1"
            eager = frame_features(encoder, condition, frames)
            os.environ["ORCA_NO_TRACE"] = "0"
            row["bit_identical"] = bool(torch.equal(eager, frame_features(encoder, condition, frames)))
        row["speedup"] = row["eager_ms"] / row["traced_ms"]
        out[f"batch{batch}"] = row
    return out


def main() -> None:
    import torch

    from bench.perf import machine_info

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    torch.set_num_threads(1)
    result = {"machine": machine_info("cpu"), "render_64px": rendering(args.repeats),
              "sd15_tiny_per_call": sd_features(args.repeats)}
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        from bench.io import write_text

        write_text(args.out, text + "\n")


if __name__ == "__main__":
    main()
