"""siglip-small: SigLIP's pairwise sigmoid loss on corpus (frame, caption) pairs.

Image tower: transformers ``SiglipVisionModel`` (the class ``encoders/siglip.py`` loads), 64 px, patch 8, width
128, 4 layers, with its attention-pooling head for training.  Text tower: ``SiglipTextModel`` of width 64 over
CLIP's BPE ids (SigLIP's SentencePiece vocabulary cannot be downloaded here; the tokenizer does not change
the objective).  Loss: -log sigmoid(z_ij * (t <x_i, y_j> + b)), z_ij = +1 for pairs with the same text, -1
otherwise, t and b learned (init 10 and -10 as in SigLIP).  Shipped: the vision tower without its head
(config.json + model.safetensors), the layout ``SiglipVisionModel.from_pretrained`` reads.  The encoder's
features (``last_hidden_state``, post-layernormed patch tokens) are exactly what the head pools in training.

This recipe fails its probe (results/probe: mean R^2 0.359 vs 0.389 for the random twin; the untrained
transformers init gives 0.382); the reading: at this scale the loss pulls the pooled patch tokens toward the
few caption buckets (task, coarse state words) and away from the joint angles the probe reads.  Retries, none beating the twin: mean-pooled tokens, 800 steps 0.344; "<name>: <phrase>"
captions with crops, 400 steps 0.372 / 0.383 / 0.366 at steps 100 / 200 / 400; the same without crops and
with weight decay 1e-4, 250 steps 0.374 / 0.360 at 125 / 250, and at lr 3e-4 0.365 at step 125.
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


@dataclass(frozen=True)
class SiglipRecipe(RecipeConfig):
    steps: int = 500
    batch: int = 64
    lr: float = 1e-3
    description: ClassVar[str] = ("siglip-small: SigLIP sigmoid pairwise loss on corpus (frame, caption) pairs; "
                                  "SiglipVisionModel 64 px / patch 8, width 128, 4 layers.")

    def run(self, out: Path, pool=None) -> dict:
        from transformers import SiglipTextConfig, SiglipTextModel, SiglipVisionConfig, SiglipVisionModel

        from pretraining.data import normalise, random_resized_crop, to_float
        from pretraining.recipes.clip import TextIds, same_text
        from pretraining.trainer import Trainer

        pool = self.pool(pool)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            vision = SiglipVisionModel(SiglipVisionConfig(**VISION, vision_use_head=True))
            text = SiglipTextModel(SiglipTextConfig(**TEXT))
        bias = nn.ParameterDict({"t": nn.Parameter(torch.tensor(math.log(10.0))), "b": nn.Parameter(torch.tensor(-10.0))})
        ids = TextIds()
        tr = Trainer(self.name, {"vision": vision, "text": text, "bias": bias}, self.steps, self.lr, self.seed,
                     self.workdir(), warmup=self.warmup, identity=self.to_dict())

        def loss_fn(step, g):
            idx = pool.batch(self.batch, g)
            texts = pool.texts(idx, g)
            x = normalise(random_resized_crop(to_float(pool.frames[idx]), 64, (0.6, 1.0), g), (0.5,) * 3, (0.5,) * 3)
            img = F.normalize(vision(pixel_values=x).pooler_output, dim=-1)
            txt = F.normalize(text(input_ids=ids(texts)).pooler_output, dim=-1)
            return sigmoid_loss(img, txt, bias["t"].exp(), bias["b"], same_text(texts)), {}

        log = tr.run(loss_fn)
        trained = tr.final("vision")
        headless = SiglipVisionModel(SiglipVisionConfig(**VISION, vision_use_head=False))
        state = {k: v for k, v in trained.state_dict().items() if not k.startswith("head.")}
        missing, unexpected = headless.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise RuntimeError(f"siglip export: missing {missing}, unexpected {unexpected}")
        headless.save_pretrained(str(Path(out)), safe_serialization=True)
        return {"steps": self.steps, "final_loss": log[-1]["loss"], "seconds": round(tr.seconds, 1), "log": log}


RECIPES.register(SiglipRecipe(name="siglip-small"))
