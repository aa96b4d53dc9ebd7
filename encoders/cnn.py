"""Tabula rasa: a small CNN trained from scratch with the policy (no pretrained weights, NOT frozen).

Unlike every other encoder its parameters keep ``requires_grad=True``: the runner sees trainable encoder
parameters, initialises them from the run seed and trains them with the behaviour-cloning loss.  ``prepare``
only scales pixels (the cacheable part); ``features`` runs the convolutions, so they are never cached.

Architecture (the paper gives none; chosen to give a map the compression layer sees at the size of the
others): four 3x3 convolutions, stride 2, channels 32-64-128-128, ReLU after each ->
(B, 128, H/16, W/16), 16x16 at 256 px; 0.24M parameters.  Frames are scaled to [0, 1] and centred (-0.5).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from bench.errors import UserError
from bench.registry import ENCODERS
from encoders.base import Encoder, EncoderConfig, seeded


def build_net(channels: tuple) -> nn.Sequential:
    """Stride-2 3x3 convolutions with ReLU, random weights from torch's (seeded) RNG."""
    layers: list[nn.Module] = []
    c_in = 3
    for c in channels:
        layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.ReLU(inplace=True)]
        c_in = c
    return nn.Sequential(*layers)


class CNNEncoder(Encoder):
    def __init__(self, config: "CNNConfig", net: nn.Sequential, weights_id: str):
        super().__init__(config)
        self.net = net
        self._weights_id = weights_id

    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        return frames.permute(0, 3, 1, 2).float().div(255.0).sub(0.5)

    def features(self, prepared: torch.Tensor, context=None) -> torch.Tensor:
        w = self.net[0].weight
        return self.net(prepared.to(w.device, w.dtype))


@dataclass(frozen=True)
class CNNConfig(EncoderConfig):
    #: Output channels of the stride-2 3x3 convolutions.
    channels: tuple = (32, 64, 128, 128)
    backbone: ClassVar[str] = "CNN (scratch)"
    frozen: ClassVar[bool] = False  # trained with the policy

    def __post_init__(self):
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        if not self.channels:
            raise UserError("the CNN needs at least one layer", "set channels, e.g. [32, 64, 128, 128]")

    def weights_report(self) -> dict:
        return {"encoder": self.name, "looks_in": "(trained from scratch: no weights)", "found": True}

    def pick_weights(self, model_size: str, seed: int):
        # The same small net at both sizes, from the seed: it has no pretrained version to stand in for.
        with seeded(seed):
            return build_net(self.channels), f"scratch-seed{seed}"

    def wrap(self, net, weights_id: str) -> CNNEncoder:
        return CNNEncoder(self, net, weights_id)


ENCODERS.register(CNNConfig(name="cnn"))
