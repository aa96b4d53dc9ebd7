"""The behaviour-cloning agent: frozen encoder (+ condition) -> compression layer -> history -> MLP.

Every method, baselines included, goes through the same compression layer (ORCA and SCR do this for a
fair comparison): Conv2d(C -> k, 3x3, pad 1) -> BatchNorm2d(k) -> ReLU -> Flatten.  The policy follows
CortexBench: BatchNorm1d on the input, 3 x (Linear 256 -> ReLU), Linear -> action, last layer scaled 1e-2.
"""
from __future__ import annotations

import torch
from torch import nn


class CompressionLayer(nn.Sequential):
    def __init__(self, in_channels: int, out_channels: int):
        # BatchNorm sized on the *output* channels: the paper's pseudocode sizes it on the input, which
        # cannot run; SCR's code uses the output channels.
        super().__init__(
            nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
            nn.Flatten(),
        )


def fuse_history(emb: torch.Tensor, fusion: str) -> torch.Tensor:
    """(B, H, E) oldest-first -> (B, H*E).  "diff": [e_t - e_t-1, ..., e_t] (CortexBench); "concat": SCR."""
    if fusion == "concat" or emb.shape[1] == 1:
        return emb.flatten(1)
    diffs = [emb[:, i + 1] - emb[:, i] for i in range(emb.shape[1] - 1)][::-1]
    return torch.cat([*diffs, emb[:, -1]], dim=1)


class BCPolicy(nn.Module):
    def __init__(self, feature_shape: tuple[int, ...], history: int, fusion: str, proprio_dim: int,
                 action_dim: int, hidden: int, layers: int, compression_channels: int):
        super().__init__()
        self.history, self.fusion, self.proprio_dim = history, fusion, proprio_dim
        if len(feature_shape) == 3:
            c, h, w = feature_shape
            self.compress: nn.Module = CompressionLayer(c, compression_channels)
            emb_dim = compression_channels * h * w
        else:
            self.compress = nn.Identity()
            emb_dim = int(feature_shape[0])
        in_dim = emb_dim * history + proprio_dim
        mods: list[nn.Module] = [nn.BatchNorm1d(in_dim)]
        width = in_dim
        for _ in range(layers):
            mods += [nn.Linear(width, hidden), nn.ReLU(inplace=True)]
            width = hidden
        last = nn.Linear(width, action_dim)
        with torch.no_grad():
            last.weight.mul_(1e-2)
            last.bias.mul_(1e-2)
        mods.append(last)
        self.mlp = nn.Sequential(*mods)

    def forward(self, features: torch.Tensor, proprio: torch.Tensor | None) -> torch.Tensor:
        """features (B, H, *feature_shape) oldest-first; proprio (B, P) or None."""
        b, h = features.shape[:2]
        emb = self.compress(features.flatten(0, 1)).view(b, h, -1)
        x = fuse_history(emb, self.fusion)
        if self.proprio_dim:
            x = torch.cat([x, proprio], dim=1)
        return self.mlp(x)


def count_parameters(module: nn.Module | None, trainable: bool | None = None) -> int:
    if module is None:
        return 0
    return sum(p.numel() for p in module.parameters() if trainable is None or p.requires_grad == trainable)


class Agent(nn.Module):
    """Everything a run trains and evaluates.  The encoder is frozen unless the method fine-tunes it."""

    def __init__(self, encoder, condition, policy: BCPolicy, precision: str = "fp32"):
        super().__init__()
        self.encoder = encoder
        self.condition = condition
        self.policy = policy
        #: ``profile.precision`` of the learnable-condition step (bench/precision.py).
        self.precision = precision
        self._features = self._features_eager  # ``compiled`` swaps in a torch.compile'd one

    def compiled(self) -> "Agent":
        """This agent with its training hot paths under ``torch.compile`` (``profile.compile``): the policy
        in place (``nn.Module.compile``: state_dict keys unchanged, so checkpoints load either way) and,
        when the condition or encoder trains, the condition + encoder forward of a step.  The frozen
        encoder module itself is never compiled in place: a sweep worker shares it with other runs."""
        self.policy.compile()
        if self.trains_upstream:
            self._features = torch.compile(self._features_eager)
        return self

    @property
    def trains_upstream(self) -> bool:
        from bench.data import trains_upstream

        return trains_upstream(self.encoder, self.condition)

    def features(self, enc_prepared: torch.Tensor, cond_prepared: torch.Tensor | None) -> torch.Tensor:
        """Per-frame feature maps from the frozen per-frame inputs (the part that may carry gradients),
        float32, computed in the agent's precision."""
        from bench.precision import autocast, device_type

        with autocast(self.precision, device_type(self.encoder)):
            return self._features(enc_prepared, cond_prepared)

    def _features_eager(self, enc_prepared: torch.Tensor, cond_prepared: torch.Tensor | None) -> torch.Tensor:
        context = None
        if self.condition is not None:
            context = self.condition(cond_prepared, enc_prepared.shape[0])
        return self.encoder.features(enc_prepared, context).float()

    def learnable_parameter_groups(self) -> dict[str, int]:
        groups = {
            "policy": count_parameters(self.policy.mlp, trainable=True),
            "compression": count_parameters(self.policy.compress, trainable=True),
            "condition": count_parameters(self.condition, trainable=True),
            "encoder": count_parameters(self.encoder, trainable=True),
        }
        groups["total"] = sum(groups.values())
        return groups

    def trainable_state(self) -> dict[str, torch.Tensor]:
        """State that training changes (policy, condition, trainable encoder parts) plus all buffers of
        policy and condition; the frozen encoder is rebuilt from its config instead."""
        state = {f"policy.{k}": v for k, v in self.policy.state_dict().items()}
        if self.condition is not None:
            state.update({f"condition.{k}": v for k, v in self.condition.state_dict().items()})
        for name, p in self.encoder.named_parameters():
            if p.requires_grad:
                state[f"encoder.{name}"] = p.detach()
        return state

    def load_trainable_state(self, state: dict[str, torch.Tensor]) -> None:
        pol = {k[7:]: v for k, v in state.items() if k.startswith("policy.")}
        self.policy.load_state_dict(pol)
        if self.condition is not None:
            cond = {k[10:]: v for k, v in state.items() if k.startswith("condition.")}
            self.condition.load_state_dict(cond)
        enc = {k[8:]: v for k, v in state.items() if k.startswith("encoder.")}
        if enc:
            # Only the trained part is saved; every saved key must land (a rename would silently load nothing).
            unexpected = self.encoder.load_state_dict(enc, strict=False).unexpected_keys
            if unexpected:
                raise RuntimeError(f"trained encoder state has keys the encoder lacks: {unexpected[:5]}")
