"""``torch.compile`` (``profile.compile``) vs eager for the tiny training steps, measured on this machine.

    python benchmarks/compile.py [--steps 20] [--repeats 3] [--out results/perf/compile.json]

Two steps of the tiny profile, on synthetic 64 px frames (no simulator: the step's arithmetic does not
depend on the pictures), one torch thread as a tiny run uses:

* the policy step: SCR's cached tiny SD features (batch 32, history 3) -> compression layer + BC MLP,
  forward, backward, fused Adam (``bench.train.train_steps``);
* the ORCA step: the learnable condition (task prompt + visual projection of DINOv2 features) + the
  tiny U-Net forward and backward + the policy, batch 16 (``profile.upstream_batch_size``).

Per variant: the first epoch's seconds (compilation included), then the median over ``repeats`` epochs of
``steps`` steps of ms per step, and the ratio compiled / eager (< 1: compile is faster).  The compiled
agent's first-step loss is compared with eager's (inductor reorders float math: close, not equal).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from bench.io import write_json  # noqa: E402


def synthetic_data(cfg, encoder, condition, n: int, learnable: bool):
    """DemoTensors of ``n`` random 64 px frames, as ``bench.data.build_tensors`` would hold them."""
    from bench.data import DemoTensors, frame_features, history_index

    g = torch.Generator().manual_seed(0)
    size = cfg.profile.image_size
    frames = torch.randint(0, 256, (n, size, size, 3), dtype=torch.uint8, generator=g)
    with torch.no_grad():
        if learnable:
            enc_inputs = encoder.prepare(frames)
            cond_inputs = condition.prepare(frames) if condition is not None else None
        else:
            enc_inputs, cond_inputs = frame_features(encoder, condition, frames), None
        shape = tuple(frame_features(encoder, condition, frames[:1]).shape[1:])
    proprio = torch.randn(n, cfg.task.proprio_dim, generator=g)
    actions = torch.randn(n, 4, generator=g)
    hist = history_index([n // 2, n - n // 2], cfg.profile.history)
    return DemoTensors(enc_inputs, cond_inputs, proprio, actions, hist, not learnable), shape


def measure(method: str, steps: int, repeats: int) -> dict:
    from bench.build import build_agent, build_condition, build_encoder, resolve_run
    from bench.train import make_optimizer, train_epoch

    out: dict = {"method": method}
    losses = {}
    for compiled in (False, True):
        cfg = resolve_run("hammer", method, 0, "tiny", {"profile.compile": compiled})
        encoder = build_encoder(cfg)
        condition = build_condition(cfg, encoder, lambda: None, cache_dir=str(Path("/tmp") / "compile-bench-cond"))
        learnable = condition is not None and not condition.static
        batch = cfg.profile.upstream_batch_size if learnable else cfg.profile.batch_size
        data, shape = synthetic_data(cfg, encoder, condition, 4 * batch, learnable)
        agent = build_agent(cfg, encoder, condition, shape, int(data.actions.shape[1]))
        opt = make_optimizer(agent, cfg.profile.lr)
        t0 = time.perf_counter()
        losses[compiled] = train_epoch(agent, data, opt, batch, 0, 1, steps=1)  # compiles, when compiled
        first = time.perf_counter() - t0
        per_step = []
        for r in range(repeats):
            t0 = time.perf_counter()
            for e in range(steps // 4):  # 4 steps an epoch: every batch of the data
                train_epoch(agent, data, opt, batch, 0, 2 + r * steps + e, steps=4)
            per_step.append(1000.0 * (time.perf_counter() - t0) / (4 * (steps // 4)))
        key = "compiled" if compiled else "eager"
        out[key] = {"first_step_s": round(first, 3), "ms_per_step": round(statistics.median(per_step), 3),
                    "ms_per_step_all": [round(x, 3) for x in per_step]}
        out["batch"], out["learnable"] = batch, learnable
    out["ratio_compiled_over_eager"] = round(out["compiled"]["ms_per_step"] / out["eager"]["ms_per_step"], 3)
    out["first_step_loss"] = {"eager": losses[False], "compiled": losses[True],
                              "rel_diff": abs(losses[True] - losses[False]) / max(abs(losses[False]), 1e-12)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=20, help="steps per timed repeat (multiple of 4)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--methods", default="scr,orca")
    ap.add_argument("--out", default="results/perf/compile.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # the tiny profile's torch_threads
    result = {"torch": torch.__version__, "threads": torch.get_num_threads(),
              "load_average_at_start": [round(x, 2) for x in os.getloadavg()],
              "steps": args.steps, "repeats": args.repeats, "runs": []}
    for method in args.methods.split(","):
        r = measure(method, args.steps, args.repeats)
        result["runs"].append(r)
        print(f"{method:6s} batch {r['batch']:3d}: eager {r['eager']['ms_per_step']:.2f} ms, compiled "
              f"{r['compiled']['ms_per_step']:.2f} ms per step (ratio {r['ratio_compiled_over_eager']:.2f}); "
              f"first compiled step {r['compiled']['first_step_s']:.1f} s", flush=True)
    result["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
    write_json(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
