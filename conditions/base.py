"""The condition contract.

A condition produces the U-Net context ``(B, 77, D)`` for a batch of frames of one task:

    prepare(frames)          -> per-frame tensor frozen upstream of the condition (e.g. DINOv2 patch
                                features for ORCA's visual prompt), cached on disk; None if unused
    forward(prepared, batch) -> (B, 77, D)

A *static* condition has no parameters and gives the same context for every frame (null, text), so the
runner caches whole feature maps.  A *learnable* one is trained by the behaviour-cloning loss; the runner
then caches only what is frozen upstream of it (VAE latents, ``prepare``'s output).
"""
from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

import torch
from torch import nn


@dataclass
class ConditionInputs:
    """Everything a condition may see: the task's words and frames, and the encoder's text encoder."""

    task_name: str
    prompt_name: str
    caption: str
    #: ``encoders.text.ClipTextEncoder`` of the SD encoder.
    text: Any
    #: The SD encoder itself (TADP's textual inversion runs its VAE and U-Net).
    encoder: Any
    #: Returns the task's demo frames, uint8 (N, H, W, 3), when called.
    frames: Callable[[], torch.Tensor]
    model_size: str
    seed: int
    #: Steps and a cache directory for conditions that are optimised before behaviour cloning (TADP).
    textual_inversion_steps: int = 0
    cache_dir: str = ""
    extra: dict = field(default_factory=dict)
    #: The profile, for encoders a condition builds itself (ORCA's visual encoder): ``bench.build.profile_encoder``
    #: gives them the profile's settings (weights, input size) as the run's own encoder gets them.
    profile: Any = None


@dataclass(frozen=True)
class ConditionConfig:
    name: str
    #: True: no parameters, same context for every frame of a task.
    static: ClassVar[bool] = True
    #: Short label for tables.
    label: ClassVar[str] = ""

    @abc.abstractmethod
    def build(self, inputs: ConditionInputs) -> "Condition":
        ...

    def validate(self) -> None:
        """UserError for settings that cannot work, from the config alone: called when a run is resolved, so a
        bad ``--set condition.*`` stops before any work (and leaves no failed record)."""

    def cache_key(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["class"] = type(self).__name__
        return d


class Condition(nn.Module):
    def __init__(self, config: ConditionConfig):
        super().__init__()
        self.config = config

    @property
    def static(self) -> bool:
        return type(self.config).static

    def prepare(self, frames: torch.Tensor) -> torch.Tensor | None:
        """uint8 frames (B, H, W, 3) -> frozen per-frame inputs of ``forward`` (cached), or None."""
        return None

    @abc.abstractmethod
    def forward(self, prepared: torch.Tensor | None, batch_size: int) -> torch.Tensor:
        """-> context (batch_size, 77, D)."""

    def token_labels(self) -> list[str]:
        """A label per context position (77), for cross-attention figures; position 0 is always CLIP's <bos>."""
        return ["<bos>", *[f"tok{i}" for i in range(1, 77)]]

    def static_key(self) -> dict[str, Any]:
        """For static conditions: what the context depends on (part of the feature-cache key)."""
        return self.config.cache_key()

    def learnable_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)


def check_context(condition: Condition, text, context: torch.Tensor, batch_size: int) -> None:
    """UserError unless ``context`` is (batch_size or 1, L, D), L and D the text encoder's (77 and its width for
    SD 1.5): the U-Net's cross-attention takes any length, so a wrong one would run on and be recorded as ok."""
    want = (int(text.max_length), int(text.hidden_size))
    if context.dim() == 3 and tuple(context.shape[1:]) == want and context.shape[0] in (1, batch_size):
        return
    from bench.errors import UserError

    name = condition.config.name
    raise UserError(f"condition {name!r} ({type(condition).__module__}) gave a context of shape "
                    f"{tuple(context.shape)} for {batch_size} frames, where the encoder's text encoder takes "
                    f"({batch_size} or 1, {want[0]}, {want[1]})",
                    f"make its forward(prepared, batch_size) return that shape (conditions/base.py)")
