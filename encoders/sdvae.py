"""SD-VAE: Stable Diffusion 1.5's VAE latents alone as the feature map (ORCA's visual-prompt ablation).

``prepare`` = the SD 1.5 encoder's: pixels to [-1, 1], VAE encoder, posterior *mean* x 0.18215 ->
(B, 4, H/8, W/8) (32x32 at 256 px).  ``features`` is the identity on those latents.  Weights: the ``vae/``
folder of the SD 1.5 layout; when this encoder's own setting is empty it uses the sd15 encoder's setting
(``ORCA_WEIGHTS_SD15``), so one download serves both.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch
import torch.nn.functional as F

from bench.registry import ENCODERS
from encoders._common import locate_folder, report_from
from encoders.base import Encoder, EncoderConfig
from encoders.sd15 import DEFAULT_HUB_ID, SD15_SCALING_FACTOR, VAE_FULL_CONFIG, VAE_TINY_CONFIG

EXPECTED = ["vae/config.json"]
WEIGHT_FILES = ("vae/diffusion_pytorch_model.safetensors", "vae/diffusion_pytorch_model.bin")


class SDVAEEncoder(Encoder):
    def __init__(self, config: "SDVAEConfig", vae, weights_id: str):
        super().__init__(config)
        self.vae = vae
        self.scaling_factor = float(getattr(vae.config, "scaling_factor", SD15_SCALING_FACTOR))
        self._weights_id = weights_id

    @torch.no_grad()
    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        p = next(self.vae.parameters())
        x = frames.to(p.device).permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
        size = self.config.image_size
        if size and tuple(x.shape[-2:]) != (size, size):
            x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
        return self.vae.encode(x.to(p.dtype)).latent_dist.mean * self.scaling_factor

    def features(self, prepared: torch.Tensor, context=None) -> torch.Tensor:
        return prepared


@dataclass(frozen=True)
class SDVAEConfig(EncoderConfig):
    #: Resize frames to this side before the VAE (0: keep the rendered size).
    image_size: int = 0
    backbone: ClassVar[str] = "SD-VAE"

    def weights_setting(self) -> str:
        own = super().weights_setting()
        return own or os.environ.get("ORCA_WEIGHTS_SD15", "")

    def locate(self) -> Path:
        return locate_folder(self, DEFAULT_HUB_ID, EXPECTED, [WEIGHT_FILES])

    def weights_report(self) -> dict:
        return report_from(self, self.locate, f"ORCA_WEIGHTS_SD15, then hub id {DEFAULT_HUB_ID}")

    def build_tiny(self, seed: int):
        from diffusers import AutoencoderKL

        return AutoencoderKL(**VAE_TINY_CONFIG)

    def build_random_full(self, seed: int):
        from diffusers import AutoencoderKL

        return AutoencoderKL(**VAE_FULL_CONFIG)

    def load_full(self):
        from diffusers import AutoencoderKL

        folder = self.locate()
        return AutoencoderKL.from_pretrained(str(folder), subfolder="vae", low_cpu_mem_usage=False), str(folder)

    def wrap(self, vae, weights_id: str) -> SDVAEEncoder:
        return SDVAEEncoder(self, vae, weights_id)


ENCODERS.register(SDVAEConfig(name="sd-vae"))
