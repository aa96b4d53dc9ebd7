"""sd15-small: a latent diffusion model in SD 1.5's layout, trained as SD 1.5 was, at small scale.

1. VAE: diffusers ``AutoencoderKL`` (3 levels, 16/32/64 channels: 64 px -> 16x16x4 latents), L1 reconstruction +
   KL to N(0, I) as in latent diffusion (no perceptual or GAN terms at this scale).  Its ``scaling_factor`` is
   measured as 1 / std of the training latents (SD's 0.18215 belongs to SD's VAE), and stored in vae/config.json.
2. Text encoder: clip-small's text tower, frozen (SD 1.5 uses a frozen CLIP text encoder).
3. U-Net: diffusers ``UNet2DConditionModel`` (SD 1.5's block types, 32/64/64/64 channels, one layer per block,
   cross-attention on the 64-wide text context), DDPM epsilon loss on SD 1.5's scaled_linear schedule,
   t ~ U{0..999}, conditioned on captions with 10% empty-caption dropout, so the null condition (SCR) is the
   model's own unconditional branch, as in SD.  An EMA of the weights is exported.
Written as an SD 1.5 folder (vae/, unet/, text_encoder/, tokenizer/, scheduler/, model_index.json), read by the
``sd15`` encoder's real loading code.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch
import torch.nn.functional as F

from bench.registry import RECIPES
from pretraining.recipes._base import RecipeConfig

VAE = dict(in_channels=3, out_channels=3, latent_channels=4, layers_per_block=1, sample_size=64,
           block_out_channels=(16, 32, 64), down_block_types=("DownEncoderBlock2D",) * 3,
           up_block_types=("UpDecoderBlock2D",) * 3, act_fn="silu", norm_num_groups=8)
UNET = dict(sample_size=16, in_channels=4, out_channels=4, layers_per_block=1, block_out_channels=(32, 64, 64, 64),
            down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"),
            up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
            cross_attention_dim=64, attention_head_dim=8, norm_num_groups=8, flip_sin_to_cos=True, freq_shift=0,
            downsample_padding=1, mid_block_scale_factor=1, act_fn="silu", norm_eps=1e-5)
KL_WEIGHT = 1e-4
EMPTY_CAPTION_P = 0.1


@dataclass(frozen=True)
class SD15Recipe(RecipeConfig):
    steps: int = 1000  # U-Net steps
    batch: int = 32
    lr: float = 5e-4
    vae_steps: int = 400
    vae_batch: int = 32
    vae_lr: float = 1e-3
    requires: ClassVar[tuple[str, ...]] = ("clip-small",)
    description: ClassVar[str] = ("sd15-small: SD 1.5-layout latent diffusion model (AutoencoderKL 16/32/64 -> "
                                  "16x16x4 latents; UNet2DConditionModel 32/64/64/64 with cross-attention 64; "
                                  "clip-small's frozen text tower), VAE by L1 + KL, U-Net by the DDPM epsilon "
                                  "loss with 10% empty captions.")

    def run(self, out: Path, pool=None) -> dict:
        from diffusers import AutoencoderKL, UNet2DConditionModel

        from encoders.sd15 import sd15_schedule
        from encoders.text import build_text_encoder
        from pretraining.data import to_float
        from pretraining.trainer import Trainer
        from pretraining.weights import verify_folder

        pool = self.pool(pool)
        # -- 1. VAE --------------------------------------------------------------------------------------
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            vae = AutoencoderKL(**VAE)
        vt = Trainer(f"{self.name}/vae", {"vae": vae}, self.vae_steps, self.vae_lr, self.seed,
                     self.workdir(out) / "vae", warmup=self.warmup, identity=self.to_dict(), weight_decay=0.0)

        def vae_loss(step, g):
            x = to_float(pool.frames[pool.batch(self.vae_batch, g)]) * 2 - 1
            post = vae.encode(x).latent_dist
            z = post.mean + post.std * torch.randn(post.mean.shape, generator=g)
            rec = vae.decode(z).sample
            l1 = (rec - x).abs().mean()
            kl = 0.5 * (post.mean ** 2 + post.var - 1.0 - post.logvar).mean()
            return l1 + KL_WEIGHT * kl, {"l1": l1.detach(), "kl": kl.detach()}

        vae_log = vt.run(vae_loss)
        vae = vt.final("vae").requires_grad_(False)
        latents = self._latents(vae, pool.frames)
        scaling = float(1.0 / latents.std())
        vae.register_to_config(scaling_factor=scaling)
        latents = latents * scaling
        # -- 2. frozen text tower -------------------------------------------------------------------------
        clip_dir = Path(out).parent / "clip-small"
        verify_folder(clip_dir)
        text = build_text_encoder(clip_dir)
        text.model.float()
        contexts: dict[str, torch.Tensor] = {}

        def context(texts):
            for t in texts:
                if t not in contexts:
                    with torch.no_grad():
                        contexts[t] = text.encode_text(t)[0]
            return torch.stack([contexts[t] for t in texts])

        # -- 3. U-Net -------------------------------------------------------------------------------------
        sched = sd15_schedule()
        abar = sched.alphas_cumprod.float()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed + 1)
            unet = UNet2DConditionModel(**UNET)
        ut = Trainer(f"{self.name}/unet", {"unet": unet}, self.steps, self.lr, self.seed, self.workdir(out) / "unet",
                     warmup=self.warmup, identity=self.to_dict(), ema=0.999, weight_decay=0.01)

        def unet_loss(step, g):
            idx = pool.batch(self.batch, g)
            texts = pool.texts(idx, g)
            drop = torch.rand(len(texts), generator=g) < EMPTY_CAPTION_P
            texts = ["" if d else t for t, d in zip(texts, drop.tolist())]
            z0 = latents[idx]
            t = torch.randint(0, len(abar), (len(idx),), generator=g)
            eps = torch.randn(z0.shape, generator=g)
            a = abar[t].view(-1, 1, 1, 1)
            zt = a.sqrt() * z0 + (1 - a).sqrt() * eps
            pred = unet(zt, t, encoder_hidden_states=context(texts)).sample
            loss = F.mse_loss(pred, eps)
            low = t < 200
            logs = {"mse_t<200": F.mse_loss(pred[low], eps[low]).detach()} if low.any() else {}
            return loss, logs

        unet_log = ut.run(unet_loss)
        unet = ut.final("unet")
        held = self._held_out_eps(unet, vae, scaling, context, abar, pool.val_frames)
        export(out, vae, unet, clip_dir)
        log = [{**r, "phase": "vae"} for r in vae_log] + \
              [{**r, "step": r["step"] + self.vae_steps, "phase": "unet"} for r in unet_log]
        return {"vae_steps": self.vae_steps, "unet_steps": self.steps, "vae_final_l1": vae_log[-1].get("l1"),
                "unet_final_loss": unet_log[-1]["loss"], "scaling_factor": scaling,
                "held_out_eps_mse": held, "seconds": round(vt.seconds + ut.seconds, 1), "log": log}

    @staticmethod
    @torch.no_grad()
    def _latents(vae, frames: torch.Tensor, chunk: int = 256) -> torch.Tensor:
        from pretraining.data import to_float

        return torch.cat([vae.encode(to_float(frames[i:i + chunk]) * 2 - 1).latent_dist.mean
                          for i in range(0, len(frames), chunk)])

    @torch.no_grad()
    def _held_out_eps(self, unet, vae, scaling, context, abar, frames) -> dict:
        """eps-MSE on held-out (validation) frames at t = 10, 100, 500, trained vs a random twin."""
        from diffusers import UNet2DConditionModel

        z0 = self._latents(vae, frames) * scaling
        ctx = context([""] * len(z0))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(12345)
            twin = UNet2DConditionModel(**UNET).eval()
        g = torch.Generator().manual_seed(0)
        eps = torch.randn(z0.shape, generator=g)
        out = {}
        for t in (10, 100, 500):
            a = abar[t]
            zt = a.sqrt() * z0 + (1 - a).sqrt() * eps
            tt = torch.full((len(z0),), t)
            out[f"t={t}"] = {m: float(F.mse_loss(net(zt, tt, encoder_hidden_states=ctx).sample, eps))
                             for m, net in (("trained", unet), ("random", twin))}
        return out


def export(out: Path, vae, unet, clip_dir: Path) -> None:
    import shutil

    from bench.io import write_json
    from encoders.sd15 import SCHEDULE
    from pretraining.tokenizer import write_tokenizer

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    vae.save_pretrained(str(out / "vae"), safe_serialization=True)
    unet.save_pretrained(str(out / "unet"), safe_serialization=True)
    if (out / "text_encoder").exists():
        shutil.rmtree(out / "text_encoder")
    shutil.copytree(clip_dir / "text_encoder", out / "text_encoder")
    write_tokenizer(out / "tokenizer")
    write_json(out / "scheduler" / "scheduler_config.json", {"_class_name": "DDPMScheduler", **SCHEDULE})
    write_json(out / "model_index.json", {
        "_class_name": "StableDiffusionPipeline", "vae": ["diffusers", "AutoencoderKL"],
        "unet": ["diffusers", "UNet2DConditionModel"], "text_encoder": ["transformers", "CLIPTextModel"],
        "tokenizer": ["transformers", "CLIPTokenizer"], "scheduler": ["diffusers", "DDPMScheduler"]})


RECIPES.register(SD15Recipe(name="sd15-small"))
