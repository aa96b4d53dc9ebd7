"""Per-frame encoder latency at tiny and full size, in one run, with the ratios the paper's Table F implies.

Timed from uint8 frames to the feature map the policy's compression layer reads, batch 1 unless asked
otherwise, after warm-up runs, median of the repeats; ``torch.inference_mode`` (no gradient graph), one
thread pool as configured.  Full size is timed with *random* weights of the full architectures (no
download is needed; latency does not depend on the weight values).  Speed targets live here, not in tests.

Rows:
* each pixel encoder: ``prepare`` + ``features``;
* ``scr``: sd15 with the null condition (context computed once, as the runner caches it): VAE encoder +
  U-Net down + mid blocks (the forward stops after ``mid``);
* ``sd15 full U-Net``: the same with the whole unmodified U-Net forward (up blocks + output head);
* ``orca``: the ORCA condition (DINOv2-base features, projection, CLIP text encoder) + the SCR path;
* components: VAE encoder alone, truncated U-Net alone, full U-Net alone, text encoder alone.
Ratios: SCR / VC-1, ORCA / SCR, ORCA / VC-1, full / truncated U-Net; ``render`` sets them beside the ratios
of the paper's Table F latencies (read from ``results/paper/params.csv`` through ``bench.paper``).
"""
from __future__ import annotations

import os
import platform
import statistics
import time
from dataclasses import dataclass, field
from typing import Callable

import torch

from bench.paper import paper_latency_ms

DEFAULT_ENCODERS = ("vc1", "clip", "dinov2-base", "siglip", "theia", "sd-vae", "cnn")


@dataclass
class PerfRow:
    size: str
    name: str
    ms: float
    repeats: int
    note: str = ""
    #: Fastest repeat: on a shared machine closer to the uncontended latency than the median.
    min_ms: float = 0.0


@dataclass
class PerfResult:
    machine: dict
    settings: dict
    rows: list[PerfRow] = field(default_factory=list)

    def ms(self, size: str, name: str) -> float | None:
        for r in self.rows:
            if r.size == size and r.name == name:
                return r.ms
        return None

    def ratios(self, size: str) -> dict[str, float]:
        out = {}
        pairs = {"SCR / VC-1": ("scr", "vc1"), "ORCA / SCR": ("orca", "scr"), "ORCA / VC-1": ("orca", "vc1"),
                 "full U-Net / truncated U-Net": ("unet full", "unet down+mid")}
        for label, (a, b) in pairs.items():
            x, y = self.ms(size, a), self.ms(size, b)
            if x is not None and y:
                out[label] = x / y
        return out

    def to_dict(self) -> dict:
        return {"machine": self.machine, "settings": self.settings,
                "rows": [r.__dict__ for r in self.rows],
                "ratios": {s: self.ratios(s) for s in sorted({r.size for r in self.rows})},
                "paper_ms": paper_latency_ms()}


def machine_info(device: str) -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    info = {"cpu": cpu, "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "python": platform.python_version(), "device": device,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
            # Other processes inflate CPU timings: the load when the run started is part of the result.
            "load_average_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}
    if device.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return info


def time_call(fn: Callable[[], object], device: str, warmup: int, repeats: int) -> tuple[float, float]:
    """(median, min) seconds of ``fn`` over ``repeats`` after ``warmup`` calls."""
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def frame_latency_ms(encoder, condition, probe: torch.Tensor, precision: str = "fp32", warmup: int = 1,
                     repeats: int = 3) -> float:
    """Median ms of one input's representation at batch 1 (``frame_features``: encoder, condition and
    what a condition runs per frame), inference mode, in ``precision``: Table F's "Time" column."""
    from bench.data import frame_features
    from bench.precision import autocast, device_type

    dev = device_type(encoder)
    with torch.inference_mode(), autocast(precision, dev):
        median, _ = time_call(lambda: frame_features(encoder, condition, probe), dev, warmup, repeats)
    return 1000.0 * median


def _build(name: str, size: str, device: str, dtype: torch.dtype):
    from bench.registry import ENCODERS
    from encoders._common import random_full_weights

    with random_full_weights():
        enc = ENCODERS.get(name).build(size, seed=0)
    return enc.to(device=device, dtype=dtype).eval()


def run_perf(sizes=("tiny", "full"), encoders=DEFAULT_ENCODERS, device: str = "cpu", batch: int = 1,
             image_size: int = 256, warmup: int = 1, repeats: int = 3, dtype: str = "float32",
             sd: bool = True, orca: bool = True, say: Callable[[str], None] = lambda s: None,
             precision: str = "fp32") -> PerfResult:
    """``dtype`` casts the weights (GPU half precision); ``precision`` runs autocast as a run's
    ``profile.precision`` does (bench/precision.py), weights in float32."""
    from bench.precision import autocast

    tdtype = getattr(torch, dtype)
    res = PerfResult(machine_info(device), {"batch": batch, "image_size": image_size, "warmup": warmup,
                                            "repeats": repeats, "dtype": dtype, "precision": precision,
                                            "weights": "random (full-size "
                                            "architectures) / tiny seeded", "mode": "inference_mode"})
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (batch, image_size, image_size, 3), dtype=torch.uint8, generator=g).to(device)

    def add(size, name, fn, note=""):
        say(f"{size:4s} {name} ...")
        with torch.inference_mode(), autocast(precision, "cuda" if device.startswith("cuda") else "cpu"):
            s, fastest = time_call(fn, device, warmup, repeats)
        res.rows.append(PerfRow(size, name, 1000.0 * s / batch, repeats, note, 1000.0 * fastest / batch))
        say(f"{size:4s} {name}: {1000.0 * s / batch:.1f} ms/frame")

    for size in sizes:
        for name in encoders:
            enc = _build(name, size, device, tdtype)
            add(size, name, lambda: enc.features(enc.prepare(frames)), type(enc.config).backbone)
            del enc
        if not sd:
            continue
        enc = _build("sd15", size, device, tdtype)
        with torch.inference_mode():
            ctx = enc.text.encode_text("").to(tdtype).expand(batch, -1, -1)
            z = enc.prepare(frames)
            z_t = enc.noisy_latents(z)
        t = torch.zeros(batch, dtype=torch.long, device=device)
        add(size, "scr", lambda: enc.features(enc.prepare(frames), ctx), "VAE + U-Net down+mid, null context cached")
        add(size, "vae encoder", lambda: enc.prepare(frames))
        add(size, "unet down+mid", lambda: enc.features(z, ctx), "incl. noise + resize/concat")
        add(size, "unet full", lambda: enc.unet(z_t, t, encoder_hidden_states=ctx, return_dict=False),
            "unmodified forward, all blocks")
        ids = enc.text.token_ids("").to(device)[None].expand(batch, -1)
        add(size, "text encoder", lambda: enc.text.encode_ids(ids))
        if orca:
            cond = _orca_condition(enc, size, device, tdtype)
            if cond is None:
                say("condition 'orca' not registered: ORCA row left out")
            else:
                def orca_frame():
                    prepared = cond.prepare(frames)
                    return enc.features(enc.prepare(frames), cond(prepared.to(device, tdtype), batch))

                add(size, "orca", orca_frame, f"{cond.config.visual_encoder} + prompt + text encoder + SCR path")
        del enc
    return res


def _orca_condition(enc, size: str, device: str, dtype: torch.dtype):
    from bench.registry import CONDITIONS

    if "orca" not in CONDITIONS:
        return None
    from conditions.base import ConditionInputs
    from encoders._common import random_full_weights

    inputs = ConditionInputs(task_name="bin-picking", prompt_name="bin picking", caption="", text=enc.text,
                             encoder=enc, frames=lambda: torch.zeros(1, 64, 64, 3, dtype=torch.uint8),
                             model_size=size, seed=0)
    # The condition builds on the CPU (it probes its visual encoder with a CPU frame), then moves.
    text_device = enc.text.device
    enc.text.to("cpu", torch.float32)
    with random_full_weights():
        cond = CONDITIONS.get("orca").build(inputs)
    enc.text.to(text_device, dtype)
    cond = cond.to(device=device, dtype=dtype).eval()
    venc = getattr(cond, "visual_encoder", None)
    if venc is not None:
        venc.to(device=device, dtype=dtype)
    return cond


def render(res: PerfResult) -> str:
    m = res.machine
    where = m.get("gpu") or f"{m['cpu']} ({m['torch_threads']} torch threads of {m['cpu_count']} CPUs)"
    lines = [f"machine: {where}; torch {m['torch']}; device {m['device']}; load average at start "
             f"{m.get('load_average_1m')}",
             f"settings: batch {res.settings['batch']}, {res.settings['image_size']} px frames, {res.settings['dtype']} "
             f"weights, {res.settings.get('precision', 'fp32')} compute, "
             f"median of {res.settings['repeats']} after {res.settings['warmup']} warm-up; weights: {res.settings['weights']}",
             "",
             f"{'row':16s} {'tiny ms':>10s} {'full ms':>10s} {'full min':>10s} {'paper ms':>9s}  what"]
    paper_ms = paper_latency_ms()
    names = list(dict.fromkeys(r.name for r in res.rows))
    for n in names:
        tiny, full = res.ms("tiny", n), res.ms("full", n)
        note = next((r.note for r in res.rows if r.name == n), "")
        fmt = lambda v: f"{v:10.1f}" if v is not None else f"{'-':>10s}"
        paper = f"{paper_ms[n]:9.0f}" if n in paper_ms else f"{'-':>9s}"
        fmin = next((r.min_ms for r in res.rows if r.name == n and r.size == "full"), None)
        lines.append(f"{n:16s} {fmt(tiny)} {fmt(full)} {fmt(fmin)} {paper}  {note}")
    lines.append("")
    for size in ("tiny", "full"):
        r = res.ratios(size)
        if r:
            lines.append(f"ratios ({size}): " + ", ".join(f"{k} {v:.2f}" for k, v in r.items()))
    p = paper_ms
    lines.append(f"paper (Table F, results/paper/params.csv; GPU not named): SCR / VC-1 {p['scr'] / p['vc1']:.2f}, "
                 f"ORCA / SCR {p['orca'] / p['scr']:.2f}, ORCA / VC-1 {p['orca'] / p['vc1']:.2f}")
    return "\n".join(lines)
