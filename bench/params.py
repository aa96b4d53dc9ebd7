"""Parameter counts as the paper counts them (Table F and Table 3), from the model objects of a run.

What the paper's totals count follows from its own numbers (it states only the totals; they are in
``results/paper/params.csv``, and ``tests/test_params.py`` checks each step below against them):
* **the modules that run** to turn a frame into the feature map: SCR's total is SD 1.5's VAE encoder with
  ``quant_conv`` + the U-Net without its up blocks and output head (the forward stops after ``mid``); the
  VAE decoder and the up blocks never run.  VC-1's total is the ViT-L/16 without a head.
* ORCA's total is SCR's + its frozen visual encoder (DINOv2-base) + its learnable condition;
* **the CLIP text encoder is not counted** (run by every SD method): ORCA's total minus SCR's minus ORCA's
  learnable count is DINOv2-base alone, with no room left for the text tower;
* learnable parameters are the representation's (encoder + condition): SCR and VC-1 are listed with 0
  although they train the same compression layer and policy as ORCA.

So the count here is measured, not listed: one probe frame goes through the run's own ``frame_features``
path with a forward pre-hook on every module of the encoder, the condition and a condition's frozen
visual encoder; the parameters owned by the modules that started, or by a module one of whose parts
started (minus the text encoder's), are the total, and trainable representation parameters are the learnable count.  A full-size model can be counted
on the ``meta`` device (no memory, no arithmetic), which ``bench params`` and the tests do.

The paper's numbers are read from ``results/paper/params.csv`` only (``bench.paper``).
"""
from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

from bench.paper import paper_value

M = 1e6


@dataclass(frozen=True)
class ParamRow:
    name: str
    ours: int
    #: The paper's value in millions (None: no paper value).
    paper_m: float | None = None
    source: str = ""
    note: str = ""

    @property
    def ours_m(self) -> float:
        return self.ours / M

    @property
    def matches(self) -> bool | None:
        """Equal to the paper's number at its precision (0.1M)."""
        return None if self.paper_m is None else round(self.ours_m, 1) == round(self.paper_m, 1)


# --- counting the modules that run -------------------------------------------------------------------------
def _n(module: nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


@contextlib.contextmanager
def _eager():
    """No TorchScript traces (encoders/tracing.py): a traced stage runs without calling its modules' hooks."""
    before = os.environ.get("ORCA_NO_TRACE")
    os.environ["ORCA_NO_TRACE"] = "1"
    try:
        yield
    finally:
        if before is None:
            del os.environ["ORCA_NO_TRACE"]
        else:
            os.environ["ORCA_NO_TRACE"] = before


def counted_parameters(encoder: nn.Module, condition: nn.Module | None, probe: torch.Tensor) -> dict[str, int]:
    """Table F's counts for a built (encoder, condition): {"total", "learnable", "frozen_run", "not_run",
    "text_encoder"} (see the module docstring).  ``probe``: one raw input (1, H, W, 3) uint8 frame, or
    (1, D) state, on the models' device (``meta`` works)."""
    from bench.data import frame_features

    roots = [encoder, condition, getattr(condition, "visual_encoder", None)]
    roots = [r for r in roots if r is not None]
    text = getattr(encoder, "text", None)
    excluded = {id(p) for p in text.parameters()} if isinstance(text, nn.Module) else set()
    ran: dict[int, nn.Module] = {}

    def mark(module, args):  # a pre-hook returning non-None would replace the module's inputs
        ran[id(module)] = module

    handles = [m.register_forward_pre_hook(mark) for root in roots for m in root.modules()]
    try:
        with _eager():
            frame_features(encoder, condition, probe)
    finally:
        for h in handles:
            h.remove()
    # A module's own parameters count if it ran or a submodule of it ran: a caller may use a module's
    # parts without its forward (timm's ``forward_features`` reads the ViT's own ``pos_embed``).
    used = [m for r in roots for m in r.modules() if any(id(d) in ran for d in m.modules())]
    params: dict[int, nn.Parameter] = {}
    for m in used:
        for p in m.parameters(recurse=False):
            params[id(p)] = p
    every = {id(p): p for r in roots for p in r.parameters()}
    learnable = {i: p for i, p in every.items() if p.requires_grad and i not in excluded}
    frozen_run = {i: p for i, p in params.items() if i not in excluded and i not in learnable}
    counted = {**frozen_run, **learnable}
    return {"total": sum(p.numel() for p in counted.values()),
            "learnable": sum(p.numel() for p in learnable.values()),
            "frozen_run": sum(p.numel() for p in frozen_run.values()),
            "not_run": sum(p.numel() for i, p in every.items() if i not in counted and i not in excluded),
            "text_encoder": sum(p.numel() for i, p in every.items() if i in excluded)}


def probe_input(cfg, demos=None, device: str | torch.device = "cpu") -> torch.Tensor:
    """One raw input of a run's encoder: a black frame at the profile's size, or a demo's first state."""
    if type(cfg.encoder).uses_pixels:
        s = cfg.profile.image_size
        return torch.zeros(1, s, s, 3, dtype=torch.uint8, device=device)
    return torch.from_numpy(demos.episodes[0].obs[:1]).float().to(device)


def method_counts(method: str, task: str = "pen", profile: str = "paper") -> dict[str, int]:
    """``counted_parameters`` of a registered method's full-size models, built on the ``meta`` device with
    random weights (the same builders a run uses; no weights, memory or arithmetic)."""
    from bench.build import _build_encoder, build_condition, resolve_run
    from encoders._common import random_full_weights

    cfg = resolve_run(task, method, 0, profile, check_weights=False)
    if not type(cfg.encoder).uses_pixels:
        raise ValueError(f"method {method!r} reads the state; Table F counts pixel encoders")
    frames = lambda: torch.zeros(1, 64, 64, 3, dtype=torch.uint8)  # noqa: E731 - never read: no TADP here
    with torch.device("meta"), random_full_weights():
        encoder = _build_encoder(cfg)  # not build_encoder: its per-process cache must never hold a meta model
        condition = build_condition(cfg, encoder, frames, extra={})
    return counted_parameters(encoder, condition, probe_input(cfg, device="meta"))


def sd_block_counts() -> dict[str, int]:
    """SD 1.5's U-Net parts at full size (meta device): what Table 3's fine-tuning row trains."""
    from diffusers import UNet2DConditionModel

    from encoders.sd15 import UNET_FULL_CONFIG

    with torch.device("meta"):
        unet = UNet2DConditionModel(**UNET_FULL_CONFIG)
    return {"unet": _n(unet), "unet_down": _n(unet.down_blocks), "unet_mid": _n(unet.mid_block),
            "unet_up": _n(unet.up_blocks)}


# --- bench params ------------------------------------------------------------------------------------------
#: (row, method, paper table, paper quantity, which count, what).
ROWS = (
    ("VC-1 total", "vc1", "efficiency", "total_params", "total", "ViT-L/16 without a head"),
    ("VC-1 learnable", "vc1", "efficiency", "learnable_params", "learnable", "frozen"),
    ("VC-1 full fine-tuning", "vc1-finetune", "table3", "learnable_params", "learnable", "24 transformer blocks"),
    ("VC-1 RoboAdapter learnable", "vc1-roboadapter", "table3", "learnable_params", "learnable",
     "adapter 1024-366-1024 after each block (encoders/finetune.py)"),
    ("SCR total", "scr", "efficiency", "total_params", "total", "VAE encoder + quant_conv + U-Net down + mid"),
    ("SCR learnable", "scr", "efficiency", "learnable_params", "learnable", "frozen"),
    ("SCR full fine-tuning", "scr-finetune", "table3", "learnable_params", "learnable", "U-Net down + mid blocks"),
    ("SCR LoRA learnable", "scr-lora", "table3", "learnable_params", "learnable",
     "rank 50 on attn1/attn2 q,k,v,out, down + mid (encoders/finetune.py)"),
    ("ORCA total", "orca", "efficiency", "total_params", "total", "SCR + DINOv2-base + learnable condition"),
    ("ORCA learnable", "orca", "efficiency", "learnable_params", "learnable", "task prompt + visual projection"),
)


def table(progress: Callable[[str], None] | None = None) -> tuple[list[ParamRow], list[str]]:
    """The rows of ``bench params`` and notes (e.g. a method that is not registered)."""
    from bench.registry import METHODS

    say = progress or (lambda s: None)
    notes: list[str] = []
    counts: dict[str, dict[str, int]] = {}
    rows: list[ParamRow] = []
    for label, method, paper_table, quantity, which, note in ROWS:
        if method not in METHODS:
            notes.append(f"method {method!r} is not registered: row {label!r} left out")
            continue
        if method not in counts:
            say(method)
            counts[method] = method_counts(method)
        src = {"efficiency": "Table F", "table3": "Table 3"}[paper_table]
        rows.append(ParamRow(label, counts[method][which], paper_value(paper_table, method, quantity), src, note))
    sd = sd_block_counts()
    rows.append(ParamRow("SD 1.5 U-Net (all blocks)", sd["unet"], None, "", f"up blocks {sd['unet_up'] / M:.2f}M "
                                                                               "never run"))
    for method in ("scr", "orca"):
        if method in counts:
            rows.append(ParamRow(f"{method.upper()} not counted: text encoder", counts[method]["text_encoder"], None,
                                 "", "frozen CLIP ViT-L/14 text tower; runs, but not in Table F's totals"))
            rows.append(ParamRow(f"{method.upper()} not counted: never run", counts[method]["not_run"], None, "",
                                 "VAE decoder, U-Net up blocks and output head"))
    say("encoders")
    for name, n in encoder_counts().items():
        if isinstance(n, str):
            notes.append(f"encoder {name}: not counted on the meta device ({n})")
        else:
            rows.append(ParamRow(f"encoder {name}", n, None, "", "modules that run (meta device)"))
    return rows, notes


def encoder_counts() -> dict[str, int | str]:
    """Counted parameters of every registered pixel encoder without a condition (full size, meta device);
    the error, for an encoder whose forward does not run on the meta device."""
    from bench.registry import ENCODERS
    from encoders._common import random_full_weights

    out = {}
    for name in ENCODERS.names():
        cfg = ENCODERS.get(name)
        if not type(cfg).uses_pixels or type(cfg).takes_context:
            continue
        try:
            with torch.device("meta"), random_full_weights():
                enc = cfg.build("full", seed=0)
            probe = torch.zeros(1, 256, 256, 3, dtype=torch.uint8, device="meta")
            out[name] = counted_parameters(enc, None, probe)["total"]
        except Exception as e:  # noqa: BLE001 - one encoder's meta limits do not hide the other rows
            out[name] = f"{type(e).__name__}: {str(e)[:120]}"
    return out


def render(rows: list[ParamRow], notes: list[str]) -> str:
    lines = [f"{'':38s} {'ours (M)':>10s} {'paper (M)':>10s}  match  source   what",
             "-" * 100]
    for r in rows:
        paper = f"{r.paper_m:10.1f}" if r.paper_m is not None else f"{'-':>10s}"
        match = {True: "yes", False: "NO", None: ""}[r.matches]
        lines.append(f"{r.name:38s} {r.ours_m:10.2f} {paper}  {match:5s}  {r.source:8s} {r.note}")
    lines += [f"note: {n}" for n in notes]
    lines.append("paper numbers: results/paper/params.csv; counts: modules that run on one probe frame "
                 "(bench/params.py)")
    return "\n".join(lines)
