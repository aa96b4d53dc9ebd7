"""Stable Diffusion 1.5 as a frozen visual encoder (SCR's features; ORCA's backbone).

Layer names and what they read (forward hooks on the *unmodified* diffusers U-Net; no fork):

    down_i  = output hidden state of ``unet.down_blocks[i]``, i.e. after its downsampler (i = 0..3;
              ``down_blocks[3]`` has no downsampler)
    mid     = output of ``unet.mid_block``
    up_i    = output of ``unet.up_blocks[i]``, after its upsampler (i = 0..3)

At 256 px (latent 32x32) with SD 1.5's channels (320, 640, 1280, 1280):

    down_0 320 x 16x16 | down_1 640 x 8x8 | down_2 1280 x 4x4 | down_3 1280 x 4x4 | mid 1280 x 4x4
    up_0 1280 x 8x8 | up_1 1280 x 16x16 | up_2 640 x 32x32 | up_3 320 x 32x32

SCR's "d+m" = down_1, down_2, down_3, mid, each resized bilinearly to the largest map (8x8) and
concatenated: 640 + 3 * 1280 = 4480 channels.  The forward stops right after the last requested block
(a private exception raised from its hook), so the up blocks never run unless a layer asks for them.

Noise: z_t = sqrt(abar_t) z + sqrt(1 - abar_t) eps with SD 1.5's DDPM schedule (scaled_linear
0.00085..0.012, 1000 steps).  SCR samples eps per image even at t = 0 (sqrt(1 - abar_0) = 0.029), which
makes its features random.  Here eps is deterministic (``noise``):

* "shared" (the config's default; the tiny profile's): one eps (4, h, w) drawn from a CPU generator seeded
  with ``noise_seed``, the same for every frame.  Features are then a pure, continuous function of the
  latents: the same frame gives the same features in any batch, on any device, so they can be cached and
  compared bit for bit.  It departs from SCR only in that frames share one noise draw instead of
  independent ones.
* "per-frame" (the paper profile's, through ``profile.encoder_defaults``): eps seeded by (``noise_seed``,
  the latent's bytes): independent per frame as in SCR, but a latent that differs in its last bit (e.g. the
  VAE run at another batch size or precision) gets unrelated noise.
* "none": eps = 0.

VAE latents are the *mean* of the posterior (deterministic; SCR's ``latent_dist.sample()`` adds the
VAE's own small std on top of eps), times ``scaling_factor`` (0.18215).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import nn

from bench.errors import UserError
from bench.registry import ENCODERS
from encoders._common import config_digest, locate_folder, report_from, seeded_noise
from encoders.base import Encoder, EncoderConfig, seeded
from encoders.tracing import TraceCache, TraceGate

DEFAULT_HUB_ID = "runwayml/stable-diffusion-v1-5"

#: Files a full build reads (Hugging Face layout); weight files may be .safetensors or .bin.
EXPECTED_FILES = [
    "vae/config.json", "unet/config.json", "text_encoder/config.json",
    "tokenizer/vocab.json", "tokenizer/merges.txt",
]
WEIGHT_FILES = [
    ("vae/diffusion_pytorch_model.safetensors", "vae/diffusion_pytorch_model.bin"),
    ("unet/diffusion_pytorch_model.safetensors", "unet/diffusion_pytorch_model.bin"),
    ("text_encoder/model.safetensors", "text_encoder/pytorch_model.bin"),
]

SD15_SCALING_FACTOR = 0.18215
SCHEDULE = dict(num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear")

#: runwayml/stable-diffusion-v1-5 unet/config.json and vae/config.json, as dicts (for random full builds).
UNET_FULL_CONFIG = dict(
    sample_size=64, in_channels=4, out_channels=4, layers_per_block=2,
    block_out_channels=(320, 640, 1280, 1280),
    down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"),
    up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
    cross_attention_dim=768, attention_head_dim=8, norm_num_groups=32, flip_sin_to_cos=True, freq_shift=0,
    downsample_padding=1, mid_block_scale_factor=1, act_fn="silu", norm_eps=1e-5,
)
VAE_FULL_CONFIG = dict(
    in_channels=3, out_channels=3, latent_channels=4, layers_per_block=2, sample_size=512,
    block_out_channels=(128, 256, 512, 512),
    down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
    act_fn="silu", norm_num_groups=32, scaling_factor=SD15_SCALING_FACTOR,
)
#: Tiny: the same classes and block types, small widths (environment.md), seeded random weights.
# norm_num_groups 8: at 64 px the deepest maps are 1x1, and 32 groups over 64 channels normalise two numbers
# each (close to a sign function), which stopped learnable conditions from training through the U-Net.
UNET_TINY_CONFIG = {**UNET_FULL_CONFIG, "sample_size": 8, "layers_per_block": 1,
                    "block_out_channels": (32, 64, 64, 64), "cross_attention_dim": 64, "norm_num_groups": 8}
# The VAE runs at full frame resolution and dominated tiny runs (15 ms/frame at 32..64 channels on one
# core); 8..16 channels take 1.4 ms.  Same class and depth as SD's VAE, narrower.
VAE_TINY_CONFIG = {**VAE_FULL_CONFIG, "sample_size": 64, "layers_per_block": 1,
                   "block_out_channels": (8, 16, 16, 16), "norm_num_groups": 8}
TINY_TEXT_HIDDEN = 64

LAYER_NAMES = ("down_0", "down_1", "down_2", "down_3", "mid", "up_0", "up_1", "up_2", "up_3")
_ORDER = {n: i for i, n in enumerate(LAYER_NAMES)}


class _StopForward(Exception):
    """Raised from the last needed block's hook so the rest of the U-Net never runs."""


def unet_module(unet, layer: str):
    """The diffusers sub-module whose output is ``layer`` (see the module docstring)."""
    if layer == "mid":
        return unet.mid_block
    kind, _, idx = layer.partition("_")
    return (unet.down_blocks if kind == "down" else unet.up_blocks)[int(idx)]


def capture_blocks(unet, layers: tuple, run, stop_early: bool = True) -> dict[str, torch.Tensor]:
    """{layer: output} of the unmodified U-Net's blocks, read by forward hooks while ``run()`` calls it; with
    ``stop_early`` the forward stops after the last requested block (the rest never runs)."""
    last = max(layers, key=_ORDER.__getitem__)
    captured: dict[str, torch.Tensor] = {}

    def make_hook(name):
        def hook(module, args, output):
            captured[name] = output[0] if isinstance(output, tuple) else output
            if stop_early and name == last:
                raise _StopForward

        return hook

    handles = [unet_module(unet, n).register_forward_hook(make_hook(n)) for n in layers]
    try:
        run()
    except _StopForward:
        pass
    finally:
        for h in handles:
            h.remove()
    missing = [n for n in layers if n not in captured]
    if missing:  # only possible if diffusers changes its forward
        raise RuntimeError(f"U-Net hooks did not fire for {missing}")
    return {n: captured[n] for n in layers}


def merge_block_maps(maps: dict[str, torch.Tensor]) -> torch.Tensor:
    """Block maps resized to the largest one's grid and concatenated along channels."""
    hw = max((m.shape[-2:] for m in maps.values()), key=lambda s: s[0] * s[1])
    out = [m if tuple(m.shape[-2:]) == tuple(hw) else
           F.interpolate(m, size=tuple(hw), mode="bilinear", align_corners=False) for m in maps.values()]
    return torch.cat(out, dim=1)


class _Stage(nn.Module):
    """One of the encoder's methods as a module to trace (the encoder is its submodule, so its weights are
    the trace's parameters)."""

    def __init__(self, encoder: "SD15Encoder", method: str):
        super().__init__()
        self.encoder, self.method = encoder, method

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return getattr(self.encoder, self.method)(*inputs)


class SD15Encoder(Encoder):
    caches_prepared = True  # the VAE: ~1.3 ms a frame on one core, shared by all SD methods

    def __init__(self, config: "SD15Config", vae, unet, text, scheduler, weights_id: str):
        super().__init__(config)
        self.vae = vae
        self.unet = unet
        self.text_encoder = text  # registered as a submodule; ``.text`` is the contract's name for it
        self.scheduler = scheduler
        self.scaling_factor = float(getattr(vae.config, "scaling_factor", SD15_SCALING_FACTOR))
        self._weights_id = weights_id
        self.layers = tuple(config.layers)
        # Buffer so it follows .to(device); float64 schedule cast once to float32, made on the U-Net's device
        # (a model built on the meta device for counting must not hold one CPU tensor).
        device = next(unet.parameters()).device
        self.register_buffer("alphas_cumprod", scheduler.alphas_cumprod.to(device=device, dtype=torch.float32).clone(),
                             persistent=False)
        # Plain containers (not submodules): traced graphs and the stage modules they were traced from.
        self._traces = TraceCache()
        self._stages: dict[str, nn.Module] = {}
        self._trace_vae, self._trace_unet = TraceGate(vae), TraceGate(unet)
        self._attention_modules = [m for m in unet.modules() if hasattr(m, "processor")]
        self._attention_types = self._processor_types()

    @property
    def text(self):
        # ``Encoder.text = None`` is a class attribute, which would shadow a submodule named ``text``.
        return self.text_encoder

    # -- frozen upstream: pixels -> latents ------------------------------------------------------------
    @torch.no_grad()
    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3) -> VAE posterior mean x scaling_factor, (B, 4, H/8, W/8)."""
        if self._trace_vae:
            return self._traces("vae", self._stage("encode_pixels"), frames)
        return self.encode_pixels(frames)

    def encode_pixels(self, frames: torch.Tensor) -> torch.Tensor:
        x = frames.to(self.alphas_cumprod.device).permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
        size = self.config.image_size
        if size and tuple(x.shape[-2:]) != (size, size):
            x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
        x = x.to(next(self.vae.parameters()).dtype)
        # float32 out of a bf16 autocast too: the latents are cached, and noised in float32 (noisy_latents).
        return (self.vae.encode(x).latent_dist.mean * self.scaling_factor).float()

    # -- noise -----------------------------------------------------------------------------------------
    def noise(self, latents: torch.Tensor) -> torch.Tensor:
        """eps for ``latents`` (see the module docstring: shared, per-frame or none)."""
        return seeded_noise(latents, self.config.noise, self.config.noise_seed)

    def noisy_latents(self, latents: torch.Tensor) -> torch.Tensor:
        """z_t in float32 whatever the latents' dtype: in bf16, 1 - abar_0 (8.5e-4) rounds to 0 or 2^-8, which
        removes SCR's noise or doubles its scale (measured: cosine 0.979 to fp32 features instead of 0.9999)."""
        t = int(self.config.timestep)
        latents = latents.float()
        abar = self.alphas_cumprod[t].float()
        return abar.sqrt() * latents + (1.0 - abar).sqrt() * self.noise(latents)

    # -- U-Net block features --------------------------------------------------------------------------
    def block_outputs(self, latents: torch.Tensor, context: torch.Tensor, layers=None) -> dict[str, torch.Tensor]:
        """Runs the unmodified U-Net on the noised latents and returns {layer: (B, C, h, w)}; stops after
        the last requested block."""
        return self._unet_blocks(self.noisy_latents(latents), context, tuple(layers or self.layers))

    def _unet_blocks(self, z_t: torch.Tensor, context: torch.Tensor, layers: tuple, stop_early: bool = True):
        t = torch.full((z_t.shape[0],), int(self.config.timestep), device=z_t.device, dtype=torch.long)
        return capture_blocks(self.unet, layers, lambda: self.unet(z_t, t, encoder_hidden_states=context.to(z_t.dtype),
                                                                    return_dict=False), stop_early)

    def features(self, prepared: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        if context is None:
            raise UserError(
                f"encoder {self.config.name!r} needs a condition's context (B, 77, {self.text.hidden_size})",
                "give the method a condition, e.g. condition=null (SCR)",
            )
        if context.shape[0] == 1 and prepared.shape[0] > 1:
            context = context.expand(prepared.shape[0], -1, -1)
        if self._trace_unet and self._default_attention():
            z_t = self.noisy_latents(prepared)  # eagerly: per-frame noise is seeded from the latents' bytes
            return self._traces("unet", self._stage("noised_block_features"), z_t, context.to(z_t.dtype))
        return merge_block_maps(self.block_outputs(prepared, context))

    def noised_block_features(self, z_t: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """``features`` from already noised latents, running the whole U-Net (a trace cannot stop early;
        freezing it drops the ops after the last hooked block)."""
        return merge_block_maps(self._unet_blocks(z_t, context, self.layers, stop_early=False))

    def _stage(self, method: str) -> nn.Module:
        if method not in self._stages:
            self._stages[method] = _Stage(self, method)
        return self._stages[method]

    def _default_attention(self) -> bool:
        """False while other attention processors are installed (bench attention records maps in Python,
        which a trace would skip)."""
        return self._processor_types() == self._attention_types

    def _processor_types(self) -> tuple[type, ...]:
        return tuple(type(m.processor) for m in self._attention_modules)

    def feature_channels(self) -> int:
        ch = list(self.unet.config.block_out_channels)
        rev = ch[::-1]
        per = {**{f"down_{i}": c for i, c in enumerate(ch)}, "mid": ch[-1],
               **{f"up_{i}": c for i, c in enumerate(rev)}}
        return sum(per[n] for n in self.layers)


def build_sd15_modules(model_size: str, folder: Path | None = None):
    """(vae, unet): from a weights folder (full), or random weights from torch's RNG (seeded by the build
    template) from the tiny configs (tiny) or the full configs (full with ``folder=None``: counting and timing)."""
    from diffusers import AutoencoderKL, UNet2DConditionModel

    if model_size == "tiny" or folder is None:
        vae_cfg, unet_cfg = (VAE_TINY_CONFIG, UNET_TINY_CONFIG) if model_size == "tiny" else (VAE_FULL_CONFIG, UNET_FULL_CONFIG)
        return AutoencoderKL(**vae_cfg), UNet2DConditionModel(**unet_cfg)
    # low_cpu_mem_usage=False: what diffusers falls back to without `accelerate`, said explicitly so it does
    # not print that notice on every load.
    vae = AutoencoderKL.from_pretrained(str(folder), subfolder="vae", low_cpu_mem_usage=False)
    unet = UNet2DConditionModel.from_pretrained(str(folder), subfolder="unet", low_cpu_mem_usage=False)
    return vae, unet


def locate_sd15(config: EncoderConfig) -> Path:
    """The SD 1.5 folder with every file a full build reads, else a UserError naming the missing ones."""
    return locate_folder(config, DEFAULT_HUB_ID, EXPECTED_FILES, WEIGHT_FILES)


def sd15_schedule():
    from diffusers import DDPMScheduler

    return DDPMScheduler(**SCHEDULE)


@dataclass(frozen=True)
class SD15Config(EncoderConfig):
    #: U-Net blocks to read (see module docstring); SCR and ORCA: d+m.
    layers: tuple = ("down_1", "down_2", "down_3", "mid")
    #: Diffusion timestep the latents are noised to (paper: 0).
    timestep: int = 0
    #: "shared": one eps seeded by noise_seed for every frame; "per-frame": seeded by (noise_seed, latent bytes);
    #: "none": eps = 0 (module docstring).
    noise: Literal["shared", "per-frame", "none"] = "shared"
    noise_seed: int = 0
    #: Resize frames to this side before the VAE (0: keep the rendered size; CortexBench renders 256).
    image_size: int = 0
    backbone: ClassVar[str] = "SD 1.5"
    takes_context: ClassVar[bool] = True
    unet_cross_attention: ClassVar[bool] = True
    #: What ``prepare`` (the VAE) reads of this config: its latents are cached per frame under these only,
    #: so timestep / layer / noise ablations share them (bench.data.prepare_key).
    prepare_fields: ClassVar[tuple] = ("weights", "image_size")

    def __post_init__(self):
        layers = self.layers.split(",") if isinstance(self.layers, str) else self.layers  # --set gives str or list
        object.__setattr__(self, "layers", tuple(str(l).strip() for l in layers))
        bad = [l for l in self.layers if l not in _ORDER]
        if bad or not self.layers:
            raise UserError(f"unknown SD 1.5 layer(s) {bad or '(none)'} for encoder {self.name!r}",
                            f"choose from {', '.join(LAYER_NAMES)}")
        if not 0 <= int(self.timestep) < SCHEDULE["num_train_timesteps"]:
            raise UserError(f"timestep {self.timestep} out of range", "use 0..999")
        if self.noise not in ("shared", "per-frame", "none"):
            raise UserError(f"unknown noise mode {self.noise!r}", "use 'shared', 'per-frame' or 'none'")

    def weights_report(self) -> dict:
        return report_from(self, lambda: locate_sd15(self), f"hub id {DEFAULT_HUB_ID} in the offline HF cache")

    # The text tower is drawn from ``seed`` afresh, not after the U-Net: the weights every record was made with.
    def build_tiny(self, seed: int):
        from encoders.text import build_text_encoder

        vae, unet = build_sd15_modules("tiny")
        return vae, unet, build_text_encoder(None, seed, hidden=UNET_TINY_CONFIG["cross_attention_dim"])

    def build_random_full(self, seed: int):
        from transformers import CLIPTextModel

        from encoders.text import ClipTextEncoder, OpenClipBPE, tiny_text_config

        vae, unet = build_sd15_modules("full")
        with seeded(seed):  # CLIP ViT-L/14's text config: 768 wide, 12 layers, 12 heads, MLP 3072
            text = ClipTextEncoder(CLIPTextModel(tiny_text_config(hidden=768, layers=12, heads=12)), OpenClipBPE())
        return vae, unet, text

    def load_full(self):
        from encoders.text import build_text_encoder

        folder = locate_sd15(self)
        vae, unet = build_sd15_modules("full", folder=folder)
        return (vae, unet, build_text_encoder(folder)), f"{folder}:{config_digest(unet)}"

    def wrap(self, parts, weights_id: str) -> SD15Encoder:
        return SD15Encoder(self, *parts, sd15_schedule(), weights_id)


ENCODERS.register(SD15Config(name="sd15"))
