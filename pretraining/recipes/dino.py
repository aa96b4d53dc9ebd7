"""dinov2-small: DINO-style self-distillation (EMA teacher, multi-crop, centring and sharpening) on corpus frames.

Backbone: transformers ``Dinov2Model`` (the class ``encoders/dinov2.py`` and ORCA's visual prompt load), 64 px,
patch 8, width 64 (the small text encoder's width, as DINOv2-base's 768 matches SD's text encoder), 4 layers.
Student sees 2 global crops (64 px, 40-100% of the frame) and 4 local crops (32 px, 10-40%); the teacher, an
EMA of the student (0.996 -> 1), sees the globals.  Head: MLP -> 64-d bottleneck -> weight-normalised
prototypes (1024).  DINOv2's iBOT patch loss and KoLeo regulariser are left out at this scale.
Shipped as a Hugging Face folder (config.json + model.safetensors), the layout of facebook/dinov2-*.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from bench.registry import RECIPES
from pretraining.recipes._base import RecipeConfig

CONFIG = dict(hidden_size=64, num_hidden_layers=4, num_attention_heads=2, patch_size=8, image_size=64, mlp_ratio=4,
              layerscale_value=1.0, layer_norm_eps=1e-6, qkv_bias=True, hidden_act="gelu", use_swiglu_ffn=False)
PROTOTYPES = 1024
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def teacher_probs(logits: torch.Tensor, centre: torch.Tensor, temp: float) -> torch.Tensor:
    """DINO's teacher target: centred, then sharpened by a low temperature."""
    return F.softmax((logits - centre) / temp, -1)


def distill(probs: torch.Tensor, student_scaled: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the student (its logits already divided by the student temperature: a view compared
    with several targets is scaled once) against the teacher's ``probs``, over the last dim."""
    return (-probs * F.log_softmax(student_scaled, -1)).sum(-1).mean()


@torch.no_grad()
def ema_into(teacher: nn.Module, student: nn.Module, momentum: float) -> None:
    """teacher <- momentum * teacher + (1 - momentum) * student, parameter by parameter."""
    for pt, ps in zip(teacher.parameters(), student.parameters()):
        pt.mul_(momentum).add_(ps.detach(), alpha=1 - momentum)


class DinoHead(nn.Module):
    def __init__(self, d: int, hidden: int = 256, bottleneck: int = 64, k: int = PROTOTYPES):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(d, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                 nn.Linear(hidden, bottleneck))
        self.last = nn.utils.parametrizations.weight_norm(nn.Linear(bottleneck, k, bias=False))

    def forward(self, x):
        return self.last(F.normalize(self.mlp(x), dim=-1))


class Student(nn.Module):
    def __init__(self, backbone, head):
        super().__init__()
        self.backbone, self.head = backbone, head

    def forward(self, x):
        return self.head(self.backbone(pixel_values=x).pooler_output)


@dataclass(frozen=True)
class DinoRecipe(RecipeConfig):
    steps: int = 500
    batch: int = 32
    lr: float = 1e-3
    teacher_temp: float = 0.04
    student_temp: float = 0.1
    #: EMA momentum of the teacher at the start (cosine to 1 by the end).
    teacher_momentum: float = 0.996
    description: ClassVar[str] = ("dinov2-small: DINO self-distillation (EMA teacher, 2 global + 4 local crops) on "
                                  "corpus frames; Dinov2Model 64 px / patch 8, width 64, 4 layers.")

    def run(self, out: Path, pool=None) -> dict:
        import copy

        from transformers import Dinov2Config, Dinov2Model

        from pretraining.data import normalise, random_resized_crop, to_float
        from pretraining.trainer import Trainer

        pool = self.pool(pool)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            student = Student(Dinov2Model(Dinov2Config(**CONFIG)), DinoHead(CONFIG["hidden_size"]))
        teacher = copy.deepcopy(student).requires_grad_(False)
        initial = copy.deepcopy(student).requires_grad_(False)
        center = torch.zeros(1, PROTOTYPES)
        tr = Trainer(self.name, {"student": student, "teacher": teacher}, self.steps, self.lr, self.seed,
                     self.workdir(out), warmup=self.warmup, identity=self.to_dict(), weight_decay=0.04)
        tr.params = [p for p in student.parameters() if p.requires_grad]
        tr.opt = torch.optim.AdamW(tr.params, lr=self.lr, weight_decay=0.04)

        def crops(x, g):
            glob = [random_resized_crop(x, 64, (0.4, 1.0), g) for _ in range(2)]
            loc = [random_resized_crop(x, 32, (0.1, 0.4), g) for _ in range(4)]
            n = lambda v: normalise(v, IMAGENET_MEAN, IMAGENET_STD)  # noqa: E731
            return [n(v) for v in glob], [n(v) for v in loc]

        def loss_fn(step, g, net=student, update=True):
            nonlocal center
            x = to_float(pool.frames[pool.batch(self.batch, g)])
            glob, loc = crops(x, g)
            with torch.no_grad():
                t_out = teacher(torch.cat(glob))
                t_prob = teacher_probs(t_out, center, self.teacher_temp).chunk(2)
                if update:
                    center = 0.9 * center + 0.1 * t_out.mean(0, keepdim=True)
            s_out = [net(torch.cat(glob))] + [net(torch.cat(loc))]
            s_logp = [v / self.student_temp for v in s_out[0].chunk(2)] + [v / self.student_temp for v in s_out[1].chunk(4)]
            total, terms = 0.0, 0
            for ti, tp in enumerate(t_prob):
                for si, sl in enumerate(s_logp):
                    if si == ti:
                        continue
                    total = total + distill(tp, sl)
                    terms += 1
            # Cross-entropy = teacher entropy + KL(teacher || student): the KL is what the student lowers
            # (the entropy moves with centring and sharpening, so the loss itself need not fall early on).
            ent = torch.stack([-(p * (p + 1e-9).log()).sum(-1).mean() for p in t_prob]).mean()
            loss = total / terms
            return loss, {"teacher_entropy": ent.detach(), "kl": (loss - ent).detach()}

        def ema(step):
            m = 1 - (1 - self.teacher_momentum) * (math.cos(math.pi * step / self.steps) + 1) / 2
            ema_into(teacher, student, m)

        log = tr.run(loss_fn, after_step=ema)
        # DINO's loss chases a moving target (teacher and centre), so its curve need not fall: the check that
        # the student learned is its loss against the final teacher, trained vs its initial weights.
        with torch.no_grad():
            match = {k: float(loss_fn(self.steps, torch.Generator().manual_seed(7), net.eval(), update=False)[0])
                     for k, net in (("initial", initial), ("trained", student))}
        out = Path(out)
        teacher.backbone.save_pretrained(str(out), safe_serialization=True)  # DINO ships the teacher
        return {"steps": self.steps, "final_loss": log[-1]["loss"], "loss_vs_final_teacher": match,
                "seconds": round(tr.seconds, 1), "log": log}


RECIPES.register(DinoRecipe(name="dinov2-small"))
