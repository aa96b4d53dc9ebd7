"""Behaviour cloning: MSE on expert actions, Adam, fixed batch order per (seed, epoch).

The batch order of epoch e comes from a generator seeded by (seed, e) alone, so a run resumed from a
checkpoint at epoch e continues exactly as the uninterrupted run would have.
"""
from __future__ import annotations

import math
from typing import Callable

import torch
from torch import nn

from bench.data import DemoTensors
from bench.device import module_device, to_device


def batch_features(agent, data: DemoTensors, idx: torch.Tensor, device: torch.device | None = None) -> torch.Tensor:
    """(B, H, *feature_shape) for samples ``idx`` on ``device`` (default: the policy's); runs the learnable
    part once per distinct frame.  Indices stay on the CPU, where the data is: gathered there, moved once."""
    device = module_device(agent.policy) if device is None else device
    hist = data.history_index[idx]  # (B, H)
    if data.cached_features:
        # Cached in the profile's precision (moved at that size); the policy runs float32.
        return to_device(data.enc_inputs[hist], device).float()
    frames, inverse = torch.unique(hist, return_inverse=True)
    cond = to_device(data.cond_inputs[frames], device) if data.cond_inputs is not None else None
    feats = agent.features(to_device(data.enc_inputs[frames], device), cond)
    return feats[to_device(inverse, device)]


def trainable_modules(agent) -> list[nn.Module]:
    mods: list[nn.Module] = [agent.policy]
    if agent.condition is not None:
        mods.append(agent.condition)
    return mods


def make_optimizer(agent, lr: float) -> torch.optim.Optimizer:
    params = [p for p in agent.parameters() if p.requires_grad]
    # The fused kernel: one op per step instead of ~10 per tensor (measured 1.7 vs 2.4 ms per tiny step).
    return torch.optim.Adam(params, lr=lr, fused=True)


def epoch_order(seed: int, epoch: int, n: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(1_000_003 * (seed + 1) + epoch)
    return torch.randperm(n, generator=g)


def train_steps(agent, data: DemoTensors, optimizer, batch_size: int, seed: int, epoch: int,
                steps: int = 0) -> list[tuple[torch.Tensor, int]]:
    """One epoch's gradient steps -> (loss, batch size) per step, the loss left on the device: no step
    reads a device value on the host (no ``.item()``), so on CUDA the steps queue without waiting."""
    agent.encoder.eval()  # frozen statistics; a trainable encoder (tabula rasa) trains through its grads only
    for m in trainable_modules(agent):
        m.train()
    if any(p.requires_grad for p in agent.encoder.parameters()):
        agent.encoder.train()
    order = epoch_order(seed, epoch, len(data))
    device = module_device(agent.policy)
    losses: list[tuple[torch.Tensor, int]] = []
    starts = range(0, len(data), batch_size)
    if steps:
        starts = starts[:steps]
    for start in starts:
        idx = order[start:start + batch_size]
        if idx.numel() < 2:  # BatchNorm needs two samples
            continue
        pred = agent.policy(batch_features(agent, data, idx, device), to_device(data.proprio[idx], device))
        loss = nn.functional.mse_loss(pred, to_device(data.actions[idx], device))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append((loss.detach(), idx.numel()))
    return losses


def train_epoch(agent, data: DemoTensors, optimizer, batch_size: int, seed: int, epoch: int,
                steps: int = 0) -> float:
    """The epoch's mean training loss (weighted by batch size), read from the device once."""
    steps_done = train_steps(agent, data, optimizer, batch_size, seed, epoch, steps)
    values = torch.stack([loss for loss, _ in steps_done]).tolist() if steps_done else []
    total, count = 0.0, 0
    for value, (_, n) in zip(values, steps_done):  # float64 sums in step order, as when read per step
        total += value * n
        count += n
    return total / max(count, 1)


def train(agent, data: DemoTensors, optimizer, epochs: int, batch_size: int, seed: int, steps_per_epoch: int = 0,
          start_epoch: int = 0,
          losses: list[float] | None = None, after_epoch: Callable[[int, list[float]], None] | None = None,
          progress: str = "") -> list[float]:
    losses = list(losses or [])
    epochs_iter = range(start_epoch + 1, epochs + 1)
    if progress:
        from bench.progress import track

        epochs_iter = track(epochs_iter, progress, unit="epoch", initial=start_epoch, total=epochs)
    for epoch in epochs_iter:
        losses.append(train_epoch(agent, data, optimizer, batch_size, seed, epoch, steps_per_epoch))
        if not math.isfinite(losses[-1]):  # a diverged policy: the run fails (its record says so), not evaluates
            raise FloatingPointError(f"the training loss is {losses[-1]} at epoch {epoch}: training diverged "
                                     "(non-finite demonstrations, or a learning rate too high)")
        if after_epoch is not None:
            after_epoch(epoch, losses)
    return losses
