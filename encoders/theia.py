"""Theia (Shang et al., CoRL 2024): a DeiT backbone distilled from several vision foundation models.

The ``theia`` package (github.com/bdaiinstitute/theia) cannot be installed here: it is not on PyPI (the
PyPI project named ``theia`` is an unrelated log aggregator), its git install pins tensorflow==2.15.1 and a
git fork of webdataset, and its Hugging Face checkpoints load through ``trust_remote_code``.  None of that
is needed for features: for robot learning Theia is its *backbone*, a transformers ``ViTModel`` built from
the DeiT config (``facebook/deit-base-patch16-224``: 768 wide, 12 layers, 12 heads, patch 16, 224 px),
pooler removed; the distillation translators are unused.  So it is built here from transformers alone.

Features: ``last_hidden_state`` without CLS, (B, 768, 14, 14); preprocessing = the DeiT processor (bicubic
resize of the short side to 256, centre crop 224, ImageNet mean/std).  Weights: the checkpoint's
``model.safetensors`` (default hub id theaiinstitute/theia-base-patch16-224-cdiv); tensors under
``backbone.model.`` are the ViT (``RobotVisionFM.backbone`` = ``DeiT``, whose ``.model`` is the ViTModel),
``translator.*`` are dropped.  That key layout is read from Theia's source, not from a downloaded file:
a checkpoint that does not match fails with the missing/unexpected keys named.  The ViT's shapes are read
from the tensors (``arch_from_state``), so the small distilled checkpoint of ``bench pretrain theia-small``
(``weights/theia-small``, same key layout, card-checked) loads through this same path.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch

from bench.registry import ENCODERS
from encoders._common import (TINY_INPUT, IMAGENET_MEAN, IMAGENET_STD, load_state_dict_file, load_strict, pixels, locate_file, report_from,
                              tokens_to_map)
from encoders.base import Encoder, EncoderConfig

DEFAULT_HUB_ID = "theaiinstitute/theia-base-patch16-224-cdiv"
PREFIX = "backbone.model."
FULL = dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072)
TINY = dict(hidden_size=64, num_hidden_layers=2, num_attention_heads=2, intermediate_size=256, image_size=TINY_INPUT)
WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")


def build_vit(model_size: str, arch: dict | None = None):
    from transformers import ViTConfig, ViTModel

    cfg = ViTConfig(**{"patch_size": 16, "image_size": 224, "qkv_bias": True, "layer_norm_eps": 1e-12,
                       "hidden_act": "gelu", **(arch or (TINY if model_size == "tiny" else FULL))})
    return ViTModel(cfg, add_pooling_layer=False)


def theia_state_dict(path: Path) -> dict[str, torch.Tensor]:
    state = load_state_dict_file(path)
    return {k[len(PREFIX):]: v for k, v in state.items() if k.startswith(PREFIX)}


def arch_from_state(state: dict[str, torch.Tensor]) -> dict:
    """The ViT arch of a backbone state dict from its tensor shapes (heads at DeiT's 64 channels each), so the
    small checkpoint of ``bench pretrain theia-small`` loads as the released Theia-B/16 does (``FULL``, 224 px).
    Layer names of transformers 5 (``layers.N.mlp.fc1``) and 4 (``encoder.layer.N.intermediate.dense``) are read.
    A state without these tensors gets ``FULL``: ``load_strict`` then names what is missing."""
    import re

    layer = {int(m.group(1)) for k in state if (m := re.match(r"(?:encoder\.)?layers?\.(\d+)\.", k))}
    fc1 = [state[k] for k in ("layers.0.mlp.fc1.weight", "encoder.layer.0.intermediate.dense.weight") if k in state]
    need = ("embeddings.cls_token", "embeddings.patch_embeddings.projection.weight", "embeddings.position_embeddings")
    if not layer or not fc1 or not all(k in state for k in need):
        return FULL
    width = int(state["embeddings.cls_token"].shape[-1])
    patch = int(state["embeddings.patch_embeddings.projection.weight"].shape[-1])
    side = int(round((state["embeddings.position_embeddings"].shape[1] - 1) ** 0.5))
    return dict(hidden_size=width, num_hidden_layers=1 + max(layer), num_attention_heads=max(1, width // 64),
                intermediate_size=int(fc1[0].shape[0]), patch_size=patch, image_size=side * patch)


class TheiaEncoder(Encoder):
    def __init__(self, config: "TheiaConfig", model, weights_id: str):
        super().__init__(config)
        self.model = model
        self._weights_id = weights_id

    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        crop = int(self.model.config.image_size)
        return pixels(frames, 256 if crop == 224 else crop, crop, IMAGENET_MEAN, IMAGENET_STD)

    def features(self, prepared: torch.Tensor, context=None) -> torch.Tensor:
        p = next(self.model.parameters())
        return tokens_to_map(self.model(pixel_values=prepared.to(p.device, p.dtype)).last_hidden_state[:, 1:])


@dataclass(frozen=True)
class TheiaConfig(EncoderConfig):
    backbone: ClassVar[str] = "DeiT-B/16"

    def locate(self) -> Path:
        return locate_file(self, DEFAULT_HUB_ID, WEIGHT_FILES)

    def weights_report(self) -> dict:
        return report_from(self, self.locate, f"hub id {DEFAULT_HUB_ID} in the offline HF cache")

    # The build template's hooks (encoders/base.py: validate, seed, pick weights, wrap, freeze).
    def build_tiny(self, seed: int):
        return build_vit("tiny")

    def build_random_full(self, seed: int):
        return build_vit("full")

    def load_full(self):
        path = self.locate()
        state = theia_state_dict(path)
        model = build_vit("full", arch_from_state(state))  # the shapes the checkpoint holds (theia-small too)
        load_strict(model, state, str(path), self.name)
        return model, str(path)

    def wrap(self, model, weights_id: str) -> TheiaEncoder:
        return TheiaEncoder(self, model, weights_id)


ENCODERS.register(TheiaConfig(name="theia"))
