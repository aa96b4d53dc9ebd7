"""Stable Video Diffusion (SVD) as a frozen visual encoder: the paper's "Video Diffusion" row of Table A.

The unmodified diffusers ``UNetSpatioTemporalConditionModel`` with forward hooks on its blocks, read as SD 1.5
is (``encoders/sd15.py``): the paper uses "the same layer selection strategy from ours and SCR as SVD is also
based on the same U-Net architecture", so the default layers are d+m (down_1, down_2, down_3, mid), resized to
the largest map and concatenated (640 + 3 x 1280 = 4480 channels, 8x8 at 256 px, like SD 1.5).

How a frame enters (choices, since the paper gives none beyond the layers):

* Frames: each frame is a one-frame video (``num_frames`` 1).  The paper fed SVD the 3-frame history as one
  clip; here an encoder maps one frame to features (cached per frame, like every encoder) and the policy
  stacks the 3 frames' features as for every other row.  Temporal attention over one frame is still run.
* Condition: SVD has no text input.  Its released models condition on an image: the CLIP ViT-H/14 image
  embedding of that image as ``encoder_hidden_states`` (B, 1, 1024), and its VAE latent concatenated to the
  noisy latents (8 input channels).  The image here is the frame itself: the model is asked to "animate" the
  frame it sees, which is its own training condition (not a learned or zero embedding).  So the encoder
  takes no context and no condition is paired with it.
* Noise: SVD is an EDM model.  The frame's latent z (VAE mean x 0.18215) is noised to ``sigma`` (default
  0.002, the smallest sigma of SVD's scheduler: the analogue of SCR's t = 0) with one shared seeded eps,
  preconditioned as the pipeline does (``z_in = (z + sigma eps) / sqrt(sigma^2 + 1)``, timestep input
  ``0.25 ln sigma``).  The conditioning latent is the unscaled VAE mode, as in the pipeline; with
  ``noise_aug_strength`` > 0 the conditioning frame gets that much shared seeded pixel noise first.
* Added time ids: (fps - 1, motion_bucket_id, noise_aug_strength) with the pipeline's defaults 7 and 127.

Full size (stabilityai/stable-video-diffusion-img2vid-xt configs, counted on the meta device):
U-Net 1524.62M (down + mid blocks 664.76M, up blocks 855.16M; what runs up to mid, with the time
embeddings and conv_in, 669.46M), VAE encoder 34.16M (same encoder as SD 1.5's; the temporal
decoder is loaded but never run), CLIP ViT-H/14 image encoder with projection 632.08M.  What runs per frame:
VAE encoder + image encoder + U-Net up to mid = 1335.70M (``bench.params.counted_parameters``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch
import torch.nn.functional as F

from bench.errors import UserError
from bench.registry import ENCODERS
from encoders._common import CLIP_MEAN, CLIP_STD, TINY_INPUT, config_digest, locate_folder, report_from
from encoders.base import Encoder, EncoderConfig

DEFAULT_HUB_ID = "stabilityai/stable-video-diffusion-img2vid-xt"
EXPECTED_FILES = ["unet/config.json", "vae/config.json", "image_encoder/config.json"]
WEIGHT_FILES = [
    ("unet/diffusion_pytorch_model.safetensors", "unet/diffusion_pytorch_model.fp16.safetensors",
     "unet/diffusion_pytorch_model.bin"),
    ("vae/diffusion_pytorch_model.safetensors", "vae/diffusion_pytorch_model.fp16.safetensors",
     "vae/diffusion_pytorch_model.bin"),
    ("image_encoder/model.safetensors", "image_encoder/model.fp16.safetensors", "image_encoder/pytorch_model.bin"),
]
SCALING_FACTOR = 0.18215
SIGMA_MIN, SIGMA_MAX = 0.002, 700.0  # the scheduler of the released models (EulerDiscrete, EDM sigmas)

#: stabilityai/stable-video-diffusion-img2vid-xt unet/config.json.
UNET_FULL_CONFIG = dict(
    sample_size=96, in_channels=8, out_channels=4, layers_per_block=2,
    block_out_channels=(320, 640, 1280, 1280),
    down_block_types=("CrossAttnDownBlockSpatioTemporal",) * 3 + ("DownBlockSpatioTemporal",),
    up_block_types=("UpBlockSpatioTemporal",) + ("CrossAttnUpBlockSpatioTemporal",) * 3,
    addition_time_embed_dim=256, projection_class_embeddings_input_dim=768, cross_attention_dim=1024,
    num_attention_heads=(5, 10, 20, 20), transformer_layers_per_block=1, num_frames=25,
)
VAE_FULL_CONFIG = dict(in_channels=3, out_channels=3, latent_channels=4, layers_per_block=2, sample_size=768,
                       block_out_channels=(128, 256, 512, 512), down_block_types=("DownEncoderBlock2D",) * 4,
                       scaling_factor=SCALING_FACTOR)
#: image_encoder/config.json: CLIP ViT-H/14 vision tower with its 1024-d projection.
IMAGE_FULL_CONFIG = dict(hidden_size=1280, intermediate_size=5120, num_hidden_layers=32, num_attention_heads=16,
                         patch_size=14, image_size=224, projection_dim=1024, hidden_act="gelu")
# Tiny: the same classes, small widths.  The spatio-temporal blocks hard-code 32 GroupNorm groups, so every
# width is a multiple of 32 (the tiny SD 1.5 U-Net's widths are).
UNET_TINY_CONFIG = {**UNET_FULL_CONFIG, "sample_size": 8, "layers_per_block": 1, "block_out_channels": (32, 64, 64, 64),
                    "addition_time_embed_dim": 32, "projection_class_embeddings_input_dim": 96,
                    "cross_attention_dim": 32, "num_attention_heads": (1, 2, 2, 2), "num_frames": 1}
VAE_TINY_CONFIG = {**VAE_FULL_CONFIG, "sample_size": 64, "layers_per_block": 1, "block_out_channels": (32, 32, 32, 32)}
IMAGE_TINY_CONFIG = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                         patch_size=8, image_size=TINY_INPUT, projection_dim=32, hidden_act="gelu")


def build_svd_modules(model_size: str, folder: Path | None = None):
    """(vae, unet, image_encoder): from a weights folder, or random weights from torch's RNG (seeded by the build
    template) from the tiny or full configs."""
    from diffusers import AutoencoderKLTemporalDecoder, UNetSpatioTemporalConditionModel
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    if folder is None:
        tiny = model_size == "tiny"
        vae = AutoencoderKLTemporalDecoder(**(VAE_TINY_CONFIG if tiny else VAE_FULL_CONFIG))
        unet = UNetSpatioTemporalConditionModel(**(UNET_TINY_CONFIG if tiny else UNET_FULL_CONFIG))
        image = CLIPVisionModelWithProjection(CLIPVisionConfig(**(IMAGE_TINY_CONFIG if tiny else IMAGE_FULL_CONFIG)))
        # AlphaBlender's mix_factor is made by torch.Tensor([...]), which ignores a device context (meta
        # builds for counting): put it where everything else is.
        unet.to(torch.get_default_device())
        return vae, unet, image
    kw = lambda sub, base: variant_kwargs(folder / sub, base)  # noqa: E731
    vae = AutoencoderKLTemporalDecoder.from_pretrained(str(folder), subfolder="vae", torch_dtype=torch.float32,
                                                       **kw("vae", "diffusion_pytorch_model"))
    unet = UNetSpatioTemporalConditionModel.from_pretrained(str(folder), subfolder="unet", torch_dtype=torch.float32,
                                                            **kw("unet", "diffusion_pytorch_model"))
    image = CLIPVisionModelWithProjection.from_pretrained(str(folder), subfolder="image_encoder",
                                                          torch_dtype=torch.float32, **kw("image_encoder", "model"))
    return vae, unet, image


def variant_kwargs(folder: Path, base: str) -> dict:
    """``from_pretrained`` kwargs for a Hugging Face folder that holds only the fp16 variant of ``base``
    (``<base>.fp16.safetensors``, as some published repos do); weights are upcast to float32 on load."""
    plain = any((folder / f"{base}{ext}").exists() for ext in (".safetensors", ".bin", ".safetensors.index.json"))
    return {} if plain else {"variant": "fp16"}


def locate_svd(config: EncoderConfig) -> Path:
    return locate_folder(config, DEFAULT_HUB_ID, EXPECTED_FILES, WEIGHT_FILES)


def shared_noise(shape: tuple[int, ...], seed: int) -> torch.Tensor:
    """One eps for every frame, from a CPU generator (same on any device and in any batch)."""
    return torch.randn(shape, generator=torch.Generator().manual_seed(int(seed)), dtype=torch.float32)


class SVDEncoder(Encoder):
    def __init__(self, config: "SVDConfig", vae, unet, image_encoder, weights_id: str):
        super().__init__(config)
        self.vae, self.unet, self.image_encoder = vae, unet, image_encoder
        self._weights_id = weights_id
        self.layers = tuple(config.layers)
        self.scaling_factor = float(getattr(vae.config, "scaling_factor", SCALING_FACTOR))
        self.clip_size = int(image_encoder.config.image_size)

    def _device(self) -> torch.device:
        return next(self.unet.parameters()).device

    def _vae_pixels(self, x: torch.Tensor) -> torch.Tensor:
        """[0, 1] (B, 3, H, W) -> [-1, 1] at ``image_size`` (0: as rendered)."""
        x = x.to(self._device()).float() * 2.0 - 1.0
        size = self.config.image_size
        if size and tuple(x.shape[-2:]) != (size, size):
            x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
        return x

    def image_embeddings(self, x: torch.Tensor) -> torch.Tensor:
        """[0, 1] frames -> (B, 1, D) CLIP image embeddings, as the SVD pipeline's ``_encode_image``."""
        x = x.to(self._device()).float()
        if tuple(x.shape[-2:]) != (self.clip_size, self.clip_size):
            x = F.interpolate(x, size=(self.clip_size, self.clip_size), mode="bicubic", align_corners=False,
                              antialias=True).clamp(0.0, 1.0)
        mean = torch.tensor(CLIP_MEAN, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(CLIP_STD, device=x.device).view(1, 3, 1, 1)
        return self.image_encoder(pixel_values=(x - mean) / std).image_embeds[:, None]

    def unet_inputs(self, prepared: torch.Tensor) -> dict[str, torch.Tensor]:
        """The U-Net's arguments for frames in [0, 1]: one-frame clips (B, 1, 8, h, w), preconditioned."""
        cfg = self.config
        pix = self._vae_pixels(prepared)
        posterior = self.vae.encode(pix).latent_dist
        z = posterior.mean * self.scaling_factor
        cond = posterior.mode()  # unscaled, as the pipeline's image latents
        if cfg.noise_aug_strength > 0:
            eps_img = shared_noise(tuple(pix.shape[1:]), cfg.noise_seed + 1).to(pix.device)
            cond = self.vae.encode(pix + cfg.noise_aug_strength * eps_img).latent_dist.mode()
        sigma = float(cfg.sigma)
        eps = shared_noise(tuple(z.shape[1:]), cfg.noise_seed).to(z.device)
        z_in = (z + sigma * eps) / math.sqrt(sigma ** 2 + 1.0)
        b = z.shape[0]
        time_ids = torch.tensor([cfg.fps - 1, cfg.motion_bucket_id, cfg.noise_aug_strength],
                                dtype=z.dtype, device=z.device).expand(b, 3)
        return {"sample": torch.cat([z_in, cond], dim=1)[:, None],
                "timestep": torch.full((b,), 0.25 * math.log(sigma), dtype=z.dtype, device=z.device),
                "encoder_hidden_states": self.image_embeddings(prepared), "added_time_ids": time_ids}

    def block_outputs(self, prepared: torch.Tensor, layers=None) -> dict[str, torch.Tensor]:
        """{layer: (B * 1 frame, C, h, w)} for frames in [0, 1]; the forward stops after the last requested
        block (SD 1.5's hooks: ``encoders.sd15.capture_blocks``)."""
        from encoders.sd15 import capture_blocks

        inputs = self.unet_inputs(prepared)
        return capture_blocks(self.unet, tuple(layers or self.layers), lambda: self.unet(**inputs, return_dict=False))

    def features(self, prepared: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        from encoders.sd15 import merge_block_maps

        return merge_block_maps(self.block_outputs(prepared))


@dataclass(frozen=True)
class SVDConfig(EncoderConfig):
    #: U-Net blocks read (names as in encoders/sd15.py); the paper: SCR's and ORCA's d+m.
    layers: tuple = ("down_1", "down_2", "down_3", "mid")
    #: EDM noise level of the latents (module docstring); the released scheduler's smallest is 0.002.
    sigma: float = SIGMA_MIN
    noise_seed: int = 0
    #: Added time ids, the pipeline's defaults (fps is passed as fps - 1, as the pipeline does).
    fps: int = 7
    motion_bucket_id: int = 127
    noise_aug_strength: float = 0.0
    #: Resize frames to this side before the VAE (0: keep the rendered size).
    image_size: int = 0
    backbone: ClassVar[str] = "SVD"
    takes_context: ClassVar[bool] = False

    def __post_init__(self):
        from encoders.sd15 import _ORDER, LAYER_NAMES

        layers = self.layers.split(",") if isinstance(self.layers, str) else self.layers
        object.__setattr__(self, "layers", tuple(str(x).strip() for x in layers))
        bad = [x for x in self.layers if x not in _ORDER]
        if bad or not self.layers:
            raise UserError(f"unknown SVD layer(s) {bad or '(none)'} for encoder {self.name!r}",
                            f"choose from {', '.join(LAYER_NAMES)}")
        if not SIGMA_MIN <= float(self.sigma) <= SIGMA_MAX:
            raise UserError(f"sigma {self.sigma} out of SVD's range", f"use {SIGMA_MIN}..{SIGMA_MAX}")
        if float(self.noise_aug_strength) < 0:
            raise UserError(f"noise_aug_strength {self.noise_aug_strength} is negative", "use 0 or more (pipeline: 0.02)")

    def weights_report(self) -> dict:
        return report_from(self, lambda: locate_svd(self), f"hub id {DEFAULT_HUB_ID} in the offline HF cache")

    def build_tiny(self, seed: int):
        return build_svd_modules("tiny")

    def build_random_full(self, seed: int):
        return build_svd_modules("full")

    def load_full(self):
        folder = locate_svd(self)
        mods = build_svd_modules("full", folder=folder)
        return mods, f"{folder}:{config_digest(mods[1])}"

    def wrap(self, mods, weights_id: str) -> SVDEncoder:
        return SVDEncoder(self, *mods, weights_id)


ENCODERS.register(SVDConfig(name="svd"))
