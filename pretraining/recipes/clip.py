"""clip-small: image-text contrastive pretraining (InfoNCE, as CLIP) on (frame, caption) pairs.

Image tower: open_clip's VisionTransformer (the class ``encoders/clip.py`` loads), 64 px, patch 8.  Text tower:
transformers' ``CLIPTextModel`` with CLIP's BPE (the class SD 1.5's text encoder is), pooled at the first
<eos> as CLIP does, then linear projections to the joint space and a learned temperature.
Captions repeat across frames (every frame of a task shares its name and caption), so frames with the same
text are all positives of each other (targets spread evenly over them) rather than false negatives.
Shipped: ``open_clip_config.json`` + ``open_clip_model.safetensors`` (the image tower, open_clip's key names,
read by the ``clip`` encoder) and ``text_encoder/`` + ``tokenizer/`` (Hugging Face layout, read by
``sd15-small`` as its frozen text encoder).
Probe (results/probe/train-300): the shipped weights 0.403 vs their twins' 0.392 (9/12 tasks).  The shipped weights
drew the text projection's init from the unseeded global generator (now seeded, so a rerun on one machine gives
the same tensors); retrained, seeded, on an AVX2 AMD EPYC this recipe probes 0.373 vs the same twins' 0.392, over
them on 8 of 12 tasks (reacher 0.078 vs 0.397), and 0.386 (9/12) with the projection drawn from seed + 1: by task
count it beats random, by the mean it is inside the noise.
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

VISION = dict(image_size=64, patch_size=8, width=128, layers=4, head_width=32, mlp_ratio=4.0)
TEXT = dict(hidden=64, layers=4, heads=4)
EMBED_DIM = 64
TRAIN_TOKENS = 40  # the longest corpus caption is 38 tokens with bos and eos
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def build_towers(seed: int):
    """The image tower, the text tower and the text projection, all drawn from ``seed``."""
    from open_clip.model import CLIPVisionCfg, _build_vision_tower

    from encoders.text import tiny_text_config
    from transformers import CLIPTextModel

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        visual = _build_vision_tower(EMBED_DIM, CLIPVisionCfg(**VISION))
        text = CLIPTextModel(tiny_text_config(**TEXT))
        text_proj = nn.Linear(TEXT["hidden"], EMBED_DIM, bias=False)
    return visual, text, text_proj


class TextIds:
    """Caption -> (77,) ids, memoised (captions repeat)."""

    def __init__(self):
        from encoders.text import ClipTextEncoder, OpenClipBPE

        self._tok = ClipTextEncoder.__new__(ClipTextEncoder)  # only its tokenizer methods are used
        self._tok.bpe, self._tok.max_length = OpenClipBPE(), 77
        self._memo: dict[str, torch.Tensor] = {}

    def __call__(self, texts: list[str]) -> torch.Tensor:
        from encoders.text import ClipTextEncoder

        for t in texts:
            if t not in self._memo:
                self._memo[t] = ClipTextEncoder.token_ids(self._tok, t)
        return torch.stack([self._memo[t] for t in texts])


def contrastive_loss(img: torch.Tensor, txt: torch.Tensor, scale: torch.Tensor, same: torch.Tensor) -> torch.Tensor:
    """Symmetric InfoNCE; ``same[i, j]`` marks pairs with identical text (all positives)."""
    logits = scale * img @ txt.t()
    target = same.float() / same.float().sum(1, keepdim=True)
    return 0.5 * (-(target * logits.log_softmax(1)).sum(1).mean() - (target * logits.log_softmax(0).t()).sum(1).mean())


def same_text(texts: list[str]) -> torch.Tensor:
    ids = {t: i for i, t in enumerate(dict.fromkeys(texts))}
    k = torch.tensor([ids[t] for t in texts])
    return k[:, None] == k[None, :]


@dataclass(frozen=True)
class ClipRecipe(RecipeConfig):
    steps: int = 600
    batch: int = 64
    lr: float = 1e-3
    description: ClassVar[str] = ("clip-small: CLIP-style image-text contrastive model (open_clip ViT 64 px / "
                                  "patch 8, width 128, 4 layers; CLIP text transformer width 64, 4 layers) trained "
                                  "with InfoNCE on corpus (frame, caption) pairs.")

    def run(self, out: Path, pool=None) -> dict:
        from pretraining.data import normalise, random_resized_crop, to_float
        from pretraining.trainer import Trainer

        pool = self.pool(pool)
        visual, text, text_proj = build_towers(self.seed)
        heads = nn.ModuleDict({"text_proj": text_proj})
        heads.logit_scale = nn.Parameter(torch.tensor(math.log(1 / 0.07)))
        ids = TextIds()
        trainer = Trainer(self.name, {"visual": visual, "text": text, "heads": heads}, self.steps, self.lr,
                          self.seed, self.workdir(out), warmup=self.warmup, identity=self.to_dict())

        def loss_fn(step, g):
            idx = pool.batch(self.batch, g)
            texts = pool.texts(idx, g)
            x = normalise(random_resized_crop(to_float(pool.frames[idx]), VISION["image_size"], (0.6, 1.0), g),
                          CLIP_MEAN, CLIP_STD)
            img = F.normalize(visual(x), dim=-1)
            # Causal attention: the pooled <eos> never sees the padding after it, so training on the first
            # TRAIN_TOKENS positions gives the same pooled output at about half the cost (captions are shorter).
            pooled = text(input_ids=ids(texts)[:, :TRAIN_TOKENS]).pooler_output
            txt = F.normalize(heads["text_proj"](pooled), dim=-1)
            scale = heads.logit_scale.exp().clamp(max=100.0)
            loss = contrastive_loss(img, txt, scale, same_text(texts))
            return loss, {"scale": scale.detach()}

        log = trainer.run(loss_fn)
        export(out, trainer.final("visual"), trainer.final("text"))
        return {"steps": self.steps, "final_loss": log[-1]["loss"], "seconds": round(trainer.seconds, 1),
                "log": log}


def export(out: Path, visual: nn.Module, text: nn.Module) -> None:
    from safetensors.torch import save_file

    from bench.io import atomic_path, write_json
    from pretraining.tokenizer import write_tokenizer

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "open_clip_config.json", {
        "model_cfg": {"embed_dim": EMBED_DIM, "vision_cfg": VISION,
                      "text_cfg": {"hf_class": "CLIPTextModel", **TEXT}},
        "preprocess_cfg": {"mean": CLIP_MEAN, "std": CLIP_STD, "size": VISION["image_size"]}})
    state = {f"visual.{k}": v.detach().contiguous() for k, v in visual.state_dict().items()}
    with atomic_path(out / "open_clip_model.safetensors") as tmp:
        save_file(state, str(tmp))
    save_text_encoder(text, out / "text_encoder")
    write_tokenizer(out / "tokenizer")


def save_text_encoder(text: nn.Module, folder: Path) -> None:
    """fp16 on disk (half the bytes; loaders compute in fp32): 3.2M of its 3.4M parameters are CLIP's 49,408-row
    token table, most rows never seen in the corpus."""
    import copy

    copy.deepcopy(text).half().save_pretrained(str(folder), safe_serialization=True)


RECIPES.register(ClipRecipe(name="clip-small"))
