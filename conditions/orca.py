"""ORCA: learnable task prompt + per-frame visual prompt, encoded by the frozen CLIP text encoder.

    C* = text_encoder([bos] p_t [p_v] [eos] [eos-padding...])            (B, 77, D), D = 768 at full size

* ``p_t``: ``n_task_tokens`` (4) embedding rows shared by every frame of the task (random init, std 0.02).
* ``p_v``: ``n_visual_tokens`` (16) rows per frame: dense features of a frozen visual encoder
  (DINOv2-base by default; SigLIP, CLIP, SD-VAE in the ablation) -> a small convolutional projection to the
  text width D -> adaptive average pooling to a 4x4 grid -> 16 tokens (row-major).
* Both enter as input *embeddings* (``ClipTextEncoder.encode_embeddings``), get CLIP's position embeddings
  and pass the frozen causal transformer; gradients of the behaviour-cloning loss reach ``p_t`` and the
  projection only.  ``prepare`` returns the frozen visual features, which the runner caches.

What the paper fixes and what it leaves open (and how the 10.6M learnable parameters are met)
------------------------------------------------------------------------------------------------
The paper fixes l_t = 4, l_v = 16, DINOv2 as E_V, random init, "dense visual representations ... project
them through a small convolutional layer", and 10.6M learnable parameters, "mostly ... the additional
projection layers for the visual prompts" (Table F).  Which parameters Table F counts follows from its own
rows: VC-1 and SCR train the same compression layer and policy as ORCA yet are listed with 0 learnable, and
Table 3's "SCR + fine-tuning 346.7M" is exactly SD 1.5's down blocks + mid block (249.61M + 97.04M).  So the
10.6M is the *condition's* parameters alone; the compression layer (1.94M) and policy (about 2.5M) are on top.
Table F's totals agree: ORCA 480.1M - SCR 382.9M = 97.2M = DINOv2-base 86.58M + 10.6M.  DINOv2-base is
768 wide, like the text encoder, and two 3x3 convolutions 768 -> 768 have 2 x (768*768*9 + 768) = 10,618,368
parameters; with p_t (4 x 768 = 3,072) that is 10,621,440 = 10.6M.  One 3x3 layer gives 5.3M, a 1x1 layer
0.6M, neither near 10.6M; so the default projection is Conv3x3(C_v->D) -> GELU -> Conv3x3(D->D).

Left open by the paper, chosen here (all config fields, recorded with every run):
* the activation between the two convolutions (GELU, as in the transformer it feeds; no parameters);
* how the dense grid (16x16 patches: encoders/dinov2.py resizes to 256 and crops 224, as DINOv2's processor
  does) becomes 16 tokens: convolutions on the full grid, then adaptive average pooling to 4x4 (a strided
  conv would change the parameter count);
* no normalisation of the visual features beyond the encoder's own final layer norm, default PyTorch init of
  the convolutions ("randomly initialized");
* the order of the tokens: p_t before p_v (the paper writes tau(p_t; p_v)); eos then eos padding as SD's
  tokenizer pads;
* the frozen visual encoder's tiny-profile weights come from ``bench.build.FROZEN_ENCODER_SEED`` for every
  run seed, as one set of pretrained weights would (and as the SD encoder's do).

Full size, measured with random weights (tests/test_conditions.py checks the count): p_t 3,072 + projection
10,618,368 = 10,621,440 learnable in the condition; frozen DINOv2-base 86,580,480.  With the compression layer
(1,935,504) and policy (2.51-2.53M) a run trains 15.07M (DMC) to 15.08M (Relocate) parameters in all.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from bench.errors import UserError
from bench.registry import CONDITIONS
from conditions.base import Condition, ConditionConfig, ConditionInputs

#: Visual encoders the ablation uses (paper Table C): registered encoder names.
VISUAL_ENCODERS = ("dinov2-base", "siglip", "clip", "sd-vae")


class VisualProjection(nn.Module):
    """Dense features (B, C, h, w) -> (B, n_tokens, D): convolutions on the grid, then pooling to tokens."""

    def __init__(self, in_channels: int, width: int, n_tokens: int, layers: int, kernel: int):
        super().__init__()
        side = math.isqrt(n_tokens)
        if side * side != n_tokens:
            raise UserError(f"n_visual_tokens={n_tokens} is not a square number",
                            "use a square (16 = a 4x4 grid, the paper's value)")
        if layers < 1:
            raise UserError(f"projection_layers={layers}", "use at least one convolution (paper: a small conv layer)")
        mods: list[nn.Module] = []
        c = in_channels
        for i in range(layers):
            mods.append(nn.Conv2d(c, width, kernel, padding=kernel // 2))
            if i < layers - 1:
                mods.append(nn.GELU())
            c = width
        self.convs = nn.Sequential(*mods)
        self.pool = nn.AdaptiveAvgPool2d(side)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = self.pool(self.convs(features))  # (B, D, s, s)
        return x.flatten(2).transpose(1, 2)  # (B, s*s, D), row-major over the grid


class OrcaCondition(Condition):
    learnable_prefixes: ClassVar[tuple[str, ...]] = ("task_prompt", "visual_proj.")

    def __init__(self, config: "OrcaConfig", inputs: ConditionInputs):
        super().__init__(config)
        text = inputs.text
        self.text = [text]  # frozen, owned by the SD encoder: kept out of this module's state_dict
        d = text.hidden_size
        config.validate()  # also when built without a resolved run (tests, notebooks)
        n_t = config.n_task_tokens if config.use_task_prompt else 0
        n_v = config.n_visual_tokens if config.use_visual_prompt else 0
        self.n_task, self.n_visual = n_t, n_v
        ids = text.token_ids("")  # bos, eos, eos...
        with torch.no_grad():
            self.register_buffer("bos", text.token_embeddings(ids[:1]).detach().clone())
            tail = ids[1 : text.max_length - n_t - n_v]  # eos and eos-padding, shortened to fit 77
            self.register_buffer("tail", text.token_embeddings(tail).detach().clone())
        g = torch.Generator().manual_seed(inputs.seed)
        self.task_prompt = nn.Parameter(torch.randn(n_t, d, generator=g) * config.init_std) if n_t else None
        self._visual: list[Any] = []
        self.visual_proj = None
        if n_v:
            self._visual.append(self._build_visual(config, inputs))
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(inputs.seed)
                self.visual_proj = VisualProjection(
                    self.visual_channels, d, n_v, config.projection_layers, config.projection_kernel)
        self._labels = ["<bos>", *[f"[T{i + 1}]" for i in range(n_t)], *[f"[P{i + 1}]" for i in range(n_v)], "<eos>"]
        self._labels += ["<pad>"] * (text.max_length - len(self._labels))

    # -- the frozen visual encoder ---------------------------------------------------------------------
    def _build_visual(self, config: "OrcaConfig", inputs: ConditionInputs):
        from bench.build import FROZEN_ENCODER_SEED
        from bench.registry import ENCODERS

        if config.visual_encoder not in ENCODERS:
            ENCODERS.get(config.visual_encoder)  # raises the UserError listing the names
        from bench.build import profile_encoder

        vcfg = profile_encoder(config.visual_encoder, inputs.profile) if inputs.profile is not None \
            else ENCODERS.get(config.visual_encoder)
        venc = vcfg.build(inputs.model_size, FROZEN_ENCODER_SEED)
        venc.eval().requires_grad_(False)
        # Channels of the dense map, from one probe frame (the channel count does not depend on its size).
        with torch.no_grad():
            probe = venc.features(venc.prepare(torch.zeros(1, 64, 64, 3, dtype=torch.uint8)))
        if probe.dim() != 4:
            raise UserError(f"visual encoder {config.visual_encoder!r} gives {tuple(probe.shape)}, not dense maps",
                            f"choose a dense encoder: {', '.join(VISUAL_ENCODERS)}")
        self.visual_channels = int(probe.shape[1])
        return venc

    def _apply(self, fn, *args, **kwargs):
        # The frozen visual encoder is not a submodule (kept out of state_dict) but follows .to()/.half().
        super()._apply(fn, *args, **kwargs)
        for venc in self._visual:
            venc._apply(fn, *args, **kwargs)
        return self

    @property
    def visual_encoder(self):
        return self._visual[0] if self._visual else None

    def prepare_key(self) -> dict[str, Any]:
        """What ``prepare``'s output depends on beyond the frames (for the runner's cache key)."""
        venc = self.visual_encoder
        if venc is None:
            return {"visual": None}
        return {"visual": self.config.visual_encoder, "weights": venc.weights_id(),
                "encoder_config": venc.config.cache_key()}

    def static_key(self) -> dict[str, Any]:
        # The runner keys the cache of ``prepare``'s output with this: name the visual encoder's weights too.
        return {**self.config.cache_key(), **self.prepare_key()}

    @torch.no_grad()
    def prepare(self, frames: torch.Tensor, chunk: int = 32) -> torch.Tensor | None:
        """uint8 (B, H, W, 3) -> frozen dense visual features (B, C, h, w), float32 on the frames' device."""
        venc = self.visual_encoder
        if venc is None:
            return None
        device = next(venc.parameters()).device
        out = [venc.features(venc.prepare(frames[i : i + chunk].to(device))).float().to(frames.device)
               for i in range(0, len(frames), chunk)]
        return torch.cat(out)

    # -- the context -----------------------------------------------------------------------------------
    def input_embeddings(self, prepared: torch.Tensor | None, batch_size: int) -> torch.Tensor:
        """(B, 77, D) token rows fed to the text encoder."""
        rows = [self.bos.expand(batch_size, -1, -1)]
        if self.task_prompt is not None:
            rows.append(self.task_prompt.to(self.bos.dtype).expand(batch_size, -1, -1))
        if self.visual_proj is not None:
            if prepared is None:
                raise ValueError("ORCA's visual prompt needs prepare()'s features; got None")
            if prepared.shape[0] != batch_size:
                raise ValueError(f"{prepared.shape[0]} prepared frames for a batch of {batch_size}")
            w = self.visual_proj.convs[0].weight
            rows.append(self.visual_proj(prepared.to(w.device, w.dtype)).to(self.bos.dtype))
        rows.append(self.tail.expand(batch_size, -1, -1))
        return torch.cat(rows, dim=1)

    def forward(self, prepared: torch.Tensor | None, batch_size: int) -> torch.Tensor:
        if self.visual_proj is None:  # frame-independent: encode once, broadcast
            return self.text[0].encode_embeddings(self.input_embeddings(None, 1)).expand(batch_size, -1, -1)
        return self.text[0].encode_embeddings(self.input_embeddings(prepared, batch_size))

    def token_labels(self) -> list[str]:
        return list(self._labels)

    def token_groups(self) -> dict[str, list[int]]:
        """Positions of bos, eos, the task prompt and the visual prompt (for attention figures)."""
        t0 = 1
        v0 = t0 + self.n_task
        return {"bos": [0], "task": list(range(t0, v0)), "visual": list(range(v0, v0 + self.n_visual)),
                "eos": [v0 + self.n_visual]}


@dataclass(frozen=True)
class OrcaConfig(ConditionConfig):
    static: ClassVar[bool] = False
    label: ClassVar[str] = "ORCA"
    #: Learnable task prompt p_t (shared by all frames of the task).
    use_task_prompt: bool = True
    #: Per-frame visual prompt p_v from the frozen visual encoder.
    use_visual_prompt: bool = True
    #: Registered encoder giving dense maps for p_v: dinov2-base (paper), siglip, clip, sd-vae (Table C).
    visual_encoder: str = "dinov2-base"
    #: l_t and l_v of the paper (4 and 16); n_visual_tokens must be a square (pooled grid side^2).
    n_task_tokens: int = 4
    n_visual_tokens: int = 16
    #: The projection: this many kxk convolutions C_v -> D (-> D ...), GELU between (2 x 3x3 meets 10.6M).
    projection_layers: int = 2
    projection_kernel: int = 3
    #: Init std of p_t (random init, as CoOp's context).
    init_std: float = 0.02

    def validate(self) -> None:
        from bench.registry import ENCODERS
        from encoders.text import MAX_LENGTH

        where = f"condition {self.name!r}"
        if not (self.use_task_prompt or self.use_visual_prompt):
            raise UserError(f"{where} has neither a task nor a visual prompt",
                            "set use_task_prompt=true or use_visual_prompt=true (or use the null condition)")
        n_t = self.n_task_tokens if self.use_task_prompt else 0
        n_v = self.n_visual_tokens if self.use_visual_prompt else 0
        if self.use_task_prompt and self.n_task_tokens < 1:
            raise UserError(f"{where}: n_task_tokens={self.n_task_tokens}", "use 1 or more (paper: 4)")
        if self.use_visual_prompt:
            side = math.isqrt(max(self.n_visual_tokens, 0))
            if self.n_visual_tokens < 1 or side * side != self.n_visual_tokens:
                raise UserError(f"{where}: n_visual_tokens={self.n_visual_tokens} is not a positive square number",
                                "use a square (16 = a 4x4 grid, the paper's value)")
            ENCODERS.get(self.visual_encoder)  # the UserError lists the names
        if 2 + n_t + n_v > MAX_LENGTH:
            raise UserError(f"{where}: {n_t} task + {n_v} visual tokens do not fit CLIP's {MAX_LENGTH} positions",
                            f"use at most {MAX_LENGTH - 2} tokens in all")
        if self.projection_layers < 1:
            raise UserError(f"{where}: projection_layers={self.projection_layers}",
                            "use at least one convolution (paper: a small conv layer)")
        if self.projection_kernel < 1 or self.projection_kernel % 2 == 0:
            raise UserError(f"{where}: projection_kernel={self.projection_kernel}",
                            "use an odd kernel size (1, 3, 5, ...: the grid keeps its size; paper: 3)")
        if not (self.init_std >= 0 and math.isfinite(self.init_std)):
            raise UserError(f"{where}: init_std={self.init_std}", "use a finite, non-negative std (0.02)")

    def build(self, inputs: ConditionInputs) -> Condition:
        return OrcaCondition(self, inputs)


CONDITIONS.register(OrcaConfig(name="orca"))
CONDITIONS.register(OrcaConfig(name="orca-pt", use_visual_prompt=False))
CONDITIONS.register(OrcaConfig(name="orca-pv", use_task_prompt=False))
for _enc, _suffix in (("siglip", "siglip"), ("clip", "clip"), ("sd-vae", "sdvae")):
    CONDITIONS.register(OrcaConfig(name=f"orca-{_suffix}", visual_encoder=_enc))
