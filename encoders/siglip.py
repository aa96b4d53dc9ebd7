"""SigLIP vision tower (transformers ``SiglipVisionModel``): dense patch features.

The paper does not name the SigLIP variant.  Default: google/siglip-base-patch16-224 (86M, the size of
DINOv2-base it stands in for in the visual-prompt ablation); ``siglip-so400m`` registers
google/siglip-so400m-patch14-224 (the tower of OpenVLA-style VLAs, which the paper's discussion mentions).
Features: ``last_hidden_state`` (after the post layer norm; SigLIP has no CLS token), (B, C, 14, 14) at 224 px
for patch 16.  The attention-pooling head is not built (``vision_use_head=False``): it is unused for dense maps.
Preprocessing as SiglipImageProcessor: bicubic resize to 224x224, mean/std 0.5 (non-square frames: centre crop).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch

from bench.errors import UserError
from bench.registry import ENCODERS
from encoders._common import TINY_INPUT, HALF, locate_folder, pixels, report_from, tokens_to_map
from encoders.base import Encoder, EncoderConfig

#: vision_config of the released checkpoints.
FULL = {
    "google/siglip-base-patch16-224": dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12,
                                           num_attention_heads=12, patch_size=16, image_size=224),
    "google/siglip-so400m-patch14-224": dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27,
                                             num_attention_heads=16, patch_size=14, image_size=224),
}
TINY = dict(hidden_size=64, intermediate_size=256, num_hidden_layers=2, num_attention_heads=2, image_size=TINY_INPUT)
WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")


def random_tower(arch: dict):
    """The vision tower of ``arch`` with random weights, without the attention-pooling head."""
    from transformers import SiglipVisionConfig, SiglipVisionModel

    return SiglipVisionModel(SiglipVisionConfig(**arch, vision_use_head=False))


class SiglipEncoder(Encoder):
    def __init__(self, config: "SiglipConfig", model, weights_id: str):
        super().__init__(config)
        self.model = model
        self._weights_id = weights_id

    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        size = int(self.model.config.image_size)
        # Square frames: exactly the processor's resize; others are centre-cropped rather than squashed.
        return pixels(frames, size, size, HALF, HALF)

    def features(self, prepared: torch.Tensor, context=None) -> torch.Tensor:
        p = next(self.model.parameters())
        return tokens_to_map(self.model(pixel_values=prepared.to(p.device, p.dtype)).last_hidden_state)


@dataclass(frozen=True)
class SiglipConfig(EncoderConfig):
    #: Which released checkpoint this entry is (its architecture; weights from ``weights`` or that hub id).
    hub_id: str = "google/siglip-base-patch16-224"
    backbone: ClassVar[str] = "SigLIP"

    def locate(self) -> Path:
        return locate_folder(self, self.hub_id, ["config.json"], [WEIGHT_FILES])

    def weights_report(self) -> dict:
        return report_from(self, self.locate, f"hub id {self.hub_id} in the offline HF cache")

    def validate(self) -> None:
        super().validate()
        if self.hub_id not in FULL:
            raise UserError(f"unknown SigLIP checkpoint {self.hub_id!r}", f"choose one of {', '.join(FULL)}")

    def build_tiny(self, seed: int):
        return random_tower({**FULL[self.hub_id], **TINY})

    def build_random_full(self, seed: int):
        return random_tower(FULL[self.hub_id])

    def load_full(self):
        from transformers import SiglipVisionModel

        folder = self.locate()
        # The checkpoint may be the two-tower SiglipModel: SiglipVisionModel reads its vision_config.
        return SiglipVisionModel.from_pretrained(str(folder), vision_use_head=False), str(folder)

    def wrap(self, model, weights_id: str) -> SiglipEncoder:
        return SiglipEncoder(self, model, weights_id)


ENCODERS.register(SiglipConfig(name="siglip"))
ENCODERS.register(SiglipConfig(name="siglip-so400m", hub_id="google/siglip-so400m-patch14-224"))
