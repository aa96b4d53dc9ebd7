"""The corpus as training batches: pooled train frames of every task and their tokenized captions."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pretraining.corpus import TASK_NAMES, load_corpus

#: Which caption a step uses, by probability: the task name, the Table G caption, the state phrase, or the
#: name and the phrase together.
CAPTION_MIX = (0.2, 0.2, 0.3, 0.3)


@dataclass
class Pool:
    frames: torch.Tensor  # (N, S, S, 3) uint8
    task: torch.Tensor  # (N,) task index
    captions: list[list[str]]  # per frame: name, caption, phrase
    #: Held-out frames for a recipe's own validation numbers (never trained on).
    val_frames: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def batch(self, size: int, g: torch.Generator) -> torch.Tensor:
        return torch.randint(0, len(self), (size,), generator=g)

    def texts(self, idx: torch.Tensor, g: torch.Generator) -> list[str]:
        """One caption per frame, drawn from CAPTION_MIX."""
        kinds = torch.multinomial(torch.tensor(CAPTION_MIX), len(idx), replacement=True, generator=g)
        out = []
        for i, k in zip(idx.tolist(), kinds.tolist()):
            name, caption, phrase = self.captions[i]
            out.append([name, caption, phrase, f"{name}: {phrase}"][k] if phrase or k < 2 else name)
        return out


def train_pool(size: int = 64, tasks=TASK_NAMES) -> Pool:
    frames, task, caps, val = [], [], [], []
    for ti, (name, c) in enumerate(load_corpus(size, tasks).items()):
        idx = c.split("train")
        frames.append(c.frames[idx])
        task.append(np.full(len(idx), ti))
        caps += [c.captions[i] for i in idx]
        val.append(c.frames[c.split("val")][:24])
    return Pool(torch.from_numpy(np.concatenate(frames)), torch.from_numpy(np.concatenate(task)), caps,
                torch.from_numpy(np.concatenate(val)))


def to_float(frames: torch.Tensor) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, H, W) in [0, 1]."""
    return frames.permute(0, 3, 1, 2).float().div(255.0)


def random_resized_crop(x: torch.Tensor, out: int, scale: tuple[float, float], g: torch.Generator) -> torch.Tensor:
    """Per-image random crops (area fraction in ``scale``, aspect 3/4..4/3) resized to ``out``, plus flips off
    (the cameras are fixed: left and right carry meaning)."""
    import torch.nn.functional as F

    b, _, h, w = x.shape
    area = torch.empty(b).uniform_(*scale, generator=g)
    logr = torch.empty(b).uniform_(np.log(3 / 4), np.log(4 / 3), generator=g)
    ratio = torch.exp(logr)
    cw = torch.sqrt(area * ratio).clamp(max=1.0)
    ch = torch.sqrt(area / ratio).clamp(max=1.0)
    cx = torch.rand(b, generator=g) * (1 - cw) + cw / 2
    cy = torch.rand(b, generator=g) * (1 - ch) + ch / 2
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0], theta[:, 0, 2] = cw, cx * 2 - 1
    theta[:, 1, 1], theta[:, 1, 2] = ch, cy * 2 - 1
    grid = F.affine_grid(theta, (b, 3, out, out), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)


def normalise(x: torch.Tensor, mean, std) -> torch.Tensor:
    m = torch.tensor(mean).view(1, 3, 1, 1)
    s = torch.tensor(std).view(1, 3, 1, 1)
    return (x - m) / s
