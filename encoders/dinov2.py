"""DINOv2 (transformers ``Dinov2Model``): dense patch features, ORCA's visual-prompt encoder (base).

Features: the final layer-normed ``last_hidden_state`` without the CLS token, as a (B, C, 16, 16) map at
224 px (patch 14).  Preprocessing follows the Hugging Face processor of facebook/dinov2-*: bicubic resize of
the short side to 256, centre crop 224, ImageNet mean/std.  Position embeddings are trained at 518 px
(37x37) and interpolated by the model to the 16x16 grid.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch

from bench.errors import UserError
from bench.registry import ENCODERS
from encoders._common import TINY_INPUT, IMAGENET_MEAN, IMAGENET_STD, locate_folder, pixels, report_from, tokens_to_map
from encoders.base import Encoder, EncoderConfig

#: facebook/dinov2-{small,base,large} config.json (image_size 518: the 37x37 position grid of pretraining).
FULL = {
    "small": dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6),
    "base": dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12),
    "large": dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16),
}
COMMON = dict(patch_size=14, image_size=518, mlp_ratio=4, layerscale_value=1.0, layer_norm_eps=1e-6, qkv_bias=True,
              hidden_act="gelu", use_swiglu_ffn=False)
#: environment.md's tiny DINOv2: hidden 64, 2 layers (same class, same patch and position grid).
TINY = dict(hidden_size=64, num_hidden_layers=2, num_attention_heads=2)
WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")


def dinov2_config(size: str, model_size: str):
    from transformers import Dinov2Config

    return Dinov2Config(**COMMON, **(TINY if model_size == "tiny" else FULL[size]))


class Dinov2Encoder(Encoder):
    def __init__(self, config: "Dinov2EncoderConfig", model, weights_id: str, input_sides: tuple[int, int] = ()):
        super().__init__(config)
        #: (resize, crop) of the input; tiny builds take the tiny profile's frames (56 = 4 patches of 14).
        self.input_sides = tuple(input_sides) or (config.resize, config.crop)
        self.model = model
        self._weights_id = weights_id

    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        resize, crop = self.input_sides
        return pixels(frames, resize, crop, IMAGENET_MEAN, IMAGENET_STD)

    def features(self, prepared: torch.Tensor, context=None) -> torch.Tensor:
        p = next(self.model.parameters())
        hidden = self.model(pixel_values=prepared.to(p.device, p.dtype)).last_hidden_state
        return tokens_to_map(hidden[:, 1:])  # drop CLS (these checkpoints have no register tokens)


@dataclass(frozen=True)
class Dinov2EncoderConfig(EncoderConfig):
    #: small | base | large.
    size: str = "base"
    resize: int = 256
    crop: int = 224
    backbone: ClassVar[str] = "DINOv2"

    def default_id(self) -> str:
        return f"facebook/dinov2-{self.size}"

    def locate(self) -> Path:
        return locate_folder(self, self.default_id(), ["config.json"], [WEIGHT_FILES])

    def weights_report(self) -> dict:
        return report_from(self, self.locate, f"hub id {self.default_id()} in the offline HF cache")

    def validate(self) -> None:
        super().validate()
        if self.size not in FULL:
            raise UserError(f"unknown DINOv2 size {self.size!r}", f"choose one of {', '.join(FULL)}")

    def build_tiny(self, seed: int):
        from transformers import Dinov2Model

        side = TINY_INPUT - TINY_INPUT % 14  # the tiny profile's frames: 56 = 4 patches of 14
        return Dinov2Model(dinov2_config(self.size, "tiny")), (side, side)

    def build_random_full(self, seed: int):
        from transformers import Dinov2Model

        return Dinov2Model(dinov2_config(self.size, "full")), ()

    def load_full(self):
        from transformers import Dinov2Model

        folder = self.locate()
        return (Dinov2Model.from_pretrained(str(folder)), ()), str(folder)

    def wrap(self, parts, weights_id: str) -> Dinov2Encoder:
        model, input_sides = parts
        return Dinov2Encoder(self, model, weights_id, input_sides)


for _size in ("small", "base", "large"):
    ENCODERS.register(Dinov2EncoderConfig(name=f"dinov2-{_size}", size=_size))
