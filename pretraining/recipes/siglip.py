"""siglip-small: SigLIP's pairwise sigmoid loss on corpus (frame, caption) pairs, with SigLIP 2's dense losses,
from PyTorch's per-layer default init.

Image tower: transformers ``SiglipVisionModel`` (the class ``encoders/siglip.py`` loads), 64 px, patch 8, width
128, 4 layers, with its attention-pooling head for training.  Text tower: ``SiglipTextModel`` of width 64 over
CLIP's BPE ids (SigLIP's SentencePiece vocabulary cannot be downloaded here; the tokenizer does not change
the objective).  Loss: -log sigmoid(z_ij * (t <x_i, y_j> + b)), z_ij = +1 for pairs with the same text, -1
otherwise, t and b learned (init 10 and -10 as in SigLIP).  Shipped: the vision tower without its head
(config.json + model.safetensors), the layout ``SiglipVisionModel.from_pretrained`` reads.  The encoder's
features (``last_hidden_state``, post-layernormed patch tokens) are what the probe and the policy read.

SigLIP 2 (Tschannen et al. 2025) adds two self-distillation losses against an EMA teacher of the image tower, here
for the second half of training (``dense_from``; SigLIP 2: the last 20%): local-to-global consistency (SILC: the
student's local crops predict the teacher's global view, weight 1) and masked prediction (TIPS: half the student's
patch embeddings replaced by a mask token, each masked patch predicts the teacher's patch from the full view, weight
0.25), both DINO-style cross-entropies over prototypes with a centred, sharpened teacher.  Its LocCa captioning
decoder is left out: the captions here are short templates (tried, below).

The init is what makes this tower learn.  transformers' SigLIP init (a position table of std 1/sqrt(width) = 0.088)
starts it with nearly parallel patch tokens: the mean cosine between two of a frame's ``last_hidden_state`` tokens
is 0.98, and 0.34 once the mean token over frames and positions is removed (64 reacher frames).  Every run trained
from it kept them so (0.16 to 0.55 centred, 23 trained towers measured) and probed under the random twin or tied it.  PyTorch's
per-layer defaults, the twins' own init (``bench.probe.randomize``, here under the recipe's seed; the twins use
1000+), start them distinct: 0.13 to 0.16 raw, -0.02 centred.  The position table's scale does most of it: transformers'
init with nn.Embedding's N(0, 1) table gives 0.56 raw, -0.01 centred.  From those defaults the tokens stay distinct
through training (0.03 centred; the tower shipped until stop 33, from transformers' init: 0.44).
Measured (``bench probe --rows siglip --seeds 0,1,2 --weights siglip=DIR``, 300 frames a task, against the three
twins' mean of 0.391, on an AVX2 AMD EPYC), this recipe from training seeds 0 / 1 / 2 gives 0.425 / 0.436 / 0.424
(mean 0.428), over the twins' mean on 9 / 10 / 10 of 12 tasks (those runs on 1 thread; the shipped weights,
``bench pretrain siglip-small`` on 2 threads, differ by float rounding and probe 0.417, 10/12).  Variants from these
defaults, one change each:
- DINOv3's Gram anchoring (Simeoni et al. 2025; dino.txt uses it while aligning a tower to text): an MSE between
  each frame's token-to-token cosine matrix and that of a frozen copy of the tower at step 0, every step.  At
  weight 2 it gives 0.427 / 0.423 / 0.415 (11 / 12 / 10 of 12 tasks) from seeds 0 / 1 / 2, and at weight 10
  0.421 (seed 0).  It keeps the tokens distinct (-0.01 centred) and wins a task or two more, but its mean is lower
  (0.422 vs 0.428), so it is not shipped.
- big_vision's fixed 2-D sin-cos position table (frozen), from transformers' init otherwise: 0.378 (6/12).
An earlier single run of the same init change (commit c93bd3f, on another machine; its script was not kept) probed
0.386.  That run is not reproduced here, and the runs above are.

Before stop 33 the recipe started from transformers' init.  41 runs from it, in earlier stops, never beat the twin
(0.389 for seed 0, 0.391 for seeds 0-2) on most tasks over seeds.  Mean R^2, one run each unless noted:
- SigLIP 1 (the sigmoid loss alone): 0.359.  Mean-pooled tokens at 800 steps: 0.344.  "<name>: <phrase>"
  captions: 0.366 to 0.383.  No crops with weight decay 1e-4: 0.360 to 0.374.  lr 3e-4: 0.365.  SigLIP's own
  labelling: 0.382.  Batches of 256: 0.361.
- SigLIP 2's dense losses: 0.375 from 80% of training, 0.383 from 50% (shipped then; retrained here from seeds 0 / 1 / 2:
  0.368 / 0.376 / 0.373), 0.364 from the start.  Masked weight 1: 0.374.  1000 steps: 0.366.  The sigmoid loss
  cut to weight 0.1 / 0.3: 0.365 / 0.357.  The EMA teacher exported: 0.365.
- SigLIP 2's LocCa: the captioning decoder 0.378.  Referring expressions with the simulator's points: 0.370 / 0.360.
- The tower: CLIP's class-token pooling, 0.351 / 0.364.  An MLP projector, 0.380.  Width 192, 0.366 (its twin 0.381).
- The loss: CLIP's InfoNCE with / without the dense losses, 0.373 / 0.354.  clip-small's text tower, 0.360.
  Captions naming each joint's quintile, 0.365.  SimMIM's masked-pixel prediction, 0.370 / 0.362.
- No text: dinov2-small's DINO recipe on this tower, 0.396 / 0.389 / 0.383 over seeds 0-2, a tie.  With the
  sigmoid loss at weight 0.3: 0.396 / 0.374 / 0.387.
- Probed at every depth, each trained block dropped some of the state.  The patch embeddings probed 0.391, and the
  blocks 0.371 to 0.382, while the twins stayed 0.385 to 0.398.
Run to run, float rounding across CPUs moves one trained run's probe by about 0.015.  A run on one machine is
repeatable.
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

VISION = dict(hidden_size=128, intermediate_size=512, num_hidden_layers=4, num_attention_heads=4, patch_size=8,
              image_size=64)
TEXT = dict(vocab_size=49408, hidden_size=64, intermediate_size=256, num_hidden_layers=4, num_attention_heads=4,
            max_position_embeddings=77, projection_size=128)


def sigmoid_loss(img, txt, t, b, same):
    logits = t * img @ txt.t() + b
    z = same.float() * 2 - 1
    return -F.logsigmoid(z * logits).sum(1).mean()


class Dense(nn.Module):
    """SigLIP 2's dense-loss parts: the heads for the global view and for patch tokens, a learned mask token,
    and the teacher outputs' running centres (buffers, so a resumed run restores them)."""

    def __init__(self, d: int):
        super().__init__()
        from pretraining.recipes.dino import PROTOTYPES, DinoHead

        self.global_head, self.patch_head = DinoHead(d), DinoHead(d)
        self.mask_token = nn.Parameter(torch.zeros(d))
        self.register_buffer("global_centre", torch.zeros(1, PROTOTYPES))
        self.register_buffer("patch_centre", torch.zeros(1, PROTOTYPES))


class Tower(nn.Module):
    """The image tower and its dense heads: what the EMA teacher copies."""

    def __init__(self, vision, dense: Dense):
        super().__init__()
        self.vision, self.dense = vision, dense

    def forward(self, x, mask=None, interpolate=False):
        """(pooled, patch tokens); ``mask`` (B, N) bool replaces those patch embeddings by the mask token
        (a forward hook on the patch embedding: the model's own forward runs unchanged)."""
        hook = None
        if mask is not None:
            def swap(_m, _inp, out):  # out: (B, D, g, g) conv output
                flat = out.flatten(2).transpose(1, 2)
                flat = torch.where(mask[..., None], self.dense.mask_token.to(flat.dtype), flat)
                return flat.transpose(1, 2).reshape(out.shape)
            # transformers 5 flattens SiglipVisionModel (no .vision_model); 4.x nests it
            embeddings = getattr(self.vision, "vision_model", self.vision).embeddings
            hook = embeddings.patch_embedding.register_forward_hook(swap)
        try:
            o = self.vision(pixel_values=x, interpolate_pos_encoding=interpolate)
        finally:
            if hook is not None:
                hook.remove()
        return o.pooler_output, o.last_hidden_state


@dataclass(frozen=True)
class SiglipRecipe(RecipeConfig):
    steps: int = 500
    batch: int = 64
    lr: float = 1e-3
    #: Fraction of training after which SigLIP 2's dense losses join (SigLIP 2: 0.8; here 0.5, measured best
    #: of 0.0 / 0.5 / 0.8); 1.0: SigLIP 1.
    dense_from: float = 0.5
    local_global_weight: float = 1.0
    masked_weight: float = 0.25
    mask_ratio: float = 0.5
    local_crops: int = 4
    teacher_temp: float = 0.04
    student_temp: float = 0.1
    teacher_momentum: float = 0.996
    description: ClassVar[str] = ("siglip-small: SigLIP sigmoid pairwise loss on corpus (frame, caption) pairs, "
                                  "SigLIP 2's self-distillation and masked prediction in the second half; "
                                  "SiglipVisionModel 64 px / patch 8, width 128, 4 layers, from PyTorch's "
                                  "per-layer default init.")

    def run(self, out: Path, pool=None) -> dict:
        import copy

        from transformers import SiglipTextConfig, SiglipTextModel, SiglipVisionConfig, SiglipVisionModel

        from bench.probe import randomize
        from pretraining.data import normalise, random_resized_crop, to_float
        from pretraining.recipes.clip import TextIds, same_text
        from pretraining.recipes.dino import distill, ema_into, teacher_probs
        from pretraining.trainer import Trainer

        pool = self.pool(pool)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            vision = SiglipVisionModel(SiglipVisionConfig(**VISION, vision_use_head=True))
            text = SiglipTextModel(SiglipTextConfig(**TEXT))
            # PyTorch's per-layer defaults, not transformers' SigLIP init, whose patch tokens start nearly
            # parallel and stay so through training (the docstring's measurements).
            randomize(vision, self.seed)
            tower = Tower(vision, Dense(VISION["hidden_size"]))
        teacher = copy.deepcopy(tower).requires_grad_(False)
        bias = nn.ParameterDict({"t": nn.Parameter(torch.tensor(math.log(10.0))), "b": nn.Parameter(torch.tensor(-10.0))})
        ids = TextIds()
        tr = Trainer(self.name, {"tower": tower, "text": text, "bias": bias, "teacher": teacher}, self.steps,
                     self.lr, self.seed, self.workdir(out), warmup=self.warmup, identity=self.to_dict())
        dense_start = int(round(self.dense_from * self.steps))
        n_patch = (VISION["image_size"] // VISION["patch_size"]) ** 2
        norm = lambda v: normalise(v, (0.5,) * 3, (0.5,) * 3)  # noqa: E731

        def loss_fn(step, g):
            idx = pool.batch(self.batch, g)
            texts = pool.texts(idx, g)
            frames = to_float(pool.frames[idx])
            x = norm(random_resized_crop(frames, 64, (0.6, 1.0), g))
            pooled, _ = tower(x)
            img = F.normalize(pooled, dim=-1)
            txt = F.normalize(text(input_ids=ids(texts)).pooler_output, dim=-1)
            loss = sigmoid_loss(img, txt, bias["t"].exp(), bias["b"], same_text(texts))
            if step < dense_start:
                return loss, {"sigmoid": loss.detach()}
            if step == dense_start:  # the teacher starts as the student of this step (SigLIP 2's stage 2)
                teacher.load_state_dict(tower.state_dict())
            d = tower.dense
            with torch.no_grad():
                t_pooled, t_patch = teacher(x)
                t_global, t_local = teacher.dense.global_head(t_pooled), teacher.dense.patch_head(t_patch)
            loc = torch.cat([norm(random_resized_crop(frames, 32, (0.1, 0.4), g)) for _ in range(self.local_crops)])
            s_global = d.global_head(tower(loc, interpolate=True)[0])
            lg = distill(teacher_probs(t_global, d.global_centre, self.teacher_temp).repeat(self.local_crops, 1),
                         s_global / self.student_temp)
            mask = torch.rand(self.batch, n_patch, generator=g) < self.mask_ratio
            s_patch = d.patch_head(tower(x, mask=mask)[1])
            mp = distill(teacher_probs(t_local[mask], d.patch_centre, self.teacher_temp),
                         s_patch[mask] / self.student_temp)
            with torch.no_grad():
                d.global_centre.mul_(0.9).add_(t_global.mean(0, keepdim=True), alpha=0.1)
                d.patch_centre.mul_(0.9).add_(t_local.flatten(0, 1).mean(0, keepdim=True), alpha=0.1)
            total = loss + self.local_global_weight * lg + self.masked_weight * mp
            return total, {"sigmoid": loss.detach(), "local_global": lg.detach(), "masked": mp.detach()}

        def ema(step):
            if step < dense_start:
                return
            frac = (step - dense_start) / max(1, self.steps - dense_start)
            # The teacher's buffers (constant position ids, unused centres) need no update.
            ema_into(teacher, tower, 1 - (1 - self.teacher_momentum) * (math.cos(math.pi * frac) + 1) / 2)

        log = tr.run(loss_fn, after_step=ema)
        trained = tr.final("tower").vision
        headless = SiglipVisionModel(SiglipVisionConfig(**VISION, vision_use_head=False))
        state = {k: v for k, v in trained.state_dict().items() if not k.startswith("head.")}
        missing, unexpected = headless.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise RuntimeError(f"siglip export: missing {missing}, unexpected {unexpected}")
        headless.save_pretrained(str(Path(out)), safe_serialization=True)
        return {"steps": self.steps, "final_loss": log[-1]["loss"], "final_sigmoid": log[-1].get("sigmoid"),
                "seconds": round(tr.seconds, 1), "log": log}


RECIPES.register(SiglipRecipe(name="siglip-small"))
