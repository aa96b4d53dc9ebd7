"""VC-1 ViT-L/16 (Majumdar et al.), built with timm to match ``vc_models.models.vit.vit_large_patch16``.

Architecture (eai-vc ``vc1_vitl.yaml``): timm VisionTransformer, patch 16, 1024 wide, 24 blocks, 16 heads,
MLP ratio 4, qkv bias, LayerNorm eps 1e-6, CLS token, learned position embeddings, 224 px, no head.
VC-1 adds position embeddings to the patches and the CLS token separately; timm adds them after
concatenating: the same sum.  Dense features = eai-vc's ``reshape_embedding``: the final ``norm`` applied
to all tokens, CLS dropped, (B, 1024, 14, 14).  Preprocessing = eai-vc ``vit_transforms``: bicubic resize of
the short side to 256, centre crop 224, ImageNet mean/std.

Weights: the official ``vc1_vitl.pth`` (https://dl.fbaipublicfiles.com/eai-vc/vc1_vitl.pth) holds
``{"model": state_dict, ...}`` with timm key names (``patch_embed.proj.*``, ``cls_token``, ``pos_embed``,
``blocks.N.*``, ``norm.*``) plus MAE's ``decoder*`` and ``mask_token``, which are dropped as eai-vc's
``load_mae_encoder`` does.  Loaded with ``torch.load(weights_only=True)`` (an ``argparse.Namespace`` of
training args is the only non-tensor object allowed).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch

from bench.registry import ENCODERS
from encoders._common import (TINY_INPUT, IMAGENET_MEAN, IMAGENET_STD, load_state_dict_file, load_strict, pixels, report_from,
                              tokens_to_map, unwrap)
from encoders.base import Encoder, EncoderConfig, resolve_weights_file

CHECKPOINT = "vc1_vitl.pth"
FULL = dict(patch_size=16, embed_dim=1024, depth=24, num_heads=16)
TINY = dict(patch_size=16, embed_dim=64, depth=2, num_heads=2)


def build_vit(model_size: str, img_size: int | None = None, arch: dict | None = None):
    from functools import partial

    from timm.models.vision_transformer import VisionTransformer

    arch = arch or (TINY if model_size == "tiny" else FULL)
    img_size = img_size or (TINY_INPUT if model_size == "tiny" else 224)
    return VisionTransformer(img_size=img_size, mlp_ratio=4.0, qkv_bias=True, num_classes=0, global_pool="",
                             class_token=True, norm_layer=partial(torch.nn.LayerNorm, eps=1e-6), **arch)


def arch_from_state(state: dict[str, torch.Tensor]) -> dict:
    """The ViT arch of a checkpoint from its tensor shapes: width from ``pos_embed``, patch from the patch
    projection, depth from the block count, heads at ViT's 64 channels each (ViT-B/L, and VC-1's).  The official
    VC-1 file gives ViT-L/16 at 224 px (``FULL``); smaller checkpoints of the same family load the same way."""
    width = int(state["pos_embed"].shape[-1])
    patch = int(state["patch_embed.proj.weight"].shape[-1])
    depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
    return dict(patch_size=patch, embed_dim=width, depth=depth, num_heads=max(1, width // 64))


def vc1_state_dict(state: dict[str, torch.Tensor], model) -> dict[str, torch.Tensor]:
    """The encoder's tensors of an unwrapped MAE checkpoint, position grid resampled to ``model``'s."""
    state = {k: v for k, v in state.items() if "decoder" not in k and "mask_token" not in k}
    if "pos_embed" in state and state["pos_embed"].shape != model.pos_embed.shape:
        from timm.layers import resample_abs_pos_embed

        side = model.patch_embed.grid_size
        state["pos_embed"] = resample_abs_pos_embed(state["pos_embed"], list(side), num_prefix_tokens=1)
    return state


class VC1Encoder(Encoder):
    def __init__(self, config: "VC1Config", model, weights_id: str):
        super().__init__(config)
        self.model = model
        self._weights_id = weights_id

    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        crop = int(self.model.patch_embed.img_size[0])
        resize = self.config.resize if crop == self.config.crop else crop
        return pixels(frames, resize, crop, IMAGENET_MEAN, IMAGENET_STD)

    def features(self, prepared: torch.Tensor, context=None) -> torch.Tensor:
        p = next(self.model.parameters())
        tokens = self.model.forward_features(prepared.to(p.device, p.dtype))  # final norm applied
        return tokens_to_map(tokens[:, self.model.num_prefix_tokens:])


@dataclass(frozen=True)
class VC1Config(EncoderConfig):
    resize: int = 256
    crop: int = 224
    backbone: ClassVar[str] = "ViT-L/16"

    def locate(self) -> Path:
        return resolve_weights_file(self, CHECKPOINT)

    def weights_report(self) -> dict:
        return report_from(self, self.locate, f"the checkpoint file {CHECKPOINT}")

    def build_tiny(self, seed: int):
        return build_vit("tiny")

    def build_random_full(self, seed: int):
        return build_vit("full", self.crop)

    def load_full(self):
        path = self.locate()
        raw = unwrap(load_state_dict_file(path))
        model = build_vit("full", self.crop, arch_from_state(raw))
        load_strict(model, vc1_state_dict(raw, model), str(path), self.name)
        return model, str(path)

    def wrap(self, model, weights_id: str) -> VC1Encoder:
        return VC1Encoder(self, model, weights_id)


ENCODERS.register(VC1Config(name="vc1"))
