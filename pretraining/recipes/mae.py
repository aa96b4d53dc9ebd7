"""vc1-small: masked autoencoding (MAE, 75% of patches masked, per-patch normalised pixel targets) as VC-1 was
trained, on corpus frames.

Encoder: timm ``VisionTransformer`` (the class ``encoders/vc1.py`` builds), 64 px, patch 8, width 128, 4 blocks,
2 heads of 64 (VC-1's head width).  Decoder: 2 timm blocks of width 64 over visible tokens + mask tokens, a
linear head to 8x8x3 pixels; the loss is the MSE on masked patches only.  Shipped as VC-1 ships: a ``.pth``
holding ``{"model": state_dict}`` with timm key names plus MAE's ``decoder*`` and ``mask_token`` (which the
``vc1`` loader drops, as eai-vc does), read with ``torch.load(weights_only=True)``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch
from torch import nn

from bench.registry import RECIPES
from pretraining.recipes._base import RecipeConfig

ENCODER = dict(img_size=64, patch_size=8, embed_dim=128, depth=4, num_heads=2)
DECODER_WIDTH, DECODER_DEPTH = 64, 2
MASK_RATIO = 0.75
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
FILE = "vc1_small.pth"


def build_encoder():
    from functools import partial

    from timm.models.vision_transformer import VisionTransformer

    return VisionTransformer(mlp_ratio=4.0, qkv_bias=True, num_classes=0, global_pool="", class_token=True,
                             norm_layer=partial(nn.LayerNorm, eps=1e-6), **ENCODER)


class MAEDecoder(nn.Module):
    def __init__(self, n_patches: int, width_in: int, patch: int):
        super().__init__()
        from timm.models.vision_transformer import Block

        self.decoder_embed = nn.Linear(width_in, DECODER_WIDTH)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, DECODER_WIDTH))
        self.decoder_pos_embed = nn.Parameter(torch.randn(1, n_patches + 1, DECODER_WIDTH) * 0.02)
        self.decoder_blocks = nn.ModuleList([Block(DECODER_WIDTH, 2, 4.0, qkv_bias=True) for _ in range(DECODER_DEPTH)])
        self.decoder_norm = nn.LayerNorm(DECODER_WIDTH)
        self.decoder_pred = nn.Linear(DECODER_WIDTH, patch * patch * 3)


def patchify(x: torch.Tensor, p: int) -> torch.Tensor:
    b, c, h, w = x.shape
    x = x.reshape(b, c, h // p, p, w // p, p).permute(0, 2, 4, 3, 5, 1)
    return x.reshape(b, (h // p) * (w // p), p * p * c)


def mae_loss(enc, dec: MAEDecoder, x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    b = x.shape[0]
    tokens = enc.patch_embed(x) + enc.pos_embed[:, 1:]
    n = tokens.shape[1]
    keep = int(round(n * (1 - MASK_RATIO)))
    order = torch.rand(b, n, generator=g).argsort(1)
    restore = order.argsort(1)
    vis = torch.gather(tokens, 1, order[:, :keep, None].expand(-1, -1, tokens.shape[-1]))
    cls = (enc.cls_token + enc.pos_embed[:, :1]).expand(b, -1, -1)
    h = torch.cat([cls, vis], 1)
    for blk in enc.blocks:
        h = blk(h)
    h = dec.decoder_embed(enc.norm(h))
    full = torch.cat([h[:, 1:], dec.mask_token.expand(b, n - keep, -1)], 1)
    full = torch.gather(full, 1, restore[:, :, None].expand(-1, -1, full.shape[-1]))
    y = torch.cat([h[:, :1], full], 1) + dec.decoder_pos_embed
    for blk in dec.decoder_blocks:
        y = blk(y)
    pred = dec.decoder_pred(dec.decoder_norm(y))[:, 1:]
    target = patchify(x, enc.patch_embed.patch_size[0])
    target = (target - target.mean(-1, keepdim=True)) / (target.var(-1, keepdim=True) + 1e-6).sqrt()
    masked = torch.ones(b, n)
    masked[:, :keep] = 0
    masked = torch.gather(masked, 1, restore)
    return (((pred - target) ** 2).mean(-1) * masked).sum() / masked.sum()


@dataclass(frozen=True)
class MAERecipe(RecipeConfig):
    steps: int = 600
    batch: int = 64
    lr: float = 1.5e-3
    description: ClassVar[str] = ("vc1-small: VC-1-style MAE (75% masking, normalised pixel targets) on corpus "
                                  "frames; timm ViT 64 px / patch 8, width 128, 4 blocks.")

    def run(self, out: Path, pool=None) -> dict:
        from pretraining.data import normalise, random_resized_crop, to_float
        from pretraining.trainer import Trainer

        pool = self.pool(pool)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            enc = build_encoder()
            dec = MAEDecoder(enc.patch_embed.num_patches, ENCODER["embed_dim"], ENCODER["patch_size"])
        tr = Trainer(self.name, {"encoder": enc, "decoder": dec}, self.steps, self.lr, self.seed, self.workdir(out),
                     warmup=self.warmup, identity=self.to_dict())

        def loss_fn(step, g):
            x = to_float(pool.frames[pool.batch(self.batch, g)])
            x = normalise(random_resized_crop(x, ENCODER["img_size"], (0.5, 1.0), g), IMAGENET_MEAN, IMAGENET_STD)
            return mae_loss(enc, dec, x, g), {}

        log = tr.run(loss_fn)
        export(out, tr.final("encoder"), tr.final("decoder"))
        return {"steps": self.steps, "final_loss": log[-1]["loss"], "seconds": round(tr.seconds, 1), "log": log}


def export(out: Path, enc, dec) -> None:
    from bench.io import atomic_path

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().clone() for k, v in enc.state_dict().items()}
    state.update({k: v.detach().clone() for k, v in dec.state_dict().items()})
    with atomic_path(out / FILE) as tmp:
        torch.save({"model": state}, tmp)


RECIPES.register(MAERecipe(name="vc1-small"))
