"""theia-small: Theia's distillation (Shang et al., CoRL 2024) of the small teachers shipped here into one ViT.

Student: the transformers ``ViTModel`` (DeiT config) that ``encoders/theia.py`` builds, 64 px, patch 8, width 128,
4 layers, 2 heads of 64 (DeiT's head width).  Teachers, frozen, loaded through their encoders' real loaders with
the small profile's settings from this weights root: dinov2-small (an 8x8 map of spatial tokens at 64 px) and
the SD-VAE small's latents (16x16x4), the two whose features beat their random twins by the most.  As in Theia, only spatial tokens are distilled (CLS dropped): one translator per
teacher (a token-wise MLP) maps the student's spatial tokens to that teacher's features, which are standardised
per channel (mean and std measured on ``STATS_FRAMES`` training frames before training); the loss is, summed
over teachers, (1 - cosine similarity) + smooth-L1 between translated and normalised teacher tokens.
Shipped: ``model.safetensors`` in the key layout of Theia's checkpoints (``backbone.model.*`` the ViT,
``translator.translators.<teacher>.*`` the heads, which the ``theia`` encoder drops).

Probe (results/probe/theia, twins seeds 0-2): 0.417 vs its twins' 0.398, 9/12 tasks, over raw pixels' 0.403.
Distilled from clip-small, dinov2-small and vc1-small instead (shipped until stop 26) it probed 0.396 vs 0.402
(6/12): CLIP's and VC-1's own gains over their twins are small, so there was little to inherit.  Tried and not
shipped: sd15-small, the best probed
representation (0.442), as a fourth teacher (its null-condition d+m map, 4x4 at 64 px), 300 steps: 0.388 vs
0.405 (twin seeds 0, 1), 6/12, reacher 0.069 (the student's tokens follow SD's coarse map and lose the arm).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from bench.registry import RECIPES
from pretraining.recipes._base import RecipeConfig

STUDENT = dict(hidden_size=128, num_hidden_layers=4, num_attention_heads=2, intermediate_size=512, patch_size=8,
               image_size=64)
#: Teacher (registered encoder name) -> the recipe whose weights it loads.
#: The two teachers that learned the most here (probe gain over their random twins: SD-VAE small's latents
#: +0.10, DINOv2 small +0.04; CLIP and VC-1 small +0.01).  Theia's own teachers (CLIP, DINOv2, ViT, SAM, Depth
#: Anything) have no small stand-in here besides CLIP and DINOv2.
TEACHERS = {"dinov2-small": "dinov2-small", "sd-vae": "sd15-small"}
TRANSLATOR_WIDTH = 256
STATS_FRAMES = 512
FILE = "model.safetensors"


def load_teachers(root: Path) -> dict:
    """The frozen teacher encoders, built by their own loaders from the sibling weights folders in ``root``
    with the small profile's other settings (input sizes)."""
    from bench.build import FROZEN_ENCODER_SEED
    from bench.config import override
    from bench.profiles import SMALL_WEIGHTS
    from bench.registry import ENCODERS

    teachers = {}
    for enc, recipe in TEACHERS.items():
        settings = dict(SMALL_WEIGHTS[enc])
        inside = Path(settings["weights"]).relative_to(Path("weights") / recipe)  # vc1: the .pth inside the folder
        settings["weights"] = str(Path(root) / recipe / inside)
        teachers[enc] = override(ENCODERS.get(enc), settings, f"theia teacher {enc}.").build("full", FROZEN_ENCODER_SEED)
    return teachers


class Translators(nn.Module):
    """Theia's translator heads: student spatial tokens (B, N, C) -> each teacher's (B, N_t, C_t) on its grid."""

    def __init__(self, width: int, teacher_dims: dict[str, int]):
        super().__init__()
        self.translators = nn.ModuleDict({
            k: nn.Sequential(nn.Linear(width, TRANSLATOR_WIDTH), nn.GELU(), nn.Linear(TRANSLATOR_WIDTH, d))
            for k, d in teacher_dims.items()})

    def forward(self, tokens: torch.Tensor, grids: dict[str, tuple[int, int]]) -> dict[str, torch.Tensor]:
        from encoders._common import tokens_to_map

        out = {}
        for k, head in self.translators.items():
            m = tokens_to_map(head(tokens))
            if tuple(m.shape[-2:]) != tuple(grids[k]):
                m = F.interpolate(m, size=grids[k], mode="bilinear", align_corners=False)
            out[k] = m.flatten(2).transpose(1, 2)
        return out


def distill_loss(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Theia's per-teacher loss on (B, N, C) tokens: (1 - cosine) + smooth-L1 -> (loss, cosine part, L1 part)."""
    cos = 1.0 - F.cosine_similarity(pred, target, dim=-1).mean()
    l1 = F.smooth_l1_loss(pred, target)
    return cos + l1, cos, l1


@torch.no_grad()
def teacher_tokens(teachers: dict, frames: torch.Tensor) -> dict[str, torch.Tensor]:
    """uint8 frames -> each teacher's spatial tokens (B, N, C) as its encoder computes its features."""
    return {k: t.features(t.prepare(frames)).flatten(2).transpose(1, 2) for k, t in teachers.items()}


@torch.no_grad()
def teacher_stats(teachers: dict, frames: torch.Tensor, chunk: int = 128) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Per-channel mean and std of each teacher's tokens over ``frames``."""
    toks = [teacher_tokens(teachers, frames[i:i + chunk]) for i in range(0, len(frames), chunk)]
    stats = {}
    for k in teachers:
        x = torch.cat([t[k] for t in toks]).flatten(0, 1)
        stats[k] = (x.mean(0), x.std(0) + 1e-6)
    return stats


@dataclass(frozen=True)
class TheiaRecipe(RecipeConfig):
    steps: int = 300
    batch: int = 64
    lr: float = 1e-3
    requires: ClassVar[tuple[str, ...]] = tuple(TEACHERS.values())
    description: ClassVar[str] = ("theia-small: Theia distillation of dinov2-small and sd15-small's VAE latents "
                                  "(frozen) into a DeiT-style ViTModel 64 px / patch 8, width 128, 4 layers: spatial tokens -> "
                                  "one MLP translator per teacher, (1 - cosine) + smooth-L1 on per-channel standardised "
                                  "teacher tokens.")

    def run(self, out: Path, pool=None) -> dict:
        from encoders._common import IMAGENET_MEAN, IMAGENET_STD, pixels
        from encoders.theia import build_vit
        from pretraining.trainer import Trainer

        pool = self.pool(pool)
        out = Path(out)
        teachers = load_teachers(out.parent)
        probe = pool.frames[torch.linspace(0, len(pool) - 1, min(STATS_FRAMES, len(pool))).round().long()]
        stats = teacher_stats(teachers, probe)
        grids = {k: t.features(t.prepare(probe[:1])).shape[-2:] for k, t in teachers.items()}
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            student = build_vit("full", STUDENT)
            heads = Translators(STUDENT["hidden_size"], {k: int(mu.shape[0]) for k, (mu, _) in stats.items()})
        tr = Trainer(self.name, {"student": student, "translator": heads}, self.steps, self.lr, self.seed,
                     self.workdir(out), warmup=self.warmup,
                     identity={**self.to_dict(), "teachers": TEACHERS})  # a resume point of other teachers is stale

        def loss_fn(step, g):
            frames = pool.frames[pool.batch(self.batch, g)]
            # The student's input is what the theia encoder's prepare gives at this size (ImageNet mean/std).
            x = pixels(frames, STUDENT["image_size"], STUDENT["image_size"], IMAGENET_MEAN, IMAGENET_STD)
            tokens = student(pixel_values=x).last_hidden_state[:, 1:]
            preds = heads(tokens, grids)
            targets = teacher_tokens(teachers, frames)
            total, logs = 0.0, {}
            for k, target in targets.items():
                mu, sd = stats[k]
                loss, cos, l1 = distill_loss(preds[k], (target - mu) / sd)
                total = total + loss
                logs[f"{k}_cos"], logs[f"{k}_l1"] = cos.detach(), l1.detach()
            return total, logs

        log = tr.run(loss_fn)
        export(out, tr.final("student"), tr.final("translator"))
        return {"steps": self.steps, "final_loss": log[-1]["loss"], "seconds": round(tr.seconds, 1),
                "teachers": dict(TEACHERS), "log": log}


def export(out: Path, student: nn.Module, heads: nn.Module) -> None:
    from safetensors.torch import save_file

    from bench.io import atomic_path
    from encoders.theia import PREFIX

    out.mkdir(parents=True, exist_ok=True)
    state = {f"{PREFIX}{k}": v.detach().contiguous() for k, v in student.state_dict().items()}
    state.update({f"translator.{k}": v.detach().contiguous() for k, v in heads.state_dict().items()})
    with atomic_path(out / FILE) as tmp:
        save_file(state, str(tmp))


RECIPES.register(TheiaRecipe(name="theia-small"))
