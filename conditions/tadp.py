"""TADP (Kondapaneni et al., 2024): the caption plus a textual-inversion token, "<caption> in a [S*] style.",
the caption's final period moved after the style phrase as in the paper's example ("... and place it into
the empty blue bin in a [S*] style.").

Before behaviour cloning, one new token embedding S* is learned by textual inversion (Gal et al., 2022) on
the task's demo frames: the SD denoising loss ||eps - eps_theta(z_t, t; C(S*))||^2 with random timesteps
and noise, the full frozen U-Net predicting eps, everything frozen but the S* row.  After that the context
is fixed for the whole of behaviour cloning, so the condition is declared ``static = True``: it has no
parameters during policy learning and the runner may cache its feature maps, keyed by ``static_key``,
which names the learned embedding (task, steps, weights, settings, and the run seed with ``per_seed``).

S* belongs to the task, like its caption: learned once with ``inversion_seed`` and shared by every run seed
(so are its cached features); ``per_seed=True`` learns one per run seed instead.  The learned embedding is
cached on disk (``<cache_dir>/tadp/<hash>.pt``, written atomically, loaded with ``weights_only=True``), so
a rerun does not repeat the inversion.

Choices the papers leave open (config fields): S* starts from the embedding of ``init_word``
("simulation": the frames are simulator renders); inversion trains with the very prompt used afterwards
(not Gal et al.'s template list), on up to ``max_frames`` demo frames spaced evenly over the demo set,
``batch_size`` latents a step, Adam at ``lr`` (Gal et al.'s 5e-3); timesteps uniform over SD's 1000.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, ClassVar

import torch

from bench.errors import UserError
from bench.registry import CONDITIONS
from conditions.base import Condition, ConditionConfig, ConditionInputs
from conditions.text import TextCondition

PLACEHOLDER = "[S*]"


def split_caption(caption: str) -> tuple[str, str]:
    """(body, final punctuation): the style phrase goes before the caption's closing period."""
    body = caption.rstrip()
    end = ""
    while body and body[-1] in ".!?":
        end, body = body[-1] + end, body[:-1]
    return body.rstrip(), end


def tadp_prompt(caption: str) -> str:
    """The paper's form (appendix, Bin-picking): "... into the empty blue bin in a [S*] style."."""
    body, end = split_caption(caption)
    return f"{body} in a {PLACEHOLDER} style{end}"


class PromptWithToken:
    """The fixed rows of "<caption> in a [S*] style." and the position where S* goes."""

    def __init__(self, text, caption: str):
        body, end = split_caption(caption)
        before = text.word_ids(f"{body} in a")
        after = text.word_ids(f"style{end}")
        room = text.max_length - 2 - 1 - len(after)
        before = before[:room]  # a very long caption loses its last words, never the token
        ids = [text.token_ids("")[0].item(), *before, -1, *after]
        self.position = 1 + len(before)
        eos = text.token_ids("")[1].item()
        ids += [eos] * (text.max_length - len(ids))
        ids[self.position] = eos  # a placeholder row, replaced by S*
        self.ids = torch.tensor(ids, dtype=torch.long)
        words = [text.bpe.decode([w]).strip() for w in before]
        self.labels = ["<bos>", *words, PLACEHOLDER, *[text.bpe.decode([w]).strip() for w in after], "<eos>"]
        self.labels += ["<pad>"] * (text.max_length - len(self.labels))

    def embeddings(self, text, token: torch.Tensor, fixed: torch.Tensor | None = None) -> torch.Tensor:
        """(1, 77, D) rows with S* = ``token`` (D,) at its position; differentiable in ``token``."""
        fixed = text.token_embeddings(self.ids) if fixed is None else fixed
        p = self.position
        return torch.cat([fixed[:p], token[None].to(fixed.dtype), fixed[p + 1 :]], dim=0)[None]


def denoising_loss(encoder, context: torch.Tensor, latents: torch.Tensor, t: torch.Tensor,
                   noise: torch.Tensor) -> torch.Tensor:
    """SD's training loss: MSE between eps and the full U-Net's eps prediction from z_t."""
    abar = encoder.alphas_cumprod.to(latents.device)[t].view(-1, 1, 1, 1).to(latents.dtype)
    z_t = abar.sqrt() * latents + (1.0 - abar).sqrt() * noise
    ctx = context.expand(latents.shape[0], -1, -1).to(latents.dtype)
    eps = encoder.unet(z_t, t, encoder_hidden_states=ctx, return_dict=False)[0]
    return torch.nn.functional.mse_loss(eps.float(), noise.float())


def select_frames(frames: torch.Tensor, max_frames: int) -> torch.Tensor:
    n = len(frames)
    if n == 0:
        raise UserError("TADP's textual inversion got no demo frames", "generate the task's demos first (`bench demos`)")
    if max_frames and n > max_frames:
        frames = frames[torch.linspace(0, n - 1, max_frames).round().long()]
    return frames


def textual_inversion(encoder, prompt: PromptWithToken, init: torch.Tensor, latents: torch.Tensor,
                      steps: int, lr: float, batch_size: int, seed: int,
                      draw: Callable[[int], tuple[torch.Tensor, torch.Tensor, torch.Tensor]] | None = None,
                      ) -> tuple[torch.Tensor, list[float]]:
    """Learn S* (D,) on ``latents`` (N, 4, h, w); returns it and the loss of every step.

    ``draw(step) -> (frame indices, timesteps, noise)``; default: ``batch_size`` random frames, uniform
    timesteps and Gaussian noise from a generator seeded by ``seed``."""
    text = encoder.text
    device = encoder.alphas_cumprod.device
    token = init.detach().clone().to(device).requires_grad_(True)
    fixed = text.token_embeddings(prompt.ids).detach()
    opt = torch.optim.Adam([token], lr=lr)
    g = torch.Generator().manual_seed(int(seed))
    n_t = int(encoder.scheduler.config.num_train_timesteps)

    def random_draw(step: int):
        idx = torch.randint(0, len(latents), (min(batch_size, len(latents)),), generator=g)
        t = torch.randint(0, n_t, (len(idx),), generator=g)
        return idx, t, torch.randn((len(idx), *latents.shape[1:]), generator=g)

    losses = []
    for step in range(int(steps)):
        idx, t, noise = (draw or random_draw)(step)
        z0 = latents[idx].to(device)
        loss = denoising_loss(encoder, text.encode_embeddings(prompt.embeddings(text, token, fixed)), z0,
                              t.to(device), noise.to(device, z0.dtype))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return token.detach(), losses


class TadpCondition(Condition):
    def __init__(self, config: "TadpConfig", inputs: ConditionInputs):
        super().__init__(config)
        text = inputs.text
        if inputs.encoder is None or not hasattr(inputs.encoder, "unet"):
            raise UserError(f"condition {config.name!r} needs the SD encoder (its textual inversion runs the U-Net)",
                            "use TADP with encoder sd15")
        caption = TextCondition(name="_", source="caption").prompt(inputs)
        self.prompt = tadp_prompt(caption)
        self._prompt = PromptWithToken(text, caption)
        self.key = self.embedding_key(inputs)
        self.embedding, self.inversion = self._learned_token(inputs)
        with torch.no_grad():
            ctx = text.encode_embeddings(self._prompt.embeddings(text, self.embedding.to(text.device)))
        # Persistent: a run's checkpoint carries the learned context (and S*), not only the cache on disk.
        self.register_buffer("token", self.embedding.detach().clone())
        self.register_buffer("context", ctx.detach().clone())

    def embedding_key(self, inputs: ConditionInputs) -> dict[str, Any]:
        c: TadpConfig = self.config
        return {"kind": "tadp-s*", "task": inputs.task_name, "prompt": self.prompt, "seed": self.inversion_seed(inputs),
                "steps": int(inputs.textual_inversion_steps), "weights": inputs.encoder.weights_id(),
                "init_word": c.init_word, "lr": c.lr, "batch_size": c.batch_size, "max_frames": c.max_frames,
                "model_size": inputs.model_size, "extra": {k: str(v) for k, v in sorted(inputs.extra.items())}}

    def inversion_seed(self, inputs: ConditionInputs) -> int:
        return int(inputs.seed) if self.config.per_seed else int(self.config.inversion_seed)

    def _cache_path(self, inputs: ConditionInputs) -> Path:
        from bench.cache import cache_root
        from bench.io import stable_hash

        root = Path(inputs.cache_dir) if inputs.cache_dir else cache_root()
        return root / "tadp" / f"{inputs.task_name}-{stable_hash(self.key, 16)}.pt"

    def _learned_token(self, inputs: ConditionInputs) -> tuple[torch.Tensor, dict]:
        from bench.io import load_torch, save_torch, write_text

        path = self._cache_path(inputs)
        if path.exists():
            saved = load_torch(path)
            return saved["embedding"], {"cached": True, "path": str(path), "losses": saved["losses"].tolist()}
        c: TadpConfig = self.config
        encoder, text = inputs.encoder, inputs.text
        init_ids = text.word_ids(c.init_word)
        if len(init_ids) != 1:
            raise UserError(f"TADP init_word {c.init_word!r} is {len(init_ids)} BPE tokens", "choose a one-token word")
        init = text.token_embeddings(torch.tensor(init_ids))[0]
        frames = select_frames(torch.as_tensor(inputs.frames()), c.max_frames)
        with torch.no_grad():
            latents = torch.cat([encoder.prepare(frames[i : i + 16]) for i in range(0, len(frames), 16)])
        token, losses = textual_inversion(encoder, self._prompt, init, latents, inputs.textual_inversion_steps,
                                          c.lr, c.batch_size, self.inversion_seed(inputs))
        token = token.cpu()
        save_torch(path, {"embedding": token, "losses": torch.tensor(losses)})
        write_text(path.with_suffix(".json"), json.dumps(self.key, indent=1, sort_keys=True) + "\n")
        return token, {"cached": False, "path": str(path), "losses": losses}

    def forward(self, prepared, batch_size: int) -> torch.Tensor:
        return self.context.expand(batch_size, -1, -1)

    def token_labels(self) -> list[str]:
        return list(self._prompt.labels)

    def static_key(self) -> dict[str, Any]:
        return {**self.config.cache_key(), "prompt": self.prompt, "embedding": self.key}


@dataclass(frozen=True)
class TadpConfig(ConditionConfig):
    #: Static during behaviour cloning: S* is learned beforehand, then the context is fixed.
    static: ClassVar[bool] = True
    label: ClassVar[str] = "TADP"
    #: S* starts from this word's embedding (one BPE token).
    init_word: str = "simulation"
    #: Textual-inversion optimiser (steps come from the profile's textual_inversion_steps).
    lr: float = 5e-3
    batch_size: int = 4
    #: Demo frames the inversion sees, spaced evenly (0: all).
    max_frames: int = 64
    #: False: one S* per task, learned with ``inversion_seed`` (textual inversion is preprocessing, like a
    #: caption); True: one per run seed.
    per_seed: bool = False
    inversion_seed: int = 0

    def validate(self) -> None:
        where = f"condition {self.name!r}"
        if not self.init_word.strip() or len(self.init_word.split()) != 1:
            raise UserError(f"{where}: init_word={self.init_word!r} is not one word",
                            "choose a single word whose BPE is one token (default: simulation)")
        from encoders.text import shared_open_clip_bpe

        # CLIP's BPE (SD 1.5's tokenizer has the same vocabulary); checked again on the run's own tokenizer.
        pieces = len(shared_open_clip_bpe().words(self.init_word))
        if pieces != 1:
            raise UserError(f"{where}: init_word={self.init_word!r} is {pieces} BPE tokens",
                            "choose a word whose BPE is one token, e.g. simulation, style, scene")
        for key, least in (("batch_size", 1), ("max_frames", 1)):
            if getattr(self, key) < least:
                raise UserError(f"{where}: {key}={getattr(self, key)}", f"use {least} or more")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise UserError(f"{where}: lr={self.lr}", "use a positive, finite learning rate (default 5e-3)")
        from bench.profiles import check_seed

        check_seed(self.inversion_seed, f"{where}: inversion_seed")

    def build(self, inputs: ConditionInputs) -> Condition:
        return TadpCondition(self, inputs)


CONDITIONS.register(TadpConfig(name="tadp"))
