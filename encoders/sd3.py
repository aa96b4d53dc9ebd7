"""Stable Diffusion 3 (medium) as a frozen visual encoder: the paper's "Diffusion Transformer" row of Table A.

The unmodified diffusers ``SD3Transformer2DModel`` (MM-DiT: joint attention over image and text tokens) with a
forward hook on its blocks.  The paper "use[s] the last layer for MM-DiT": here the image-token hidden states
leaving the last joint transformer block (before ``norm_out`` / ``proj_out``), reshaped to the patch grid:
1536 x 16x16 at 256 px (latent 32x32, patch 2).  ``blocks`` picks other blocks (indices, -1 = last);
several are concatenated along channels (all share the patch grid).

Latents: the 16-channel VAE's posterior mean, ``(mean - shift_factor) * scaling_factor`` (0.0609, 1.5305), as
SD 3's pipeline.  Noise: SD 3 is a rectified-flow model, ``x_t = (1 - s) x_0 + s eps`` with ``s = t / 1000``
and the transformer's timestep input ``t``; the default t = 0 (clean latents, the analogue of SCR's t = 0);
eps is one shared seeded draw, as SD 1.5's "shared" noise, or ("per-frame", the paper profile's) seeded by each
frame's latents, as SD 1.5's.

Text: SD 3 has three text encoders.  A prompt becomes, as in diffusers' ``StableDiffusion3Pipeline``:
CLIP-L and OpenCLIP-bigG penultimate hidden states (77 tokens each, concatenated to 768 + 1280 = 2048 and
zero-padded to 4096), then T5-XXL's 256 tokens (4096), joined along the sequence (333 tokens); and the two
CLIP pooled projections concatenated (2048).  The context a condition hands this encoder packs both into one
tensor: (B, 333 + 1, 4096), the last row holding the pooled vector zero-padded.  Only conditions that encode
a fixed prompt through ``encoder.text`` (null = the empty prompt, which is the SCR-like row of Table A,
text-simple, text-caption) fit; learnable-token conditions (CoOp, ORCA, TADP) are written for SD 1.5's
single CLIP and are refused.  ``t5=False`` drops T5 and gives zeros in its place (diffusers does the same
without ``text_encoder_3``), which saves 4.76B parameters.

Tiny: the same classes (AutoencoderKL, SD3Transformer2DModel, two CLIPTextModelWithProjection, T5EncoderModel)
from small configs with seeded random weights; CLIP's BPE from open_clip tokenizes for all three towers (T5's
sentencepiece model is not shipped by any installed package; the tiny T5 takes CLIP's 49408 ids).

Full size (stabilityai/stable-diffusion-3-medium-diffusers configs, counted on the meta device): transformer
2028.33M, VAE encoder 34.27M (no quant_conv), CLIP-L 123.65M, OpenCLIP-bigG 694.66M, T5-XXL encoder 4762.31M.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import nn

from bench.errors import UserError
from bench.registry import ENCODERS
from encoders._common import config_digest, locate_folder, report_from, seeded_noise
from encoders.base import Encoder, EncoderConfig

DEFAULT_HUB_ID = "stabilityai/stable-diffusion-3-medium-diffusers"
_W = ("{d}/diffusion_pytorch_model.safetensors", "{d}/diffusion_pytorch_model.fp16.safetensors",
      "{d}/diffusion_pytorch_model.bin")
_T = ("{d}/model.safetensors", "{d}/model.fp16.safetensors", "{d}/pytorch_model.bin", "{d}/model.safetensors.index.json",
      "{d}/model.fp16.safetensors.index.json")


def expected_files(t5: bool) -> tuple[list[str], list[tuple[str, ...]]]:
    """(config and tokenizer files, weight-file alternatives) a full build reads."""
    files = ["transformer/config.json", "vae/config.json", "text_encoder/config.json", "text_encoder_2/config.json",
             "tokenizer/vocab.json", "tokenizer/merges.txt", "tokenizer_2/vocab.json", "tokenizer_2/merges.txt"]
    weights = [tuple(w.format(d=d) for w in _W) for d in ("transformer", "vae")]
    weights += [tuple(w.format(d=d) for w in _T) for d in ("text_encoder", "text_encoder_2")]
    if t5:
        files += ["text_encoder_3/config.json", "tokenizer_3/tokenizer_config.json"]
        weights.append(tuple(w.format(d="text_encoder_3") for w in _T))
    return files, weights


#: transformer/config.json of SD 3 medium.
TRANSFORMER_FULL_CONFIG = dict(sample_size=128, patch_size=2, in_channels=16, num_layers=24, attention_head_dim=64,
                               num_attention_heads=24, joint_attention_dim=4096, caption_projection_dim=1536,
                               pooled_projection_dim=2048, out_channels=16, pos_embed_max_size=192)
VAE_FULL_CONFIG = dict(in_channels=3, out_channels=3, latent_channels=16, layers_per_block=2, sample_size=1024,
                       block_out_channels=(128, 256, 512, 512), down_block_types=("DownEncoderBlock2D",) * 4,
                       up_block_types=("UpDecoderBlock2D",) * 4, act_fn="silu", norm_num_groups=32,
                       scaling_factor=1.5305, shift_factor=0.0609, use_quant_conv=False, use_post_quant_conv=False)
#: text_encoder (CLIP-L/14), text_encoder_2 (OpenCLIP bigG/14), text_encoder_3 (T5 v1.1 XXL encoder).
CLIP_L_FULL = dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                   projection_dim=768, hidden_act="quick_gelu")
CLIP_G_FULL = dict(hidden_size=1280, intermediate_size=5120, num_hidden_layers=32, num_attention_heads=20,
                   projection_dim=1280, hidden_act="gelu")
T5_FULL = dict(vocab_size=32128, d_model=4096, d_ff=10240, num_layers=24, num_heads=64, d_kv=64,
               feed_forward_proj="gated-gelu", relative_attention_num_buckets=32)
# Tiny: CLIP-L + CLIP-G widths add up to the joint width (no padding needed), pooled = 2 x 32.
TRANSFORMER_TINY_CONFIG = {**TRANSFORMER_FULL_CONFIG, "sample_size": 8, "num_layers": 2, "attention_head_dim": 16,
                           "num_attention_heads": 2, "joint_attention_dim": 64, "caption_projection_dim": 32,
                           "pooled_projection_dim": 64, "pos_embed_max_size": 16}
VAE_TINY_CONFIG = {**VAE_FULL_CONFIG, "sample_size": 64, "layers_per_block": 1, "block_out_channels": (8, 16, 16, 16),
                   "norm_num_groups": 8}
CLIP_TINY = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, projection_dim=32,
                 hidden_act="quick_gelu")
T5_TINY = dict(vocab_size=49408, d_model=64, d_ff=128, num_layers=2, num_heads=2, d_kv=32,
               feed_forward_proj="gated-gelu", relative_attention_num_buckets=8)
CLIP_LENGTH = 77


def _clip_config(kw: dict):
    from transformers import CLIPTextConfig

    from encoders.text import BOS_ID, EOS_ID, VOCAB_SIZE

    return CLIPTextConfig(vocab_size=VOCAB_SIZE, max_position_embeddings=CLIP_LENGTH, bos_token_id=BOS_ID,
                          eos_token_id=EOS_ID, pad_token_id=EOS_ID, **kw)


class SD3Text(nn.Module):
    """SD 3's three text encoders and tokenizers: ``encode_text(prompt)`` -> the packed (1, 333 + 1, 4096)
    context of the module docstring.  ``tokenizers`` are callables prompt -> (L,) ids, one per tower."""

    def __init__(self, clip_l, clip_g, t5, tokenizers: list[Callable[[str], list[int]]], joint_dim: int,
                 t5_length: int, labels: Callable[[str], list[str]]):
        super().__init__()
        self.clip_l, self.clip_g, self.t5 = clip_l, clip_g, t5
        self._tokenizers = tokenizers
        self._labels = labels
        self.hidden_size = int(joint_dim)
        self.t5_length = int(t5_length)
        self.max_length = CLIP_LENGTH + self.t5_length + 1  # the packed context: sequence + pooled row
        self.pooled_dim = int(clip_l.config.projection_dim + clip_g.config.projection_dim)

    @property
    def device(self) -> torch.device:
        return next(self.clip_l.parameters()).device

    def _clip(self, model, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = model(input_ids=ids[None].to(self.device), output_hidden_states=True)
        return out.hidden_states[-2], out.text_embeds  # penultimate layer (SD 3's clip_skip default), pooled

    def encode_text(self, prompt: str) -> torch.Tensor:
        ids_l, ids_g, ids_t5 = (torch.as_tensor(tok(prompt), dtype=torch.long) for tok in self._tokenizers)
        seq_l, pool_l = self._clip(self.clip_l, ids_l)
        seq_g, pool_g = self._clip(self.clip_g, ids_g)
        clip_seq = torch.cat([seq_l, seq_g], dim=-1)
        clip_seq = F.pad(clip_seq, (0, self.hidden_size - clip_seq.shape[-1]))
        if self.t5 is not None:
            t5_seq = self.t5(input_ids=ids_t5[None].to(self.device)).last_hidden_state
        else:
            t5_seq = clip_seq.new_zeros(1, self.t5_length, self.hidden_size)
        pooled = F.pad(torch.cat([pool_l, pool_g], dim=-1), (0, self.hidden_size - self.pooled_dim))
        return torch.cat([clip_seq, t5_seq, pooled[:, None]], dim=1)

    def token_labels(self, prompt: str) -> list[str]:
        return self._labels(prompt)

    # The learnable-token conditions (CoOp, ORCA, TADP) edit SD 1.5's single CLIP token rows: refused here.
    def _refuse(self, *args, **kwargs):
        raise UserError("SD 3's three text encoders take fixed prompts only; this condition edits SD 1.5's CLIP "
                        "token rows", "pair sd3 with null, text-simple or text-caption")

    token_ids = word_ids = token_embeddings = encode_embeddings = _refuse


def _tiny_tokenizers(t5_length: int):
    from encoders.text import BOS_ID, EOS_ID, OpenClipBPE

    bpe = OpenClipBPE()

    def clip(prompt: str) -> list[int]:
        ids = [BOS_ID, *(bpe.words(prompt) if prompt else [])[: CLIP_LENGTH - 2], EOS_ID]
        return ids + [EOS_ID] * (CLIP_LENGTH - len(ids))

    def t5(prompt: str) -> list[int]:
        ids = [*(bpe.words(prompt) if prompt else [])[: t5_length - 1], EOS_ID]
        return ids + [0] * (t5_length - len(ids))

    def labels(prompt: str) -> list[str]:
        words = [bpe.decode([w]).strip() for w in (bpe.words(prompt) if prompt else [])]
        return _labels(words[: CLIP_LENGTH - 2], words[: t5_length - 1], t5_length)

    return [clip, clip, t5], labels


def _labels(clip_words: list[str], t5_words: list[str], t5_length: int) -> list[str]:
    clip = ["<bos>", *clip_words, "<eos>"]
    clip += ["<pad>"] * (CLIP_LENGTH - len(clip))
    t5 = [f"t5:{w}" for w in t5_words] + ["t5:</s>"]
    return clip + t5 + ["t5:<pad>"] * (t5_length - len(t5)) + ["<pooled>"]


def _hf_tokenizers(folder: Path, t5_length: int):
    from transformers import AutoTokenizer, CLIPTokenizer

    tok_l = CLIPTokenizer.from_pretrained(str(folder / "tokenizer"))
    tok_g = CLIPTokenizer.from_pretrained(str(folder / "tokenizer_2"))
    tok_t5 = AutoTokenizer.from_pretrained(str(folder / "tokenizer_3")) if (folder / "tokenizer_3").exists() else None

    def pad(tok, length):
        return lambda p: tok(p, padding="max_length", max_length=length, truncation=True)["input_ids"]

    def labels(prompt: str) -> list[str]:
        words = [tok_l.decode([w]).strip() for w in tok_l(prompt, add_special_tokens=False)["input_ids"]]
        t5_words = [] if tok_t5 is None else tok_t5.convert_ids_to_tokens(
            tok_t5(prompt, add_special_tokens=False)["input_ids"])
        return _labels(words[: CLIP_LENGTH - 2], t5_words[: t5_length - 1], t5_length)

    return [pad(tok_l, CLIP_LENGTH), pad(tok_g, CLIP_LENGTH),
            pad(tok_t5, t5_length) if tok_t5 is not None else (lambda p: [0] * t5_length)], labels


def build_sd3_modules(model_size: str, folder: Path | None = None, t5: bool = True, t5_length: int = 256):
    """(vae, transformer, text): from a weights folder, or random weights from torch's RNG (seeded by the build
    template) from the tiny or full configs."""
    from diffusers import AutoencoderKL, SD3Transformer2DModel
    from transformers import CLIPTextModelWithProjection, T5Config, T5EncoderModel

    if folder is None:
        tiny = model_size == "tiny"
        vae = AutoencoderKL(**(VAE_TINY_CONFIG if tiny else VAE_FULL_CONFIG))
        transformer = SD3Transformer2DModel(**(TRANSFORMER_TINY_CONFIG if tiny else TRANSFORMER_FULL_CONFIG))
        clip_l = CLIPTextModelWithProjection(_clip_config(CLIP_TINY if tiny else CLIP_L_FULL))
        clip_g = CLIPTextModelWithProjection(_clip_config(CLIP_TINY if tiny else CLIP_G_FULL))
        t5_model = T5EncoderModel(T5Config(**(T5_TINY if tiny else T5_FULL))) if t5 else None
        tokenizers, labels = _tiny_tokenizers(t5_length)
    else:
        from encoders.svd import variant_kwargs

        def load(cls, sub, base="model"):
            return cls.from_pretrained(str(folder / sub), torch_dtype=torch.float32, **variant_kwargs(folder / sub, base))

        vae = load(AutoencoderKL, "vae", "diffusion_pytorch_model")
        transformer = load(SD3Transformer2DModel, "transformer", "diffusion_pytorch_model")
        clip_l = load(CLIPTextModelWithProjection, "text_encoder")
        clip_g = load(CLIPTextModelWithProjection, "text_encoder_2")
        t5_model = load(T5EncoderModel, "text_encoder_3") if t5 else None
        tokenizers, labels = _hf_tokenizers(folder, t5_length)
    text = SD3Text(clip_l, clip_g, t5_model, tokenizers, transformer.config.joint_attention_dim, t5_length, labels)
    return vae, transformer, text


class _StopForward(Exception):
    pass


class SD3Encoder(Encoder):
    def __init__(self, config: "SD3Config", vae, transformer, text: SD3Text, weights_id: str):
        super().__init__(config)
        self.vae, self.transformer, self.text_encoders = vae, transformer, text
        self._weights_id = weights_id
        n = len(transformer.transformer_blocks)
        self.blocks = tuple(sorted({b % n for b in config.blocks}))
        bad = [b for b in config.blocks if not -n <= b < n]
        if bad:
            raise UserError(f"SD 3 block(s) {bad} out of range for encoder {config.name!r}",
                            f"choose indices in -{n}..{n - 1} (-1: the last block)")

    @property
    def text(self) -> SD3Text:
        return self.text_encoders

    def latents(self, prepared: torch.Tensor) -> torch.Tensor:
        """[0, 1] frames -> (B, 16, H/8, W/8) shifted, scaled VAE posterior means."""
        x = prepared.to(next(self.vae.parameters()).device).float() * 2.0 - 1.0
        size = self.config.image_size
        if size and tuple(x.shape[-2:]) != (size, size):
            x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
        mean = self.vae.encode(x).latent_dist.mean
        vc = self.vae.config
        return (mean - float(vc.shift_factor or 0.0)) * float(vc.scaling_factor)

    def noisy_latents(self, z: torch.Tensor) -> torch.Tensor:
        s = int(self.config.timestep) / 1000.0
        if self.config.noise == "none" or s == 0:
            return (1.0 - s) * z
        return (1.0 - s) * z + s * seeded_noise(z, self.config.noise, self.config.noise_seed)

    def block_outputs(self, prepared: torch.Tensor, context: torch.Tensor) -> dict[int, torch.Tensor]:
        """{block index: (B, inner_dim, h/p, w/p)} image-token hidden states after each chosen block."""
        expected = self.text.max_length
        if context.dim() != 3 or context.shape[1] != expected or context.shape[2] != self.text.hidden_size:
            raise UserError(
                f"encoder {self.config.name!r} got a context of shape {tuple(context.shape)}, expected "
                f"(B, {expected}, {self.text.hidden_size}) from SD 3's own text encoders",
                "pair SD 3 with a fixed-prompt condition (null, text-simple, text-caption)")
        z = self.noisy_latents(self.latents(prepared))
        b, p = z.shape[0], int(self.transformer.config.patch_size)
        h, w = z.shape[-2] // p, z.shape[-1] // p
        if context.shape[0] == 1 and b > 1:
            context = context.expand(b, -1, -1)
        context = context.to(z.device, z.dtype)
        seq, pooled = context[:, :-1], context[:, -1, : self.text.pooled_dim]
        last = max(self.blocks)
        captured: dict[int, torch.Tensor] = {}

        def make_hook(i):
            def hook(module, args, output):
                tokens = output[1]  # (encoder_hidden_states, hidden_states): the image tokens
                captured[i] = tokens.transpose(1, 2).reshape(b, tokens.shape[-1], h, w)
                if i == last:
                    raise _StopForward

            return hook

        handles = [self.transformer.transformer_blocks[i].register_forward_hook(make_hook(i)) for i in self.blocks]
        t = torch.full((b,), float(self.config.timestep), device=z.device, dtype=z.dtype)
        try:
            self.transformer(hidden_states=z, encoder_hidden_states=seq, pooled_projections=pooled, timestep=t,
                             return_dict=False)
        except _StopForward:
            pass
        finally:
            for hd in handles:
                hd.remove()
        return {i: captured[i] for i in self.blocks}

    def features(self, prepared: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        if context is None:
            raise UserError(f"encoder {self.config.name!r} needs a condition's context",
                            "give the method a condition, e.g. condition=null")
        return torch.cat(list(self.block_outputs(prepared, context).values()), dim=1)


@dataclass(frozen=True)
class SD3Config(EncoderConfig):
    #: Joint transformer blocks read (indices; -1 = the last block, the paper's "last layer").
    blocks: tuple = (-1,)
    #: Flow-matching timestep of the latents, 0..999 (s = t / 1000; module docstring).
    timestep: int = 0
    #: "per-frame": eps seeded by each frame's latents (the paper profile's ``encoder_defaults``, as for SD 1.5).
    noise: Literal["shared", "per-frame", "none"] = "shared"
    noise_seed: int = 0
    #: Resize frames to this side before the VAE (0: keep the rendered size).
    image_size: int = 0
    #: Run the T5-XXL text encoder (False: zeros in its place, as diffusers without text_encoder_3).
    t5: bool = True
    #: T5 tokens (SD 3's pipeline: max_sequence_length 256).
    t5_max_length: int = 256
    backbone: ClassVar[str] = "SD 3.0"
    takes_context: ClassVar[bool] = True

    def __post_init__(self):
        blocks = self.blocks.split(",") if isinstance(self.blocks, str) else self.blocks
        try:
            object.__setattr__(self, "blocks", tuple(int(b) for b in (blocks if isinstance(blocks, (list, tuple))
                                                                       else [blocks])))
        except (TypeError, ValueError) as e:
            raise UserError(f"bad SD 3 blocks {self.blocks!r}", "give block indices, e.g. -1 or 11,23") from e
        if not self.blocks:
            raise UserError("no SD 3 blocks chosen", "give block indices, e.g. -1 (the last)")
        if not 0 <= int(self.timestep) < 1000:
            raise UserError(f"timestep {self.timestep} out of range", "use 0..999")
        if self.noise not in ("shared", "per-frame", "none"):
            raise UserError(f"unknown noise mode {self.noise!r}", "use 'shared', 'per-frame' or 'none'")
        if int(self.t5_max_length) < 1:
            raise UserError(f"t5_max_length {self.t5_max_length} < 1", "use SD 3's 256 (or any positive length)")

    def locate(self) -> Path:
        files, weights = expected_files(bool(self.t5))
        return locate_folder(self, DEFAULT_HUB_ID, files, weights)

    def weights_report(self) -> dict:
        return report_from(self, self.locate, f"hub id {DEFAULT_HUB_ID} in the offline HF cache")

    def _text_options(self) -> dict:
        return dict(t5=bool(self.t5), t5_length=int(self.t5_max_length))

    def build_tiny(self, seed: int):
        return build_sd3_modules("tiny", **self._text_options())

    def build_random_full(self, seed: int):
        return build_sd3_modules("full", **self._text_options())

    def load_full(self):
        folder = self.locate()
        mods = build_sd3_modules("full", folder=folder, **self._text_options())
        return mods, f"{folder}:{config_digest(mods[1])}"

    def wrap(self, mods, weights_id: str) -> SD3Encoder:
        return SD3Encoder(self, *mods, weights_id)


ENCODERS.register(SD3Config(name="sd3"))
